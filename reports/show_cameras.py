"""The six cameras of one sample with its GT and predicted boxes projected, and the voxels by
outcome (``guide-bench show --nusc DIR``).

Every box and grid of the toolkit is in the ego frame of the sample's LIDAR_TOP keyframe. A
point there goes to a camera image as the nuScenes devkit takes an annotation there: to the
global frame (the keyframe's ego pose), into the ego frame at the camera's timestamp (the
inverse of its ego pose), into the camera (the inverse of its calibration), then through the
intrinsic matrix, divided by depth. A box is drawn in a camera when its eight corners are all in
front of it (depth > 0.1 m), as the devkit's ``BoxVisibility.ANY`` needs at least one corner in
the image. Voxel centres are drawn as dots in their outcome's colour (at most 4000 per outcome,
evenly thinned).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guide_bench.core.geometry import quat_to_matrix

CAMERAS = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")
MIN_DEPTH_M = 0.1
MAX_POINTS = 4000
# corners: x (length) +-, y (width) +-, z (height) +-; the 12 edges between them
_SIGNS = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], np.float64)
EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8) if np.abs(_SIGNS[i] - _SIGNS[j]).sum() == 2]


@dataclass
class CameraView:
    """One camera image with what is drawn over it, in pixels of that image."""

    channel: str
    image: np.ndarray
    gt_boxes: list[np.ndarray]    # each (12, 2, 2): the box's edges
    pred_boxes: list[np.ndarray]
    points: dict[str, np.ndarray]  # outcome -> (n, 2)


def box_corners(box) -> np.ndarray:
    """(8, 3) corners of ``[x, y, z, l, w, h, yaw, ...]`` (z the centre, yaw the length axis's
    heading about +z)."""
    x, y, z, length, width, height, yaw = (float(v) for v in box[:7])
    c, s = np.cos(yaw), np.sin(yaw)
    local = _SIGNS * np.array([length, width, height]) / 2
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return local @ rot.T + np.array([x, y, z])


def ego_to_camera(record, ego_t, ego_q) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with camera = R @ ego + t, from the keyframe's ego pose ``ego_t``, ``ego_q``
    (w, x, y, z) and the camera's nuscenes SensorRecord."""
    r_e2g, t_e2g = quat_to_matrix(ego_q), np.asarray(ego_t, np.float64)
    r_ce, t_ce = quat_to_matrix(record.ego2global_rotation), record.ego2global_translation
    r_s, t_s = quat_to_matrix(record.sensor2ego_rotation), record.sensor2ego_translation
    # global = R_e2g p + t_e2g; camera ego = R_ce^T (global - t_ce); camera = R_s^T (camera ego - t_s)
    r = r_s.T @ r_ce.T @ r_e2g
    t = r_s.T @ (r_ce.T @ (t_e2g - t_ce) - t_s)
    return r, t


