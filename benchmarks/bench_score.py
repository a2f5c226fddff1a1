"""``score`` speed and memory on a val-sized split (6000 samples), against the plain reference.

Inputs: a synthetic GT store in the real format (6000 samples, ~30 instances of 50-500 voxels
each, camera masks with a blind sector) and a prediction file of 100-300 instances per sample
(perturbed GT boxes as true positives, duplicates, and mostly small false positives), written
with PredictionWriter. Both are cached under $GUIDE_BENCH_CACHE (default /tmp/guide_bench_bench).
If /work/data/val_gt holds a real store it is scored too.

Reported: (1) the whole ``guide-bench score`` command in a subprocess (reading the predictions
and the store included), median wall time of 3 runs and peak RSS (the child's VmHWM);
(2) fast (accumulate + compute) vs benchmarks/reference/occupancy_eval.py on a subset, same process, same
inputs, with every AP checked equal (1e-9) first.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.harness import Comparison, Timing, compare
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import GTStore, read_gt_store, write_gt_store
from guide_bench.formats.predictions import PredictionWriter, read_predictions

SHAPE = (200, 200, 16)
V = SHAPE[0] * SHAPE[1] * SHAPE[2]
# nuScenes-like class mix in GUIDE order: car truck cv bus trailer barrier moto bicycle ped cone
CLASS_P = np.array([0.42, 0.07, 0.015, 0.02, 0.02, 0.14, 0.015, 0.015, 0.18, 0.085])
CLASS_P /= CLASS_P.sum()
OCC3D_OF = np.array([4, 10, 5, 3, 9, 1, 6, 2, 7, 8])  # detection index -> Occ3D index


def _box(centre, dims):
    lo = np.clip(centre - dims // 2, 0, np.array(SHAPE) - 1)
    hi = np.minimum(lo + np.maximum(dims, 1), SHAPE)
    x, y, z = (np.arange(a, b) for a, b in zip(lo, hi))
    return ((x[:, None, None] * SHAPE[1] + y[None, :, None]) * SHAPE[2] + z[None, None, :]).ravel()


def _camera_masks(n: int) -> np.ndarray:
    """n packed camera masks: everything but a 60-degree blind sector (rotated per mask)."""
    x, y = np.meshgrid(np.arange(SHAPE[0]) - 99.5, np.arange(SHAPE[1]) - 99.5, indexing="ij")
    ang = np.arctan2(y, x)
    out = []
    for k in range(n):
        a0 = -np.pi + 2 * np.pi * k / n
        blind = (ang > a0) & (ang < a0 + np.pi / 3)
        out.append(np.packbits(np.repeat(~blind[:, :, None], SHAPE[2], axis=2).ravel()))
    return np.stack(out)


def synthetic_store(n_samples: int, seed: int = 0, per_sample: int = 30) -> GTStore:
    rng = np.random.default_rng(seed)
    cams = _camera_masks(8)
    cam_choice = rng.integers(0, 8, n_samples)
    taken = np.zeros(V, bool)
    inst_off, vox_off, vox, labels, boxes, fg_off, fg_idx, fg_cls = [0], [0], [], [], [], [0], [], []
    for s in range(n_samples):
        cam = np.unpackbits(cams[cam_choice[s]], count=V).astype(bool)
        n = int(rng.poisson(per_sample))
        sample_fg = []
        for _ in range(n):
            size = np.exp(rng.uniform(np.log(50), np.log(500)))
            dz = int(rng.integers(2, 6))
            dxy = max(1, int(round(np.sqrt(size / dz))))
            dims = np.array([dxy + int(rng.integers(-1, 2)), dxy, dz])
            centre = np.array([rng.integers(0, 200), rng.integers(0, 200), rng.integers(0, 16)])
            v = _box(centre, dims)
            v = v[~taken[v]]
            taken[v] = True
            label = int(rng.choice(10, p=CLASS_P))
            visible = v[cam[v]]
            vox.append(np.sort(visible))
            vox_off.append(vox_off[-1] + len(visible))
            labels.append(label)
            boxes.append([*centre, *dims, 0.0])
            sample_fg.append((visible, np.full(len(visible), OCC3D_OF[label], np.uint8)))
        other = rng.integers(0, V, 300)
        other = other[cam[other] & ~taken[other]]
        sample_fg.append((other, rng.integers(1, 11, len(other)).astype(np.uint8)))
        taken[:] = False
        fi = np.concatenate([a for a, _ in sample_fg])
        fc = np.concatenate([b for _, b in sample_fg])
        fi, first = np.unique(fi, return_index=True)
        fg_idx.append(fi)
        fg_cls.append(fc[first])
        fg_off.append(fg_off[-1] + len(fi))
        inst_off.append(len(labels))
    N = len(labels)
    return GTStore(
        meta={"grid_shape": list(SHAPE), "protocol": "guide-occ-v1", "split": "bench"},
        sample_token=np.array([f"s{s:06d}" for s in range(n_samples)]),
        scene_name=np.array([f"scene-{s // 40:04d}" for s in range(n_samples)]),
        scene_token=np.array([f"sc{s // 40}" for s in range(n_samples)]),
        lidar_token=np.array([f"l{s}" for s in range(n_samples)]),
        timestamp=np.arange(n_samples, dtype=np.int64) * 500_000,
        ego2global_translation=np.zeros((n_samples, 3)),
        ego2global_rotation=np.tile([1.0, 0, 0, 0], (n_samples, 1)),
        inst_offsets=np.array(inst_off, np.int64), inst_label=np.array(labels, np.int64),
        inst_id=np.arange(N, dtype=np.int64), inst_ann_token=np.array([f"a{i}" for i in range(N)]),
        inst_box=np.array(boxes, float).reshape(N, 7), inst_num_lidar_pts=np.ones(N, np.int64),
        vox_offsets=np.array(vox_off, np.int64), vox_index=np.concatenate(vox).astype(np.int64),
        camera_bits=cams[cam_choice], fg_offsets=np.array(fg_off, np.int64),
        fg_index=np.concatenate(fg_idx).astype(np.int64), fg_class=np.concatenate(fg_cls),
    )


def _perturbed(v: np.ndarray, rng) -> np.ndarray:
    """A GT voxel set shifted by up to one voxel per axis, 10% of it dropped (works on any store)."""
    xyz = np.stack(np.unravel_index(v, SHAPE), axis=1) + rng.integers(-1, 2, 3)
    xyz = np.clip(xyz[rng.random(len(v)) > 0.1], 0, np.array(SHAPE) - 1)
    return np.unique(np.ravel_multi_index(xyz.T, SHAPE))


def write_synthetic_predictions(store: GTStore, path: Path, seed: int = 1) -> int:
    """Perturbed GT sets (TP candidates, some duplicated or mislabelled) plus small false positives."""
    rng = np.random.default_rng(seed)
    n_total = 0
    with PredictionWriter(path, load_protocol()) as w:
        for s in range(store.n_samples):
            a, b = int(store.inst_offsets[s]), int(store.inst_offsets[s + 1])
            n_pred = int(rng.integers(100, 301))
            labels, scores, voxels = [], [], []
            for n in range(a, b):
                v = store.voxels(n)
                for _ in range(1 + (rng.random() < 0.2)):
                    if not len(v) or rng.random() > 0.85 or len(labels) >= n_pred:
                        continue
                    lab = int(store.inst_label[n]) if rng.random() < 0.9 else int(rng.choice(10, p=CLASS_P))
                    labels.append(lab)
                    scores.append(round(float(rng.uniform(0.3, 1.0)), 3))
                    voxels.append(_perturbed(v, rng))
            while len(labels) < n_pred:
                dims = rng.integers(1, 6, 3)
                centre = np.array([rng.integers(0, 200), rng.integers(0, 200), rng.integers(0, 16)])
                labels.append(int(rng.choice(10, p=CLASS_P)))
                scores.append(round(float(rng.uniform(0.2, 0.6)), 3))
                voxels.append(_box(centre, dims))
            w.add(str(store.sample_token[s]), labels, scores, voxels)
            n_total += len(labels)
    return n_total


def _real_store_inputs() -> tuple[Path, Path] | None:
    """The val GT store built from /work/data (if someone built it) and predictions for its tokens."""
    real = Path("/work/data/val_gt")
    found = sorted(real.glob("gt_store*.npz")) if real.exists() else []
    if not found:
        return None
    cache = Path(os.environ.get("GUIDE_BENCH_CACHE", Path(tempfile.gettempdir()) / "guide_bench_bench"))
    preds = cache / f"preds_{found[0].stem}_{found[0].stat().st_size}.pkl"
    if not preds.exists():
        write_synthetic_predictions(read_gt_store(found[0]), preds)
    return found[0], preds


def _inputs(n_samples: int) -> tuple[Path, Path]:
    cache = Path(os.environ.get("GUIDE_BENCH_CACHE", Path(tempfile.gettempdir()) / "guide_bench_bench"))
    store_path = cache / f"gt_store_bench{n_samples}.npz"
    preds_path = cache / f"preds_bench{n_samples}_v2.pkl"  # v2: perturbed GT voxel sets
    if not (store_path.exists() and preds_path.exists()):
        t0 = time.perf_counter()
        if store_path.exists():
            store = read_gt_store(store_path)
        else:
            store = synthetic_store(n_samples)
            write_gt_store(store_path, store)
        n = write_synthetic_predictions(store, preds_path)
        print(f"generated {n_samples} samples, {len(store.inst_label)} GT, {n} predicted instances "
              f"in {time.perf_counter() - t0:.0f} s -> {cache}", flush=True)
    return store_path, preds_path


def _score_command(preds_path: Path, store_path: Path, title: str) -> Comparison:
    """The whole command in a fresh process: wall time and that process's peak RSS."""
    out = Path(tempfile.mkdtemp(prefix="bench_score_"))
    # VmHWM of the child's own address space: ru_maxrss of a child would include the pages of
    # this (big) process it was forked from.
    code = ("import sys; from guide_bench.cli import main; rc = main(sys.argv[1:]); "
            "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0]; "
            "print('PEAK_KB', hwm.split()[1]); sys.exit(rc)")
    cmd = [sys.executable, "-c", code, "score", str(preds_path), "--gt", str(store_path),
           "--out", str(out), "--no-progress"]
    runs, peaks = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
        runs.append(time.perf_counter() - t0)
        if r.returncode != 0:
            raise RuntimeError(f"score failed: {r.stderr[-2000:]}")
        peaks.append(int(r.stdout.split("PEAK_KB")[1].split()[0]) / 1024)
    print(r.stdout.splitlines()[2] if len(r.stdout.splitlines()) > 2 else r.stdout, flush=True)
    return Comparison(title, Timing("guide-bench score (subprocess)", statistics.median(runs), runs,
                                    max(peaks)), None)


