"""build-gt: the numba builder against the released algorithm restated plainly.

Reference: benchmarks/reference/released_gt.py (the released GUIDE tool's steps: float32 centres
of the whole grid per sample, a python loop over boxes, devkit ``Box`` objects and
``points_in_box`` over all candidate voxels). Fast: ``gt_builder.build.build_sample``. Both
run on the same samples of the synthetic `val` preset (``/work/data/val``, or
``$GUIDE_BENCH_VAL``), else `mini` (generated into a cache directory); outputs are checked
identical first. Per-sample compute is on one core with labels already in memory; the
second comparison times a whole build (``run_build``: read, build, write labels.npz and the
GT store) with 2 workers, on the whole preset unless ``quick``.
"""

from __future__ import annotations

import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.harness import Comparison, Timing, compare
from gt_builder.build import build_sample
from gt_builder.loaders import load_infos
from gt_builder.runner import run_build
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.occ3d import read_occ3d_labels

VAL = Path(os.environ.get("GUIDE_BENCH_VAL", "/work/data/val"))
CACHE = Path(os.environ.get("GUIDE_BENCH_CACHE", Path(tempfile.gettempdir()) / "guide-bench-bench"))


def dataset(quick: bool) -> tuple[str, Path]:
    if (VAL / "nuscenes_infos_val.pkl").exists() and not quick:
        return "val", VAL
    preset = "tiny" if quick else "mini"
    root = CACHE / preset
    if not (root / "nuscenes_infos_val.pkl").exists():
        from guide_bench.synth import generate

        generate(root, load_protocol(), preset, seed=0)
    return preset, root


def run(quick: bool = False):
    from benchmarks.reference.released_gt import reference_guide

    protocol = load_protocol()
    name, root = dataset(quick)
    samples, _ = load_infos(root / "nuscenes_infos_val.pkl", root / "gts", protocol)
    picked = samples[:: max(1, len(samples) // (4 if quick else 20))][: 4 if quick else 20]
    labels = [read_occ3d_labels(s.labels_path, load_protocol(), sample=s.token) for s in picked]
    n_boxes = int(np.mean([len(s.names) for s in picked]))

    for s, lab in zip(picked, labels):  # identical output first
        b = build_sample(s, lab, protocol)
        sem, inst = reference_guide(s, lab.semantics, protocol)
        if not (np.array_equal(b.instances, inst) and np.array_equal(b.semantics, sem)):
            raise AssertionError(f"builder and released restatement differ on sample {s.token}")

    # Timed as a build uses them: one sample's grids are dropped before the next is built.
    def fast():
        for s, lab in zip(picked, labels):
            build_sample(s, lab, protocol)

    def reference():
        for s, lab in zip(picked, labels):
            reference_guide(s, lab.semantics, protocol)

    out = [compare(f"build-gt per sample, {len(picked)} samples of {name} (~{n_boxes} boxes each), "
                   "1 core, compute only", fast, reference, repeat=5, reference_repeat=3)]
    whole = samples if not quick else samples[:12]
    out.append(_whole_run(whole, name, protocol))
    return out


def _whole_run(whole, name: str, protocol) -> Comparison:
    """One timed build of every sample (read, build, write, store) with 2 workers; CPU time of
    the main process and the workers is reported next to the wall time (the machine is shared)."""
    work = Path(tempfile.mkdtemp(prefix="bench-build-gt-", dir=CACHE if CACHE.exists() else None))
    cpu0 = _cpu_s()
    t0 = time.perf_counter()
    try:
        summary = run_build(whole, work, split="val", source="infos", protocol=protocol, workers=2,
                            progress=False)
        wall = time.perf_counter() - t0
        if not summary.ok or summary.built != len(whole):
            raise AssertionError(summary.format())
    finally:
        shutil.rmtree(work, ignore_errors=True)
    cpu = _cpu_s() - cpu0
    title = (f"build-gt whole run, {len(whole)} samples of {name}, 2 workers, with I/O "
             f"({wall / len(whole) * 1e3:.1f} ms wall and {cpu / len(whole) * 1e3:.1f} ms CPU per sample; "
             f"{cpu / 2:.0f} s if both cores were free)")
    return Comparison(title, Timing("fast", wall, [wall], float("nan")), None)


def _cpu_s() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime
