"""build-gt on a Dask LocalCluster (``--scheduler``) against the serial run of the same work.

1. Overhead per scene task: the same scenes built by ``gt_builder.runner.build_scene`` called
   in this process, then as tasks of a warm LocalCluster of 1 worker process (one worker: no
   parallel gain, so the difference is what a task costs: submit, ship the scene's records,
   return its store parts, plus one client connection per run); and the round trip of an
   empty task (Dask's own cost per task).
2. A whole ``run_build``: serial (``workers=1``) against ``scheduler="local:2"``, the cluster's
   start included (worker processes, imports, numba's cache), and the ``workers=2`` pool.

Data: the synthetic `val` preset at ``$GUIDE_BENCH_VAL`` (or /work/data/val) when present,
else `mini` (generated into the cache directory); ``--quick``: `tiny`. Outputs of the timed
runs are checked byte-identical.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from benchmarks.bench_build_gt import CACHE, dataset
from benchmarks.harness import Comparison, Timing
from gt_builder.loaders import load_infos
from gt_builder.runner import build_scene, run_build
from guide_bench.core.cluster import Shard, map_scenes, scene_shards
from guide_bench.core.protocol import load_protocol


def run(quick: bool = False) -> list[Comparison]:
    from distributed import LocalCluster

    protocol = load_protocol()
    name, root = dataset(quick)
    samples, _ = load_infos(root / "nuscenes_infos_val.pkl", root / "gts", protocol)
    order = sorted(samples, key=lambda s: (s.timestamp, s.token))
    shards = scene_shards(order, lambda s: s.scene_name)
    work = Path(tempfile.mkdtemp(prefix="bench-cluster-", dir=CACHE if CACHE.exists() else None))
    try:
        def common(d):
            return (str(work / d), protocol.to_dict(), "guide", None)

        with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as cl:
            address = cl.scheduler_address
            list(map_scenes(build_scene, shards[:1], scheduler=address, common=common("warm")))
            empty = [Shard(str(k), [k]) for k in range(50)]
            t0 = time.perf_counter()
            list(map_scenes(len, empty, scheduler=address))
            t_empty = (time.perf_counter() - t0) / len(empty)
            t0 = time.perf_counter()
            serial = [build_scene(sh.items, *common("serial")) for sh in shards]
            t_serial = time.perf_counter() - t0
            t0 = time.perf_counter()
            dist = dict(map_scenes(build_scene, shards, scheduler=address, common=common("cluster")))
            t_cluster = time.perf_counter() - t0
        _same_tree(work / "serial", work / "cluster")
        assert [[r[:2] for r in x] for x in serial] == [[r[:2] for r in dist[i]] for i in range(len(shards))]
        per_task = (t_cluster - t_serial) / len(shards)
        out = [Comparison(
            f"build-gt scene tasks, {len(shards)} scenes / {len(order)} samples of {name}: warm LocalCluster "
            f"of 1 worker vs the same calls in-process; difference {per_task * 1e3:.0f} ms per scene task "
            f"({per_task / (t_serial / len(shards)) * 100:.1f} % of a scene's work); an empty task's round "
            f"trip (map_scenes of 50 no-op tasks, connection included) {t_empty * 1e3:.0f} ms",
            Timing("cluster (1 worker)", t_cluster, [t_cluster], float("nan")),
            Timing("in-process", t_serial, [t_serial], float("nan")))]

        runs = {}
        for label, kw in (("serial", {"workers": 1}), ("local:2", {"scheduler": "local:2"}),
                          ("pool2", {"workers": 2})):
            t0 = time.perf_counter()
            summary = run_build(order, work / f"whole-{label}", split="val", source="infos",
                                protocol=protocol, progress=False, **kw)
            runs[label] = time.perf_counter() - t0
            assert summary.ok and summary.built == len(order), summary.format()
        _same_tree(work / "whole-serial", work / "whole-local:2")
        out.append(Comparison(
            f"build-gt whole run, {len(order)} samples of {name}: --scheduler local:2 (start included) vs "
            f"serial; --workers 2 pool: {runs['pool2']:.1f} s",
            Timing("local:2", runs["local:2"], [runs["local:2"]], float("nan")),
            Timing("serial", runs["serial"], [runs["serial"]], float("nan"))))
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _same_tree(a: Path, b: Path) -> None:
    fa = {p.relative_to(a): p.read_bytes() for p in a.rglob("*") if p.is_file()}
    fb = {p.relative_to(b): p.read_bytes() for p in b.rglob("*") if p.is_file()}
    if fa != fb:
        raise AssertionError(f"{a} and {b} differ")
