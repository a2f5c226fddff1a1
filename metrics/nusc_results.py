"""nuScenes results JSON (docs/protocol.md section 7): the evaluated split, boxes to the global frame,
the detection / tracking results files, and checks of a user's own results file.

Box layout (ego frame of the sample's LIDAR_TOP keyframe): ``[x, y, z, l, w, h, yaw, vx, vy]``,
centre in metres, yaw about +z of the box's length axis (nuScenes convention), velocity in
m/s. nuScenes stores sizes as ``(w, l, h)``; the conversion takes care of the order.
Guards the devkit's silent traps on its input: samples missing from (or foreign to) the
results (the devkit stops on a bare assert; we name the samples) and timestamps not in
microseconds (the devkit's GT velocities would silently go wrong; we check the keyframe
spacing).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write
from guide_bench.core.geometry import quat_mul, quat_to_matrix
from guide_bench.core.protocol import Protocol
from guide_bench.formats import nuscenes

# Keyframes are ~0.5 s apart; accept 10 ms .. 10 s when read as microseconds.
_KEYFRAME_SPACING_US = (1e4, 1e7)
_BOX_COLUMNS = 9


@dataclass(frozen=True)
class SampleInfo:
    """One sample of the evaluated split, with its LIDAR_TOP ego pose (global frame)."""

    token: str
    scene_token: str
    timestamp: int
    translation: np.ndarray  # (3,)
    rotation: np.ndarray  # (4,) quaternion w, x, y, z


# ----------------------------------------------------------------------------- geometry


def ego_boxes_to_global(boxes: np.ndarray, translation, rotation) -> dict[str, np.ndarray]:
    """Ego-frame boxes (D, 9) -> global ``translation`` (D,3), ``size`` (D,3) as nuScenes
    (w, l, h), ``rotation`` (D,4) w,x,y,z and ``velocity`` (D,2), through the ego pose."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, _BOX_COLUMNS)
    R = quat_to_matrix(rotation)
    centre = boxes[:, :3] @ R.T + np.asarray(translation, dtype=np.float64)
    half = boxes[:, 6] / 2
    q_yaw = np.stack([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], axis=-1)
    q_pose = np.asarray(rotation, dtype=np.float64) / np.linalg.norm(rotation)
    q = quat_mul(np.broadcast_to(q_pose, q_yaw.shape), q_yaw)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)  # one sign per rotation: w >= 0
    vel = np.zeros((len(boxes), 3))
    vel[:, :2] = boxes[:, 7:9]
    velocity = (vel @ R.T)[:, :2]
    size = boxes[:, [4, 3, 5]]  # l, w, h -> nuScenes w, l, h
    return {"translation": centre, "size": size, "rotation": q, "velocity": velocity}


# ----------------------------------------------------------------------------- the split


def split_samples(nusc, split: str) -> list[SampleInfo]:
    """Samples of ``split`` of a devkit ``NuScenes`` (the split rule of
    :mod:`guide_bench.formats.nuscenes`; ``all`` is refused, the devkit evaluates named splits),
    ordered by timestamp, with their LIDAR_TOP ego poses. Checks what the devkit leaves to asserts."""
    nuscenes.eval_set(nusc.version, split)  # refuses a split the devkit cannot evaluate
    tables = nuscenes.Tables.of_devkit(nusc)
    out = [SampleInfo(k.token, k.scene_token, k.timestamp, k.ego2global_translation, k.ego2global_rotation)
           for k in nuscenes.keyframes(tables, split)]
    out.sort(key=lambda s: (s.timestamp, s.token))
    check_timestamps(out, f"nuScenes {nusc.version} at {nusc.dataroot}")
    return out


def check_timestamps(samples: list[SampleInfo], where: str) -> None:
    """Refuse timestamps that are not microseconds (the devkit divides by 1e6 silently)."""
    by_scene: dict[str, list[int]] = {}
    for s in samples:
        by_scene.setdefault(s.scene_token, []).append(s.timestamp)
    gaps = np.concatenate([np.diff(sorted(t)) for t in by_scene.values()] + [np.zeros(0)])
    if gaps.size == 0:
        return
    if np.any(gaps <= 0):
        raise UserError(f"{where}: two keyframes of one scene share a timestamp; timestamps must be "
                         "strictly increasing microseconds")
    median = float(np.median(gaps))
    lo, hi = _KEYFRAME_SPACING_US
    if not lo <= median <= hi:
        raise UserError(
            f"{where}: keyframes are a median {median:g} timestamp units apart; nuScenes timestamps are "
            f"microseconds (~500000 between keyframes). The devkit would compute wrong GT velocities."
        )


