"""RayIoU + RayPQ over a val-size split, end to end from files.

    python -m benchmarks.ray_val [--samples 6019] [--threads N] [--workdir DIR]

The split: ``--samples`` samples in 150 scenes, each with a GT ``labels.npz`` (semantics and
instances, as `build-gt --convention sparseocc` writes them) and a SparseOcc-format prediction
``<token>.npz`` (``pred``, ``pano_inst``). The grids are 8 variants of the real Occ3D frame in
tests/data (flipped in x and y; predictions shifted by one voxel with 10% of their voxels
cleared), hard-linked into place, so the split costs little disk; each sample has its own 8
ray origins (the ego path of bench_ray, moved by up to 2 m). The whole split goes through
``metrics.ray_eval.evaluate_rays`` as ``score --ray --ray-preds`` runs it: reading both files
of every sample, casting, counting. Printed: wall time, process CPU time, max RSS.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numba
import numpy as np

from benchmarks.harness import max_rss_mb

REAL = Path(__file__).resolve().parent.parent / "tests" / "data" / "occ3d_real_frame" / "labels.npz"
FREE = 17
N_SCENES = 150


def _variants(root: Path) -> list[tuple[Path, Path]]:
    """8 (GT labels.npz, prediction npz) pairs written under root."""
    sem = np.load(REAL)["semantics"]
    rng = np.random.default_rng(0)
    root.mkdir(parents=True)
    out = []
    for k in range(8):
        g = sem[:: -1 if k & 1 else 1, :: -1 if k & 2 else 1]
        p = np.roll(g, 1 if k & 4 else -1, axis=0)
        p[rng.random(g.shape) < 0.1] = FREE
        gt_path, pred_path = root / f"gt{k}.npz", root / f"pred{k}.npz"
        np.savez_compressed(gt_path, semantics=g, instances=np.where(g != FREE, g + 1, 0).astype(np.uint16))
        np.savez_compressed(pred_path, pred=p.astype(np.uint8),
                            pano_inst=np.where(p != FREE, p + 1, 0).astype(np.int16))
        out.append((gt_path, pred_path))
    return out


def build_split(root: Path, n: int):
    """The split's files under root; returns (store, GT directory, prediction directory, poses)."""
    variants = _variants(root / "_variants")
    gt_dir, pred_dir = root / "gt", root / "preds"
    pred_dir.mkdir(parents=True)
    gt_dir.mkdir()
    (gt_dir / "build_gt.json").write_text('{"convention": "sparseocc"}')
    rng = np.random.default_rng(1)
    path = np.array([[0.986 + 4.0 * k, 0.0, 1.84] for k in range(-4, 4)])
    tokens, scenes, origins = [], [], {}
    for s in range(n):
        token, scene = f"sample{s:05d}", f"scene-{s * N_SCENES // n:04d}"
        gt_path, pred_path = variants[s % len(variants)]
        (gt_dir / scene / token).mkdir(parents=True)
        os.link(gt_path, gt_dir / scene / token / "labels.npz")
        os.link(pred_path, pred_dir / f"{token}.npz")
        origins[token] = path + rng.uniform([-2, -2, -0.1], [2, 2, 0.1], (1, 3))
        tokens.append(token)
        scenes.append(scene)
    store = SimpleNamespace(n_samples=n, sample_token=np.array(tokens), scene_name=np.array(scenes))
    poses = SimpleNamespace(origins=lambda token: origins[token])
    return store, gt_dir, pred_dir, poses


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.ray_val", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, default=6019, help="samples (default: val's 6019)")
    parser.add_argument("--threads", type=int, default=None, help="sample threads (default: numba's)")
    parser.add_argument("--workdir", default=None,
                        help="folder (made if missing) the split is written under (default: the temp dir)")
    args = parser.parse_args(argv)
    if args.samples < 1:
        parser.error("--samples must be at least 1")
    from guide_bench.core.protocol import load_protocol
    from metrics.ray import compute
    from metrics.ray_eval import GTSource, SparseOccPredictions, evaluate_rays, ray_config

    cfg = ray_config(load_protocol())
    if args.workdir is not None:
        Path(args.workdir).mkdir(parents=True, exist_ok=True)
    root = Path(tempfile.mkdtemp(prefix="ray_val_", dir=args.workdir))
    try:
        t0 = time.perf_counter()
        store, gt_dir, pred_dir, poses = build_split(root, args.samples)
        setup = time.perf_counter() - t0
        gt, preds = GTSource(gt_dir, cfg), SparseOccPredictions(pred_dir, cfg)
        evaluate_rays(store, gt, preds, poses, cfg, samples=range(min(2, args.samples)))  # compile
        threads = numba.get_num_threads() if args.threads is None else args.threads
        w0, c0 = time.perf_counter(), time.process_time()
        stats = evaluate_rays(store, gt, preds, poses, cfg, progress=True, threads=threads)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    finally:
        shutil.rmtree(root, ignore_errors=True)
    block = compute(stats)
    print(f"== RayIoU + RayPQ over {stats.n_samples} samples read from files ({threads} sample threads; "
          f"split written in {setup:.0f} s)")
    print(f"  wall {wall / 60:.2f} min ({wall / stats.n_samples * 1e3:.1f} ms a sample), "
          f"process CPU {cpu / 60:.2f} min, max RSS {max_rss_mb():.0f} MB")
    print(f"  {stats.n_cast} rays cast, {stats.n_rays} kept; RayIoU {100 * block['RayIoU']:.2f}, "
          f"RayPQ {100 * block['RayPQ']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
