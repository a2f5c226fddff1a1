"""The representation ceiling (``guide-bench ceiling``): every GT instance predicted from the GT
itself, as its annotated box or as K Gaussians fitted to its voxels and splatted back, so that
scoring those predictions says how much instance occupancy the representation can express.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from guide_bench.core.fileio import atomic_write
from guide_bench.core.interrupt import Progress
from guide_bench.core.protocol import Grid
from guide_bench.splat import splat_instances
from guide_bench.splat.gaussian_fit import fit_gaussians

# Scale factors tried per instance when calibrating the fitted Gaussians (first best wins).
CALIBRATION_FACTORS = tuple(round(0.4 + 0.1 * i, 1) for i in range(9))


def voxel_centres_of(index: np.ndarray, grid: Grid) -> np.ndarray:
    xyz = np.stack(np.unravel_index(index, grid.shape), axis=1)
    return np.asarray(grid.range_min) + (xyz + 0.5) * grid.voxel_size


def gaussian_voxels(gt_voxels: list[np.ndarray], k: int, protocol, cam: np.ndarray, calibrate: bool):
    """Fit K Gaussians to each GT voxel set and splat them back (exact, default threshold).
    With ``calibrate``, all scales of an instance are multiplied by the factor of
    CALIBRATION_FACTORS whose splat has the highest IoU with the GT (first best wins).
    Returns the voxel sets and the Gaussians (means, scales, rotations: (N, K, ...), NaN padded)."""
    grid = protocol.grid
    if not gt_voxels:
        return [], (np.zeros((0, k, 3)), np.zeros((0, k, 3)), np.zeros((0, k, 4)))
    fits = [fit_gaussians(voxel_centres_of(v, grid), k, grid.voxel_size) for v in gt_voxels]
    means = np.stack([f[0] for f in fits])
    scales = np.stack([f[1] for f in fits])
    rots = np.stack([f[2] for f in fits])
    if not calibrate:
        return splat_instances(means, scales, rots, grid, protocol=protocol), (means, scales, rots)
    nf = len(CALIBRATION_FACTORS)
    fac = np.repeat(np.asarray(CALIBRATION_FACTORS)[None, :], len(fits), 0).reshape(-1)
    cand = splat_instances(np.repeat(means, nf, 0), np.repeat(scales, nf, 0) * fac[:, None, None],
                           np.repeat(rots, nf, 0), grid, protocol=protocol)
    out = []
    for n, gt in enumerate(gt_voxels):
        best = int(np.argmax([iou(cand[n * nf + j], gt, cam) for j in range(nf)]))
        out.append(cand[n * nf + best])
        scales[n] *= CALIBRATION_FACTORS[best]
    return out, (means, scales, rots)


def iou(pred: np.ndarray, gt: np.ndarray, cam: np.ndarray) -> float:
    """IoU of a prediction (AND-ed with the camera mask) with a camera-visible GT voxel set."""
    p = pred[cam[pred]]
    inter = len(np.intersect1d(p, gt, assume_unique=True))
    union = len(p) + len(gt) - inter
    return inter / union if union else 0.0


def ceiling_predictions(store, protocol, representation: str, k: int | None, calibrate: bool,
                        progress: bool = True, raw: dict | None = None):
    """Per sample token a SamplePrediction made from the GT; and per visible GT (label, IoU).
    ``raw``, if given, receives per token the prediction-file entry (voxels, or Gaussians)."""
    from guide_bench.formats.predictions import SamplePrediction  # noqa: PLC0415

    grid = protocol.grid
    centres = None
    if representation == "box":
        from guide_bench.core.geometry import box_voxels, voxel_centres  # noqa: PLC0415

        centres = voxel_centres(grid)
    preds, labels_out, ious_out = {}, [], []
    desc = representation if k is None else f"{representation} K={k}"
    for s in Progress(range(store.n_samples), resumable=True, desc=desc, disable=not progress):
        sl = store.instances(s)
        visible = [(n, v) for n in range(sl.start, sl.stop) if len(v := store.voxels(n))]
        ids = [n for n, _ in visible]
        gts = [v for _, v in visible]
        cam = store.camera_mask(s)
        labels = store.inst_label[ids].astype(np.int64)
        token = str(store.sample_token[s])
        if representation == "box":
            vox = box_voxels(store.inst_box[ids], grid, centres) if ids else []
            entry = {"voxels": vox}
        else:
            vox, (m, sc, r) = gaussian_voxels(gts, k, protocol, cam, calibrate)
            entry = {"gaussians": {"means": m, "scales": sc, "rotations": r}}
        if raw is not None:
            raw[token] = {"labels": labels, "scores": np.ones(len(ids)), **entry}
        off = np.zeros(len(ids) + 1, dtype=np.int64)
        np.cumsum([len(v) for v in vox], out=off[1:])
        flat = np.concatenate(vox).astype(np.int64) if vox else np.zeros(0, np.int64)
        preds[token] = SamplePrediction(labels, np.ones(len(ids)), off, flat)
        labels_out.extend(labels.tolist())
        ious_out.extend(iou(v, g, cam) for v, g in zip(vox, gts))
    return preds, np.asarray(labels_out, dtype=np.int64), np.asarray(ious_out)


def write_prediction_file(path: Path, results: dict, protocol) -> None:
    """A guide-bench prediction file (docs/score.md) of plain data, written atomically."""
    import pickle  # noqa: PLC0415

    from guide_bench.formats.predictions import file_meta  # noqa: PLC0415

    with atomic_write(path) as f:
        pickle.dump({"meta": file_meta(protocol), "results": results}, f, protocol=4)


def mean_iou_per_class(labels: np.ndarray, ious: np.ndarray, protocol) -> dict:
    out = {}
    for c, name in enumerate(protocol.detection_classes):
        sel = labels == c
        out[name] = {"mean_iou": float(ious[sel].mean()) if sel.any() else None, "n_gt": int(sel.sum())}
    return out
