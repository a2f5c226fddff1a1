"""Every Occ3D-nuScenes metric of one evaluation over a val-size split, end to end from files.

    python -m benchmarks.occ3d_val [--samples 6019] [--reference 40] [--workdir DIR]

The split: ``--samples`` samples in 150 scenes, each with a GT ``labels.npz`` (Occ3D semantics,
both masks, and instances as a sparseocc build-gt writes them) and a prediction ``<token>.npz``
(``pred``, ``pano_inst``): 8 variants of the real Occ3D frame in tests/data (flipped in x and y,
predictions shifted by a voxel with 10% of their voxels cleared), hard-linked into place, each
sample with its own 8 ray origins (as benchmarks.ray_val). One call of the evaluation pipeline
scores it all in one walk: semantic mIoU, geometry IoU, F-score, voxel PQ, RayIoU and RayPQ
(``score PRED_DIR --occ3d GT --ray --ray-gt GT``; the ray origins are handed to the pipeline
directly instead of an infos file). Printed: wall time, CPU time, max RSS, each family's share
of the walk, and, on ``--reference`` samples, the restated released Metric_mIoU + Metric_FScore
(benchmarks/reference/occ3d_metrics.py, sklearn's KD-tree as released) timed the same way, as
a per-sample ratio. (The released RayIoU caster is CUDA-only; ``python -m benchmarks ray``
compares ours with a numpy caster.)
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarks.harness import max_rss_mb

REAL = Path(__file__).resolve().parent.parent / "tests" / "data" / "occ3d_real_frame" / "labels.npz"
FREE = 17
N_SCENES = 150


def _variants(root: Path) -> list[tuple[Path, Path]]:
    z = np.load(REAL)
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    out = []
    for k in range(8):
        flip = (slice(None, None, -1 if k & 1 else 1), slice(None, None, -1 if k & 2 else 1))
        g, cam, lid = (z[n][flip] for n in ("semantics", "mask_camera", "mask_lidar"))
        p = np.roll(g, 1 if k & 4 else -1, axis=0)
        p[rng.random(g.shape) < 0.1] = FREE
        gt, pred = root / f"gt{k}.npz", root / f"pred{k}.npz"
        np.savez_compressed(gt, semantics=g, mask_camera=cam, mask_lidar=lid,
                            instances=np.where(g != FREE, g + 1, 0).astype(np.uint16))
        inst = np.where(p != FREE, p + 1, 0).astype(np.int16)
        np.savez_compressed(pred, pred=p.astype(np.uint8), pano_inst=inst)
        out.append((gt, pred))
    return out


def build_split(root: Path, n: int):
    """(GT tree, prediction directory, per-token ray origins) of ``n`` samples under ``root``."""
    variants = _variants(root / "_variants")
    gt_dir, pred_dir = root / "gts", root / "preds"
    pred_dir.mkdir(parents=True)
    gt_dir.mkdir()
    (gt_dir / "build_gt.json").write_text('{"convention": "sparseocc"}')
    rng = np.random.default_rng(1)
    path = np.array([[0.986 + 4.0 * k, 0.0, 1.84] for k in range(-4, 4)])
    origins = {}
    for s in range(n):
        token, scene = f"sample{s:05d}", f"scene-{s * N_SCENES // n:04d}"
        gt, pred = variants[s % len(variants)]
        (gt_dir / scene / token).mkdir(parents=True)
        os.link(gt, gt_dir / scene / token / "labels.npz")
        os.link(pred, pred_dir / f"{token}.npz")
        origins[token] = path + rng.uniform([-2, -2, -0.1], [2, 2, 0.1], (1, 3))
    return gt_dir, pred_dir, origins


class _Poses:
    def __init__(self, origins: dict):
        self._o = origins
        self.index = origins

    def origins(self, token: str) -> np.ndarray:
        return self._o[token]


def _timed(factory, name: str, spent: dict):
    """An accumulator whose updates add their time to ``spent[name]`` (the family's share)."""
    acc = factory()
    update = acc.update

    def timed_update(sample):
        t = time.perf_counter()
        update(sample)
        spent[name] += time.perf_counter() - t

    acc.update = timed_update
    return acc


def _reference(gt_dir: Path, pred_dir: Path, n: int) -> float:
    """Seconds a sample of the restated released Metric_mIoU + Metric_FScore (camera mask)."""
    from benchmarks.reference.occ3d_metrics import KitFScore, KitMIoU
    from guide_bench.core.protocol import load_protocol
    from guide_bench.formats.occ3d import Occ3DTree

    tree = Occ3DTree(gt_dir, load_protocol())
    from benchmarks.bench_occ3d import _kd_nearest

    tree_name, nearest = _kd_nearest()
    miou, fscore = KitMIoU(), KitFScore(nearest=nearest)
    t = time.perf_counter()
    for scene, token in tree.samples[:n]:
        g = tree.get(scene, token)
        p = np.load(pred_dir / f"{token}.npz")["pred"]
        miou.add_batch(p, g.semantics, g.mask_camera.astype(bool))
        fscore.add_batch(p, g.semantics, g.mask_camera.astype(bool))
    return (time.perf_counter() - t) / n


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.occ3d_val", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=6019, help="samples (default: val's 6019)")
    parser.add_argument("--reference", type=int, default=40, help="samples the reference is timed on")
    parser.add_argument("--workdir", default=None, help="folder the split is written under (default: temp)")
    args = parser.parse_args(argv)
    if args.samples < 2 or args.reference < 1:
        parser.error("--samples must be at least 2 and --reference at least 1")
    import importlib

    ev_mod = importlib.import_module("guide_bench.evaluation.evaluate")
    from guide_bench.core.protocol import load_protocol
    from guide_bench.evaluation import EvalOptions, RayOptions, evaluate, prepare

    if args.workdir is not None:
        Path(args.workdir).mkdir(parents=True, exist_ok=True)
    root = Path(tempfile.mkdtemp(prefix="occ3d_val_", dir=args.workdir))
    try:
        t0 = time.perf_counter()
        gt_dir, pred_dir, origins = build_split(root, args.samples)
        setup = time.perf_counter() - t0
        origins_file = root / "origins.pkl"  # any existing path: the poses are replaced below
        origins_file.write_bytes(b"")
        o = EvalOptions(preds=pred_dir, protocol=load_protocol(), occ3d=gt_dir, progress=True,
                        ray=RayOptions(gt=gt_dir, origins=origins_file))
        spent: dict = defaultdict(float)
        from guide_bench.formats import ray_origins

        ray_origins.load_poses = lambda source, version="v1.0-trainval": _Poses(origins)
        inputs = prepare(o)
        families = ev_mod.families

        def timed_families(inp):
            return [(name, lambda f=f, name=name: _timed(f, name, spent)) for name, f in families(inp)]

        ev_mod.families = timed_families
        small = prepare(EvalOptions(preds=pred_dir, protocol=o.protocol, occ3d=gt_dir, progress=False,
                                    ray=o.ray, allow_missing=True))
        small.tokens, small.scenes = small.tokens[:2], small.scenes[:2]
        evaluate(small)  # numba compiles (cached) before timing
        spent.clear()
        w0, c0 = time.perf_counter(), time.process_time()
        result = evaluate(inputs)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        ref = _reference(gt_dir, pred_dir, args.reference)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    s, n = result.summary, args.samples
    total = sum(spent.values())
    print(f"== Occ3D semantic + voxel PQ + RayIoU/RayPQ over {n} samples from files, one walk "
          f"(split written in {setup:.0f} s)")
    print(f"  wall {wall / 60:.2f} min ({wall / n * 1e3:.1f} ms a sample), process CPU {cpu / 60:.2f} min, "
          f"max RSS {max_rss_mb():.0f} MB")
    shares = ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in spent.items())
    print(f"  share of the accumulators' time: {shares}")
    sem = s["semantic"]
    print(f"  mIoU {100 * sem['mIoU']:.2f}, geometry IoU {100 * sem['geometry']['IoU']:.2f}, "
          f"F {100 * sem['fscore']['F']:.2f}, voxel PQ {100 * s['panoptic']['PQ']:.2f}, "
          f"RayIoU {100 * s['ray']['RayIoU']:.2f}, RayPQ {100 * s['ray']['RayPQ']:.2f}")
    ours = spent["semantic"] / n
    print(f"  restated released Metric_mIoU + Metric_FScore: {ref * 1e3:.1f} ms a sample (on "
          f"{args.reference}); ours (semantic family in the walk) {ours * 1e3:.1f} ms: {ref / ours:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