def project(points: np.ndarray, r: np.ndarray, t: np.ndarray, intrinsic: np.ndarray):
    """(uv (n, 2) pixels, depth (n,) metres) of ego-frame points."""
    cam = np.asarray(points, np.float64) @ r.T + t
    depth = cam[:, 2]
    uvw = cam @ np.asarray(intrinsic, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, depth


def box_segments(box, r, t, intrinsic) -> np.ndarray | None:
    """(12, 2, 2) pixel edges of a box, None when a corner is not in front of the camera."""
    uv, depth = project(box_corners(box), r, t, intrinsic)
    if (depth <= MIN_DEPTH_M).any():
        return None
    return np.stack([np.stack([uv[i], uv[j]]) for i, j in EDGES])


def _in_image(seg: np.ndarray, w: int, h: int) -> bool:
    return bool(((seg[..., 0] >= 0) & (seg[..., 0] < w) & (seg[..., 1] >= 0) & (seg[..., 1] < h)).any())


def voxel_centres(vox, shape, grid_range) -> np.ndarray:
    """(n, 3) ego-frame metres of linear voxel indices."""
    lo, hi = np.asarray(grid_range[0]), np.asarray(grid_range[1])
    ijk = np.stack(np.unravel_index(np.asarray(vox, np.int64), shape), axis=1)
    return lo + (ijk + 0.5) * (hi - lo) / np.asarray(shape)


def camera_views(tables, token: str, ego_t, ego_q, gt_boxes, pred_boxes, outcome_vox: dict, shape,
                 grid_range) -> list[CameraView]:
    """The six CameraViews of sample ``token`` (nuscenes Tables of the dataset): GT and predicted
    boxes (ego frame, rows ``[x, y, z, l, w, h, yaw, ...]``) and the voxels of each outcome."""
    from matplotlib.image import imread

    from guide_bench.formats.nuscenes import sensor_records

    records = sensor_records(tables, tables.get("sample", token), CAMERAS)
    centres = {}
    for k, vox in outcome_vox.items():
        vox = np.asarray(vox, np.int64)
        if len(vox) > MAX_POINTS:
            vox = vox[np.linspace(0, len(vox) - 1, MAX_POINTS).astype(np.int64)]
        centres[k] = voxel_centres(vox, shape, grid_range)
    out = []
    for ch in CAMERAS:
        rec = records[ch]
        path = Path(tables.root) / rec.filename
        if not path.is_file():
            raise FileNotFoundError(f"{path}: the {ch} image of sample {token} is not there")
        image = imread(path)
        h, w = image.shape[:2]
        k = np.array(rec.intrinsic, np.float64)
        if rec.size is not None and rec.size != (w, h):  # the image resized since: scale the intrinsic
            k[0] *= w / rec.size[0]
            k[1] *= h / rec.size[1]
        r, t = ego_to_camera(rec, ego_t, ego_q)
        boxes = []
        for group in (gt_boxes, pred_boxes):
            segs = [box_segments(b, r, t, k) for b in group]
            boxes.append([s for s in segs if s is not None and _in_image(s, w, h)])
        pts = {}
        for name, c in centres.items():
            uv, depth = project(c, r, t, k) if len(c) else (np.zeros((0, 2)), np.zeros(0))
            keep = (depth > MIN_DEPTH_M) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            pts[name] = uv[keep]
        out.append(CameraView(ch, image, boxes[0], boxes[1], pts))
    return out


def draw_cameras(axes, cams: list[CameraView], colours: dict[str, str]) -> None:
    """Each camera into its axis: the image, the voxel dots by outcome (gid ``points:<outcome>``),
    GT boxes in white over black (gid ``gt-boxes``), predicted boxes dashed (``pred-boxes``)."""
    from matplotlib.collections import LineCollection

    for ax, cam in zip(axes, cams):
        h, w = cam.image.shape[:2]
        ax.imshow(cam.image, extent=(0, w, h, 0), interpolation="bilinear")
        for name, uv in cam.points.items():
            if len(uv):
                ax.scatter(uv[:, 0], uv[:, 1], s=3.0, c=colours[name], linewidths=0, alpha=0.8,
                           gid=f"points:{name}")
        if cam.gt_boxes:
            segs = np.concatenate(cam.gt_boxes)
            ax.add_collection(LineCollection(segs, colors="k", linewidths=1.6), autolim=False)
            ax.add_collection(LineCollection(segs, colors="w", linewidths=0.7, gid="gt-boxes"), autolim=False)
        if cam.pred_boxes:
            ax.add_collection(LineCollection(np.concatenate(cam.pred_boxes), colors="#E69F00", linewidths=0.9,
                                             linestyles=(0, (3, 2)), gid="pred-boxes"), autolim=False)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_axis_off()
        ax.set_title(f"{cam.channel}: {len(cam.gt_boxes)} GT, {len(cam.pred_boxes)} predicted boxes",
                     fontsize=8)
