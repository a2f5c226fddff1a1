"""The "degraded-gt" baseline predictor: the GT, degraded the way a detector errs.

The demo's predictions, made in seconds without a network: scores neither 0 nor 1, errors of
known kinds. This predictor reads the GT store and, deterministically from a seed:

- misses objects (per-class miss rate, higher for small and rare classes, and with distance);
- adds false positives (random class, position and heading, class-typical size, low scores);
- perturbs the boxes (centre noise growing with distance, relative size noise, heading
  noise with occasional 180 degree flips, velocity noise);
- shapes each instance either from its noisy box (the voxels whose centres fall inside) or
  from the GT voxels shifted by the centre error, thinned and grown at the border;
- scores each prediction by its quality (centre error) plus noise, so ranking is informative;
- gives boxes velocities (finite differences of the GT centres over the scene) and track ids
  (the GT instance, with occasional identity switches) for detection and tracking.

It is a *baseline for the plumbing*, not a model: its numbers say nothing about any method.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from guide_bench.core import geometry
from guide_bench.core.geometry import quat_to_matrix, rows_times
from guide_bench.core.protocol import Protocol
from guide_bench.formats.gt_store import GTStore

log = logging.getLogger(__name__)

NAME = "degraded-gt"


@dataclass(frozen=True)
class BaselineConfig:
    miss_rate: float = 0.12  # base probability to miss an object
    miss_small_extra: float = 0.10  # extra for pedestrians, cones, bikes (objects under 1 m wide)
    miss_per_10m: float = 0.03  # extra per 10 m of distance
    fp_per_sample: float = 4.0  # Poisson mean of false positives per sample
    centre_sigma: float = 0.15  # metres at the ego
    centre_sigma_per_10m: float = 0.04
    size_sigma: float = 0.08  # relative
    yaw_sigma: float = 0.08  # radians
    yaw_flip: float = 0.03  # probability of a 180 degree heading error
    vel_sigma: float = 0.4  # m/s
    box_shape: float = 0.5  # probability that an instance's voxels come from its box
    voxel_drop: float = 0.15  # GT-voxel shapes: fraction of voxels dropped
    voxel_grow: float = 0.25  # GT-voxel shapes: border voxels added, as a fraction of the shape
    id_switch: float = 0.03  # per frame probability that a track gets a new id
    score_noise: float = 0.12


# ----------------------------------------------------------------------------- geometry


def box_voxels(box: np.ndarray, protocol: Protocol) -> np.ndarray:
    """Linear indices of the voxels whose centres lie inside ``box`` [x,y,z,l,w,h,yaw,...] (ego):
    :func:`guide_bench.core.geometry.box_voxels` in its ``"centred"`` convention (float64 centres,
    ``|u| <= l/2``), the one this baseline has always used: its numbers stay the same."""
    return geometry.box_voxels(box[:7], protocol.grid, boundary="centred")[0]


def _perturb_voxels(vox: np.ndarray, shift_m: np.ndarray, cfg: BaselineConfig, rng, protocol) -> np.ndarray:
    """GT voxels shifted by the centre error (whole voxels), thinned, and grown at the border."""
    shape = np.asarray(protocol.grid.shape)
    ijk = np.stack(np.unravel_index(vox, shape), -1)
    ijk = ijk + np.round(shift_m / protocol.grid.voxel_size).astype(int)
    ijk = ijk[rng.random(len(ijk)) >= cfg.voxel_drop]
    n_grow = int(round(cfg.voxel_grow * len(vox)))
    if n_grow and len(ijk):
        seeds = ijk[rng.integers(0, len(ijk), n_grow)]
        steps = np.eye(3, dtype=int)[rng.integers(0, 3, n_grow)] * rng.choice([-1, 1], (n_grow, 1))
        ijk = np.concatenate([ijk, seeds + steps])
    ok = np.all((ijk >= 0) & (ijk < shape), axis=1)
    ijk = ijk[ok]
    return np.unique(np.ravel_multi_index(ijk.T, shape)) if len(ijk) else np.zeros(0, dtype=np.int64)


# ----------------------------------------------------------------------------- GT motion


def gt_velocities(store: GTStore) -> np.ndarray:
    """(N, 2) ego-frame velocity of every GT instance: centred finite difference of its global
    centre over the neighbouring samples of its scene (one-sided at the ends, 0 if alone)."""
    N = len(store.inst_label)
    centres = np.zeros((N, 3))
    sample_of = np.zeros(N, dtype=np.int64)
    rots = [quat_to_matrix(q) for q in store.ego2global_rotation]
    for s in range(store.n_samples):
        sl = store.instances(s)
        centres[sl] = rows_times(store.inst_box[sl, :3], rots[s].T) + store.ego2global_translation[s]
        sample_of[sl] = s
    t = store.timestamp.astype(np.float64) * 1e-6
    track: dict[tuple[str, int], list[int]] = {}
    for n in range(N):
        track.setdefault((str(store.scene_name[sample_of[n]]), int(store.inst_id[n])), []).append(n)
    vel = np.zeros((N, 2))
    for members in track.values():
        members.sort(key=lambda n: t[sample_of[n]])
        for k, n in enumerate(members):
            a, b = members[max(k - 1, 0)], members[min(k + 1, len(members) - 1)]
            dt = t[sample_of[b]] - t[sample_of[a]]
            if a == b or dt <= 0:
                continue
            v_global = (centres[b] - centres[a]) / dt
            vel[n] = (rots[sample_of[n]].T @ v_global)[:2]  # into the sample's ego frame
    return vel


def _class_sizes(store: GTStore, n_classes: int) -> np.ndarray:
    """Median (l, w, h) per class in the store; 1 m cube for a class without GT."""
    out = np.ones((n_classes, 3))
    for c in range(n_classes):
        m = store.inst_label == c
        if m.any():
            out[c] = np.median(store.inst_box[m, 3:6], axis=0)
    return out


# ----------------------------------------------------------------------------- the predictor


def degraded_gt_predictions(store: GTStore, protocol: Protocol, seed: int = 0,
                            config: BaselineConfig | None = None) -> dict:
    """Per sample token: ``labels``, ``scores``, ``voxels`` (list of linear index arrays) and
    ``detections`` (boxes (D,9) ego, labels, scores, cls_scores, track_ids) — the layout of
    the guide-bench prediction file. Same store and seed, same predictions."""
    cfg = config or BaselineConfig()
    p = protocol
    rng = np.random.default_rng(seed)
    n_cls = len(p.detection_classes)
    sizes = _class_sizes(store, n_cls)
    vel = gt_velocities(store)
    track_id: dict[tuple[str, int], int] = {}
    next_id = [0]

    def new_id():
        next_id[0] += 1
        return next_id[0]

    results = {}
    for s in range(store.n_samples):
        results[str(store.sample_token[s])] = _sample(store, s, vel, sizes, track_id, new_id, cfg, rng, p)
    return results


def _sample(store, s, vel, sizes, track_id, new_id, cfg, rng, p) -> dict:
    sl = store.instances(s)
    scene = str(store.scene_name[s])
    boxes, labels, scores, voxels, tids = [], [], [], [], []
    for n in range(sl.start, sl.stop):
        gt = store.inst_box[n]
        dist = float(np.hypot(gt[0], gt[1]))
        small = gt[4] < 1.0
        p_miss = cfg.miss_rate + cfg.miss_small_extra * small + cfg.miss_per_10m * dist / 10
        key = (scene, int(store.inst_id[n]))
        if key not in track_id or rng.random() < cfg.id_switch:
            track_id[key] = new_id()
        if rng.random() < p_miss:
            continue
        sigma = cfg.centre_sigma + cfg.centre_sigma_per_10m * dist / 10
        err = rng.normal(0, sigma, 3) * np.array([1, 1, 0.5])
        size = gt[3:6] * np.exp(rng.normal(0, cfg.size_sigma, 3))
        yaw = gt[6] + rng.normal(0, cfg.yaw_sigma) + (np.pi if rng.random() < cfg.yaw_flip else 0.0)
        v = vel[n] + rng.normal(0, cfg.vel_sigma, 2)
        box = np.concatenate([gt[:3] + err, size, [yaw], v])
        quality = np.exp(-0.5 * (np.linalg.norm(err[:2]) / 0.5) ** 2)
        score = float(np.clip(0.3 + 0.6 * quality + rng.normal(0, cfg.score_noise), 0.02, 0.99))
        gt_vox = store.voxels(n)
        if rng.random() < cfg.box_shape or len(gt_vox) == 0:
            vox = box_voxels(box, p)
        else:
            vox = _perturb_voxels(gt_vox, err, cfg, rng, p)
        boxes.append(box)
        labels.append(int(store.inst_label[n]))
        scores.append(score)
        voxels.append(vox)
        tids.append(track_id[key])
    for _ in range(rng.poisson(cfg.fp_per_sample)):
        c = int(rng.integers(0, len(sizes)))
        r, a = rng.uniform(3, 40), rng.uniform(-np.pi, np.pi)
        size = sizes[c] * np.exp(rng.normal(0, cfg.size_sigma, 3))
        box = np.array([r * np.cos(a), r * np.sin(a), size[2] / 2 - 0.5 + rng.normal(0, 0.3), *size,
                        rng.uniform(-np.pi, np.pi), *rng.normal(0, 1.0, 2)])
        boxes.append(box)
        labels.append(c)
        scores.append(float(rng.uniform(0.05, 0.45)))
        voxels.append(box_voxels(box, p))
        tids.append(new_id())
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
    labels = np.asarray(labels, dtype=np.int64)
    scores = np.asarray(scores, dtype=np.float64)
    det = {"boxes": boxes, "labels": labels, "scores": scores,
           "cls_scores": np.clip(scores + rng.normal(0, 0.05, len(scores)), 0, 1),
           "track_ids": np.asarray(tids, dtype=np.int64)}
    return {"labels": labels.copy(), "scores": scores.copy(), "voxels": voxels, "detections": det}


def write_baseline(store: GTStore, path, protocol: Protocol, seed: int = 0,
                   config: BaselineConfig | None = None) -> dict:
    """Write the baseline's predictions as a guide-bench prediction file; returns them too."""
    p = protocol
    preds = degraded_gt_predictions(store, p, seed, config)
    from guide_bench.formats.predictions import PredictionWriter

    dataset = store.meta.get("dataset")  # the GT's dataset is the baseline's (formats.dataset_id)
    with PredictionWriter(path, p, meta={"dataset": dataset} if dataset else None) as w:
        for token, e in preds.items():
            w.add(token, e["labels"], e["scores"], e["voxels"], detections=e["detections"])
    log.info("%s baseline (seed %d): %d samples -> %s", NAME, seed, len(preds), path)
    return preds