# ----------------------------------------------------------------------------- results JSON


def _check_detections(det: dict, token: str, n_classes: int, want_tracks: bool) -> dict:
    where = f"sample {token}: detections"
    if not isinstance(det, dict):
        raise UserError(f"{where} must be a dict, got {type(det).__name__}")
    for key in ("boxes", "labels", "scores"):
        if key not in det:
            raise UserError(f"{where} lack field {key!r}")
    boxes = np.asarray(det["boxes"], dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, _BOX_COLUMNS)
    if boxes.ndim != 2 or boxes.shape[1] != _BOX_COLUMNS:
        raise UserError(f"{where}: field 'boxes' has shape {boxes.shape}, expected (D, 9) "
                         "[x, y, z, l, w, h, yaw, vx, vy]")
    D = len(boxes)
    out = {"boxes": boxes}
    for key, kind in (("labels", "i"), ("scores", "f"), ("cls_scores", "f"), ("track_ids", "i")):
        if key not in det or det[key] is None:
            continue
        arr = np.asarray(det[key]).reshape(-1)
        if arr.shape != (D,):
            raise UserError(f"{where}: field {key!r} has {arr.size} values for {D} boxes")
        if kind == "i" and arr.size and arr.dtype.kind not in "iu":
            raise UserError(f"{where}: field {key!r} must be integers, got dtype {arr.dtype}")
        out[key] = arr.astype(np.int64 if kind == "i" else np.float64)
    if not np.all(np.isfinite(boxes)):
        raise UserError(f"{where}: field 'boxes' has non-finite values")
    if D and np.any(boxes[:, 3:6] <= 0):
        raise UserError(f"{where}: field 'boxes' has sizes <= 0")
    for key in ("scores", "cls_scores"):
        if key in out and not np.all(np.isfinite(out[key])):
            raise UserError(f"{where}: field {key!r} has non-finite values")
    if D and (out["labels"].min() < 0 or out["labels"].max() >= n_classes):
        raise UserError(f"{where}: field 'labels' outside 0..{n_classes - 1} (detection classes)")
    if want_tracks and "track_ids" not in out:
        raise UserError(f"{where} lack field 'track_ids' (needed for tracking)")
    return out


def _order_top(scores: np.ndarray, keep: np.ndarray, limit: int) -> np.ndarray:
    """Indices of the kept boxes, highest score first (stable), at most ``limit``."""
    idx = np.flatnonzero(keep)
    idx = idx[np.argsort(-scores[idx], kind="stable")]
    return idx[:limit]


