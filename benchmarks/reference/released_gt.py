"""A plain restatement of the released instance-GT algorithms (GUIDE's and SparseOcc's), as the
slow, obviously-correct reference the numba builder is tested and benchmarked against.

Written from PROTOCOL.md section 2 and the facts read in the released tools: nuScenes devkit
``Box`` objects built from the infos boxes, ``points_in_box`` over *all* candidate voxels, a
python loop over boxes, float32 voxel centres over the whole grid computed per sample.
"""

from __future__ import annotations

import numpy as np
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import points_in_box
from pyquaternion import Quaternion


def float32_centres(protocol) -> np.ndarray:
    """(X, Y, Z, 3) float32 voxel centres of the whole grid: ((i + 0.5) / n) * size + lo."""
    g = protocol.grid
    axes = []
    for lo, hi, n in zip(g.range_min, g.range_max, g.shape):
        t = (np.arange(n, dtype=np.float32) + np.float32(0.5)) / np.float32(n)
        axes.append(t * np.float32(hi - lo) + np.float32(lo))
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def ego_boxes(sample) -> list[Box]:
    """Devkit boxes from infos-layout LIDAR-frame boxes, moved into the ego frame."""
    out = []
    for b in np.asarray(sample.gt_boxes, np.float64):
        box = Box(center=[b[0], b[1], b[2]], size=[b[3], b[4], b[5]],
                  orientation=Quaternion(axis=[0, 0, 1], radians=-b[6] - np.pi / 2).inverse)
        box.rotate(Quaternion(sample.lidar2ego_rotation))
        box.translate(np.asarray(sample.lidar2ego_translation, np.float64))
        out.append(box)
    return out


def _name_class(name, protocol):
    bg = protocol.build_gt
    det = name if name in protocol.detection_classes else protocol.category_to_detection.get(name)
    if det is not None:
        return protocol.occ3d_index(det), None, True
    return bg.general_occ3d_class, bg.general_code_base + bg.general_categories.index(name), False


def reference_guide(sample, semantics: np.ndarray, protocol, nearest: bool = False):
    """GUIDE convention: returns (semantics, instances int64 with -1 = none)."""
    bg = protocol.build_gt
    sem = semantics.copy()
    inst = -np.ones(sem.shape, np.int64)
    pts = float32_centres(protocol)
    where = np.where(sem < bg.candidate_semantics_below)
    f_sem, f_inst, f_pts = sem[where], inst[where], pts[where]
    recorded = []  # (enlarged box, class, code, id)
    for n, box in enumerate(ego_boxes(sample)):
        occ, code, _ = _name_class(str(sample.names[n]), protocol)
        m = points_in_box(box, f_pts.T)
        m &= f_sem == occ
        m &= f_inst == -1
        if m.sum() > 0:
            f_inst[m] = sample.instance_inds[n]
            if code is not None:
                f_sem[m] = code
            big = box.copy()
            big.wlh = big.wlh + bg.pass2_enlarge_m
            recorded.append((big, occ, code, sample.instance_inds[n]))
    _pass2(f_sem, f_inst, f_pts, recorded, -1, nearest)
    sem[where], inst[where] = f_sem, f_inst
    return sem, inst


def _pass2(f_sem, f_inst, f_pts, recorded, none, nearest):
    open_ = np.where(f_inst == none)
    o_pts, o_sem = f_pts[open_], f_sem[open_]
    o_inst = np.full(len(o_pts), none, np.int64)
    best = np.full(len(o_pts), 1e8)
    for big, occ, code, ident in recorded:
        m = points_in_box(big, o_pts.T)
        m[o_sem != occ] = False
        if nearest:
            d = np.sum((big.center - o_pts) ** 2, axis=-1)
            m[d >= best] = False
            best[m] = d[m]
        if code is not None:
            o_sem[m] = code
        o_inst[m] = ident
    f_sem[open_], f_inst[open_] = o_sem, o_inst


def reference_sparseocc(sample, semantics: np.ndarray, protocol):
    """SparseOcc convention: returns (semantics, instances as int64, 0 = none, not yet uint8)."""
    bg = protocol.build_gt
    sem = semantics.copy()
    inst = np.zeros(sem.shape, np.int64)
    pts = float32_centres(protocol)
    where = np.where(sem < bg.free_semantics_from)
    f_sem, f_inst, f_pts = sem[where], inst[where], pts[where]
    recorded, next_id = [], 1
    for n, box in enumerate(ego_boxes(sample)):
        occ, _, is_det = _name_class(str(sample.names[n]), protocol)
        if not is_det:
            continue
        m = points_in_box(box, f_pts.T)
        m &= f_sem == occ
        m &= f_inst == 0
        if m.sum() > 0:
            f_inst[m] = next_id
            big = box.copy()
            big.wlh = big.wlh + bg.sparseocc_pass2_enlarge_m
            recorded.append((big, occ, None, next_id))
            next_id += 1
    det = {protocol.occ3d_index(c) for c in protocol.detection_classes}
    for c in range(bg.free_semantics_from):
        if c not in det and (semantics == c).any():
            f_inst[f_sem == c] = next_id
            next_id += 1
    _pass2(f_sem, f_inst, f_pts, recorded, 0, True)
    sem[where], inst[where] = f_sem, f_inst
    return sem, inst