def _reference_subset(store, preds, protocol, subset):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from benchmarks.reference.occupancy_eval import reference_map

    plain = {}
    for s in subset:
        token = str(store.sample_token[s])
        p = preds.get(token)
        off = p.vox_offsets
        plain[token] = [(int(p.labels[i]), float(p.scores[i]), p.vox_index[off[i]:off[i + 1]].tolist())
                        for i in range(len(p))]
    return lambda: reference_map(store, plain, protocol, samples=subset)


def run(quick: bool = False) -> list[Comparison]:
    from metrics import accumulate, compute

    n_samples = 300 if quick else 6000
    n_subset = 20 if quick else 200
    protocol = load_protocol()
    store_path, preds_path = _inputs(n_samples)
    results = [_score_command(preds_path, store_path, f"score command, {n_samples} samples")]

    store = read_gt_store(store_path)
    preds = read_predictions(preds_path, protocol)
    subset = list(range(n_subset))

    class Cached:  # the subset's predictions already converted, so both sides time scoring only
        def __init__(self):
            self.d = {str(store.sample_token[s]): preds.get(str(store.sample_token[s])) for s in subset}

        def get(self, token):
            return self.d.get(token)

    cached = Cached()

    def fast():
        return compute(accumulate(store, cached, protocol, samples=subset), protocol)

    def check(res, ref):
        for c in protocol.detection_classes:
            for t in protocol.occupancy_map.iou_thresholds:
                a, b = res.per_class[c][t].ap, ref["AP"][c][t]
                if not (np.isnan(a) and np.isnan(b)) and abs(a - b) > 1e-9:
                    raise AssertionError(f"AP {c}@{t}: fast {a} != reference {b}")

    n_inst = int(sum(len(cached.get(str(store.sample_token[s]))) for s in subset))
    results.append(compare(f"mAP_occ on {n_subset} samples ({n_inst} predicted instances): fast vs reference",
                           fast, _reference_subset(store, preds, protocol, subset), check,
                           repeat=5, reference_repeat=1))
    real = None if quick else _real_store_inputs()
    if real is not None:
        results.append(_score_command(real[1], real[0], f"score command, {real[0]}"))
    return results