def build_results(
    detections: dict,
    samples: list[SampleInfo],
    task: str,
    protocol: Protocol,
    attributes: dict | None = None,
) -> dict:
    """The nuScenes results JSON (as a dict) for ``task`` "detection" or "tracking".

    ``detections``: sample token -> {"boxes" (D,9) ego, "labels" (D,) GUIDE-order class
    indices, "scores" (D,), optional "cls_scores" (D,), "track_ids" (D,)}. Every sample of
    ``samples`` is present (empty list when it has no boxes); samples not in the split are an
    error. At most ``max_boxes_per_sample`` boxes per sample, the highest scores kept.
    Detection attributes are the class default of the protocol unless ``attributes`` gives,
    per sample token, one attribute name per box. Tracking keeps boxes of the tracking
    classes whose classification score (``cls_scores`` if given, else ``scores``) is >= the
    protocol's threshold.
    """
    if task not in ("detection", "tracking"):
        raise UserError(f"task must be 'detection' or 'tracking', got {task!r}")
    p = protocol
    cfg = p.detection
    classes = p.detection_classes
    tokens = {s.token for s in samples}
    foreign = [t for t in detections if t not in tokens]
    if foreign:
        raise UserError(
            f"detections for {len(foreign)} samples not in the evaluated split, e.g. {foreign[:3]}"
        )
    tracking = task == "tracking"
    track_cls = np.array([c in cfg.tracking_classes for c in classes])
    results = {}
    for s in samples:
        det = detections.get(s.token)
        if det is None:
            results[s.token] = []
            continue
        det = _check_detections(det, s.token, len(classes), tracking)
        scores = det["scores"]
        keep = np.ones(len(scores), dtype=bool)
        if tracking:
            cls_scores = det.get("cls_scores", scores)
            keep = track_cls[det["labels"]] & (cls_scores >= cfg.tracking_min_score)
        idx = _order_top(scores, keep, cfg.max_boxes_per_sample)
        g = ego_boxes_to_global(det["boxes"][idx], s.translation, s.rotation)
        attrs = None if attributes is None else attributes.get(s.token)
        if attrs is not None and len(attrs) != len(det["boxes"]):
            raise UserError(f"sample {s.token}: {len(attrs)} attributes for {len(det['boxes'])} boxes")
        recs = []
        for j, i in enumerate(idx):
            name = classes[det["labels"][i]]
            rec = {
                "sample_token": s.token,
                "translation": g["translation"][j].tolist(),
                "size": g["size"][j].tolist(),
                "rotation": g["rotation"][j].tolist(),
                "velocity": g["velocity"][j].tolist(),
            }
            if tracking:
                rec.update(tracking_name=name, tracking_score=float(scores[i]),
                           tracking_id=str(int(det["track_ids"][i])))
            else:
                attr = cfg.default_attributes[name] if attrs is None else attrs[i]
                rec.update(detection_name=name, detection_score=float(scores[i]), attribute_name=attr)
            recs.append(rec)
        results[s.token] = recs
    meta = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
            "use_external": False}
    return {"meta": meta, "results": results}


def write_results(path: str | os.PathLike, results: dict) -> None:
    text = json.dumps(results)  # dumps, not dump: only the one-shot encoder is json's C one (3x faster)
    with atomic_write(path, "w") as f:
        f.write(text)


def check_results_file(path: str | os.PathLike, samples: list[SampleInfo], task: str,
                       protocol: Protocol) -> None:
    """Check a user's results JSON before the devkit sees it (its checks are bare asserts)."""
    p = protocol
    try:
        with open(path) as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not isinstance(data.get("results"), dict) or "meta" not in data:
        raise UserError(f"{path}: a nuScenes results file is an object with 'meta' and 'results' (a dict)")
    res = data["results"]
    tokens = [s.token for s in samples]
    missing = [t for t in tokens if t not in res]
    if missing:
        raise UserError(f"{path}: {len(missing)} of {len(tokens)} samples of the split are missing from "
                         f"'results' (give an empty list for a sample without boxes), e.g. {missing[:3]}")
    extra = sorted(set(res) - set(tokens))
    if extra:
        raise UserError(f"{path}: 'results' has {len(extra)} samples not in the split, e.g. {extra[:3]}")
    name_key = "detection_name" if task == "detection" else "tracking_name"
    allowed = set(p.detection_classes if task == "detection" else p.detection.tracking_classes)
    limit = p.detection.max_boxes_per_sample
    for t, boxes in res.items():
        if not isinstance(boxes, list):
            raise UserError(f"{path}: results[{t!r}] must be a list of boxes")
        if len(boxes) > limit:
            raise UserError(f"{path}: sample {t} has {len(boxes)} boxes, at most {limit} allowed")
        for b in boxes:
            if not isinstance(b, dict) or b.get(name_key) not in allowed:
                got = b.get(name_key) if isinstance(b, dict) else b
                raise UserError(f"{path}: sample {t}: a box has {name_key} {got!r}, expected one of "
                                 f"{sorted(allowed)}")


def has_tracks(detections: dict) -> bool:
    """Whether the boxes carry track ids (then tracking is evaluated). Track ids in some samples
    but not in others are an error: tracking would silently lose those samples."""
    with_boxes = {t: d for t, d in detections.items()
                  if d is not None and len(np.asarray(d.get("scores", []))) > 0}
    lacking = [t for t, d in with_boxes.items() if d.get("track_ids") is None]
    if lacking and len(lacking) < len(with_boxes):
        raise UserError(f"detections of {len(lacking)} of {len(with_boxes)} samples with boxes lack "
                         f"'track_ids' (e.g. sample {lacking[0]}); give track ids everywhere or nowhere")
    return bool(with_boxes) and not lacking
