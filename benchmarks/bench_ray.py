"""RayIoU / RayPQ: the numba caster against the plain numpy reference, and one whole sample.

    python -m benchmarks ray [--quick]

GT = the real Occ3D frame (tests/data), prediction = the same frame shifted by one voxel with
10% of its voxels cleared, 8 origins along the ego's path (the current lidar origin and
points every 4 m ahead and behind, as the keyframes of a scene give them). The numpy
reference casts a subset of the rays (it takes seconds per origin); rays/s are compared.
"""

from __future__ import annotations

import time
from pathlib import Path

import numba
import numpy as np

from benchmarks.harness import Comparison, Timing, compare, max_rss_mb
from guide_bench.core.protocol import load_protocol
from metrics.ray import RayStats, cast_sample
from metrics.ray_cast import cast_rays, lidar_rays, ray_endpoints, to_voxel_units
from metrics.ray_eval import ray_config

REAL = Path(__file__).resolve().parent.parent / "tests" / "data" / "occ3d_real_frame" / "labels.npz"
VAL_SAMPLES = 6019


class _Rate(Comparison):
    """A comparison reported as rays per second (fast and reference cast different ray counts)."""

    def __init__(self, title, fast: Timing, ref: Timing, n_fast: int, n_ref: int, extra: list[str]):
        super().__init__(title, fast, ref)
        self.n_fast, self.n_ref, self.extra = n_fast, n_ref, extra

    @property
    def ratio(self) -> float:
        return (self.n_fast / self.fast.median_s) / (self.n_ref / self.reference.median_s)

    def format(self) -> str:
        lines = [f"== {self.title}"]
        for t, n in ((self.fast, self.n_fast), (self.reference, self.n_ref)):
            lines.append(f"  {t.name:<34} {n:>8} rays  median {t.median_s * 1e3:9.1f} ms  "
                         f"{n / t.median_s / 1e6:7.3f} M rays/s   peak {t.peak_mb:7.1f} MB")
        lines.append(f"  speed-up in rays/s (numba / numpy): {self.ratio:.0f}x")
        lines += [f"  {e}" for e in self.extra]
        lines.append(f"  process max RSS: {max_rss_mb():.0f} MB")
        return "\n".join(lines)


def _inputs():
    sem = np.load(REAL)["semantics"]
    rng = np.random.default_rng(0)
    pred = np.roll(sem, 1, axis=0)
    pred[rng.random(sem.shape) < 0.1] = 17
    inst_gt = np.where(sem != 17, sem + 1, 0).astype(np.uint8)
    inst_pred = np.where(pred != 17, pred + 1, 0).astype(np.int16)
    origins = np.array([[0.986 + 4.0 * k, 0.0, 1.84] for k in range(-4, 4)])
    return sem, pred, inst_gt, inst_pred, origins


def run(quick: bool = False):
    from benchmarks.reference.ray import reference_cast

    cfg = ray_config(load_protocol())
    sem, pred, inst_gt, inst_pred, origins = _inputs()
    rays = lidar_rays()
    ov = to_voxel_units(origins, cfg.range_min, cfg.voxel_size)
    ev = to_voxel_units(ray_endpoints(origins, rays), cfg.range_min, cfg.voxel_size)
    occ_g, occ_p = (sem != 17).astype(np.uint8), (pred != 17).astype(np.uint8)
    sub = 1 if quick else 4  # the reference casts rays[::sub * 4] from 2 origins, both grids
    ref_ev = ev[:2, :: 4 * sub]
    n_fast, n_ref = 2 * ev.shape[0] * ev.shape[1], 2 * ref_ev.shape[0] * ref_ev.shape[1]

    def check(fast, ref):
        d, v = fast
        k = ev.shape[1]
        for g in range(2):
            mine_d = d[g].reshape(-1, k)[:2, :: 4 * sub].reshape(-1)
            mine_v = v[g].reshape(-1, k)[:2, :: 4 * sub].reshape(-1)
            if not (np.array_equal(mine_d, ref[g][0]) and np.array_equal(mine_v, ref[g][1])):
                raise AssertionError("numba and numpy casters differ")

    cmp = compare(f"cast 8 origins x {len(rays)} rays through GT and prediction",
                  lambda: cast_rays([occ_g, occ_p], cfg.shape, ov, ev, cfg.voxel_size),
                  lambda: [reference_cast(o, cfg.shape, ov[:2], ref_ev, cfg.voxel_size)
                           for o in (occ_g, occ_p)],
                  check, repeat=3 if quick else 7, reference_repeat=1)
    cmp.fast.name, cmp.reference.name = "numba (2 grids, 1 walk)", "numpy reference (each grid)"

    def sample():
        st = RayStats(cfg)
        st.add(cast_sample(cfg, origins, sem, pred, inst_gt, inst_pred), len(origins), "s")
        return st

    whole = compare("one sample: cast + RayIoU + RayPQ counts", sample, repeat=3 if quick else 7)
    c0 = time.process_time()
    for _ in range(3):
        sample()
    cpu = (time.process_time() - c0) / 3
    per = whole.fast.median_s
    extra = [f"one sample alone (8 origins, cast + RayIoU + RayPQ): {per * 1e3:.0f} ms wall, "
             f"{cpu * 1e3:.0f} ms CPU, peak {whole.fast.peak_mb:.0f} MB"]
    split = _split_timings(cfg, sem, pred, inst_gt, inst_pred, origins, 8 if quick else 24)
    per_split = split.fast.median_s / split.n
    extra.append(f"val ({VAL_SAMPLES} samples) at the split rate ({numba.get_num_threads()} threads, GT "
                 f"read from labels.npz files): {VAL_SAMPLES * per_split / 60:.1f} min wall")
    return [_Rate(cmp.title, cmp.fast, cmp.reference, n_fast, n_ref, extra), split]


class _Split(Comparison):
    def __init__(self, title, fast, reference, n):
        super().__init__(title, fast, reference)
        self.n = n


def _split_timings(cfg, sem, pred, inst_gt, inst_pred, origins, n: int) -> Comparison:
    """evaluate_rays over n samples (the frame n times, GT from labels.npz files as build-gt
    writes them), samples on numba's threads against one sample at a time."""
    import tempfile
    from types import SimpleNamespace

    from metrics.ray_eval import GTSource, evaluate_rays

    root = Path(tempfile.mkdtemp(prefix="bench_ray_"))
    (root / "build_gt.json").write_text('{"convention": "sparseocc"}')
    tokens = [f"s{k:04d}" for k in range(n)]
    for t in tokens:
        (root / "scene" / t).mkdir(parents=True)
        np.savez_compressed(root / "scene" / t / "labels.npz", semantics=sem, instances=inst_gt)
    store = SimpleNamespace(n_samples=n, sample_token=np.array(tokens), scene_name=np.array(["scene"] * n))
    preds = SimpleNamespace(get=lambda token: (pred, inst_pred))
    poses = SimpleNamespace(origins=lambda token: origins)
    gt = GTSource(root, cfg)

    def run(threads):
        return evaluate_rays(store, gt, preds, poses, cfg, threads=threads)

    def check(a, b):
        if not (np.array_equal(a.tp, b.tp) and np.array_equal(a.pq_iou, b.pq_iou)):
            raise AssertionError("threaded and one-thread ray statistics differ")

    c = compare(f"evaluate_rays over {n} samples", lambda: run(None), lambda: run(1), check, repeat=3,
                reference_repeat=3)
    c.fast.name, c.reference.name = f"samples on {numba.get_num_threads()} threads", "one sample at a time"
    return _Split(c.title, c.fast, c.reference, n)
