"""Model output -> guide-bench predictions (docs/model.md, "Post-processing": the released decoder).

Last layer; top ``top_k`` queries by max sigmoid; ``score = cls * sigmoid(centerness)``
re-sorted; boxes ``[x, y, z, l, w, h, yaw, vx, vy, vz]`` (ego); ``cls_scores`` = max sigmoid of
the same query (quirks "fixed") or, as the released decoder emits them, in the earlier top-k
order, so ``cls_scores[j]`` is the j-th largest max sigmoid, not box j's (quirks "release").
Occupancy: instances with ``score > occ_score_threshold`` and centre strictly inside the
post-filter range, splatted with the ``guide-cuda`` convention (guide_bench.splat).
"""

from __future__ import annotations

import numpy as np
import torch

from guide_bench.core.errors import UserError
from guide_bench.model import state as S

TOP_K = 300
OCC_SCORE_THRESHOLD = 0.2
OCC_RANGE = (-45.0, -45.0, -5.0, 45.0, 45.0, 8.0)


def decode_boxes(box: torch.Tensor) -> torch.Tensor:
    """State (11) -> ``[x, y, z, l, w, h, yaw, vx, vy, vz]``."""
    yaw = torch.atan2(box[..., S.SIN], box[..., S.COS])
    return torch.cat([box[..., S.POS], box[..., S.SIZE].exp(), yaw[..., None], box[..., S.VEL]], dim=-1)


def _wide(t: torch.Tensor) -> torch.Tensor:
    """Half precision to float32; float32 and float64 kept (float64 runs stay exact)."""
    return t.float() if t.dtype in (torch.float16, torch.bfloat16) else t


@torch.no_grad()
def decode(out: dict, top_k: int = TOP_K, layer: int = -1, quirks: str = "fixed") -> list[dict]:
    """Per sample numpy arrays: boxes (n, 10), labels, scores, cls_scores, track_ids and,
    for a Gaussian layer, gs_means / gs_scales / gs_quats (n, K, .). ``quirks``: "release"
    emits cls_scores in the top-k order (the released decoder), "fixed" aligned with the boxes."""
    if quirks not in ("release", "fixed"):
        raise UserError(f"quirks must be 'release' or 'fixed', not {quirks!r}")
    last = out["layers"][layer]
    prob = _wide(last["cls"]).sigmoid()
    cls_scores, labels = prob.max(dim=-1)
    k = min(top_k, prob.shape[1])
    top, idx = cls_scores.topk(k, dim=1)
    scores = top
    if last.get("quality") is not None:
        centerness = _wide(last["quality"][..., 0]).gather(1, idx).sigmoid()
        scores, order = (top * centerness).sort(dim=1, descending=True)
        idx = idx.gather(1, order)
        if quirks == "fixed":
            top = top.gather(1, order)
    boxes = decode_boxes(_wide(last["box"]))
    ids = out.get("track_ids")
    result = []
    for b in range(prob.shape[0]):
        i = idx[b]
        d = {"boxes": boxes[b, i].cpu().numpy().astype(np.float64),
             "labels": labels[b, i].cpu().numpy().astype(np.int64),
             "scores": scores[b].cpu().numpy().astype(np.float64),
             "cls_scores": top[b].cpu().numpy().astype(np.float64),
             "track_ids": (ids[b, i].cpu().numpy().astype(np.int64) if ids is not None
                           else np.full(len(i), -1, np.int64))}
        if last.get("gs_mean") is not None:
            d["gs_means"] = _wide(last["gs_mean"][b, i]).cpu().numpy().astype(np.float64)
            d["gs_scales"] = _wide(last["gs_scale"][b, i]).cpu().numpy().astype(np.float64)
            d["gs_quats"] = _wide(last["gs_quat"][b, i]).cpu().numpy().astype(np.float64)
        result.append(d)  # a fresh dict per sample (the release aliases one dict over the batch)
    return result


def occupancy_mask(dec: dict, score_threshold: float = OCC_SCORE_THRESHOLD,
                   box_range=OCC_RANGE) -> np.ndarray:
    """Instances that get voxels: score strictly above the threshold, centre strictly in range."""
    c = dec["boxes"][:, :3]
    lo, hi = np.asarray(box_range[:3]), np.asarray(box_range[3:])
    return (dec["scores"] > score_threshold) & np.all((c > lo) & (c < hi), axis=1)


def label_map(class_names, protocol) -> np.ndarray:
    """Model class index -> protocol detection class index (by name)."""
    det = list(protocol.detection_classes)
    missing = [c for c in class_names if c not in det]
    if missing:
        raise UserError(f"model classes {missing} are not detection classes of protocol {protocol.name}")
    return np.array([det.index(c) for c in class_names], np.int64)


VOXELS_FROM = ("gaussians", "boxes")


def to_prediction(dec: dict, protocol, class_names, with_gaussians: bool = False,
                  voxels_from: str = "gaussians", occ_threshold: float = OCC_SCORE_THRESHOLD) -> dict:
    """Keyword arguments of :meth:`PredictionWriter.add` for one decoded sample. ``voxels_from``
    "boxes" voxelises the model's own boxes (voxel centres inside the box, as the ``box``
    ceiling does) instead of splatting its Gaussians: the same instances, scores and boxes.
    ``occ_threshold``: instances with a score strictly above it get voxels (the release: 0.2)."""
    from guide_bench.splat import splat_instances

    if voxels_from not in VOXELS_FROM:
        raise UserError(f"voxels_from must be one of {list(VOXELS_FROM)}, got {voxels_from!r}")

    lab = label_map(class_names, protocol)
    labels = lab[dec["labels"]]
    boxes = dec["boxes"]
    det = {"boxes": boxes[:, :9], "labels": labels, "scores": dec["scores"],
           "cls_scores": dec["cls_scores"], "track_ids": dec["track_ids"]}
    keep = occupancy_mask(dec, occ_threshold)
    kwargs = {"labels": labels[keep], "scores": dec["scores"][keep], "detections": det}
    if voxels_from == "boxes":
        from guide_bench.core.geometry import box_voxels  # noqa: PLC0415  (points_in_box, as build-gt)

        kwargs["voxels"] = box_voxels(boxes[keep, :7], protocol.grid)
        return kwargs
    if "gs_means" not in dec:
        kwargs["voxels"] = [np.zeros(0, np.int64)] * int(keep.sum())
        return kwargs
    means, scales, quats = dec["gs_means"][keep], dec["gs_scales"][keep], dec["gs_quats"][keep]
    threads = torch.get_num_threads()
    try:
        kwargs["voxels"] = splat_instances(means, scales, quats, protocol.grid, convention="guide-cuda",
                                           labels=labels[keep], boxes=boxes[keep, :7], protocol=protocol,
                                           parallel=False)
    finally:
        # numba's OpenMP layer sets the process-wide OpenMP thread count torch uses too
        torch.set_num_threads(threads)
    if with_gaussians:
        kwargs["gaussians"] = {"means": means.astype(np.float32), "scales": scales.astype(np.float32),
                               "rotations": quats.astype(np.float32),
                               "boxes": boxes[keep, :7].astype(np.float32)}
    return kwargs
