"""Sample inputs for build-gt: boxes, names and poses from mmdet3d infos or the nuScenes tables.

Both sources end in the same record, :class:`SampleInput`, whose boxes are in the LIDAR_TOP
sensor frame as mmdet3d infos carry them (``[x, y, z, l, w, h, yaw]``, pitch and roll
dropped): tables are read through :mod:`guide_bench.formats.nuscenes` (the split rule and
the keyframe poses) and their global boxes taken into that frame (:func:`global_to_lidar`).
The box geometry (ego frame, voxel tests) is in :mod:`gt_builder.box_geometry`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.geometry import quat_conj, quat_mul, quat_to_matrix, rows_times
from guide_bench.core.protocol import Protocol
from guide_bench.core.safe_pickle import safe_load
from guide_bench.formats import nuscenes

log = logging.getLogger(__name__)

INFO_KEYS = (
    "token", "lidar_token", "timestamp", "scene_token", "gt_boxes", "gt_names", "instance_inds",
    "num_lidar_pts", "lidar2ego_translation", "lidar2ego_rotation",
    "ego2global_translation", "ego2global_rotation",
)


@dataclass(frozen=True)
class SampleInput:
    """One keyframe: its identity, poses and annotations in the order the sample lists them."""

    token: str
    lidar_token: str
    scene_name: str
    scene_token: str
    timestamp: int
    ego2global_translation: np.ndarray  # (3,)
    ego2global_rotation: np.ndarray  # (4,) w, x, y, z
    lidar2ego_translation: np.ndarray  # (3,)
    lidar2ego_rotation: np.ndarray  # (4,)
    gt_boxes: np.ndarray  # (N, 7) LIDAR frame [x, y, z, l, w, h, yaw]
    names: np.ndarray  # (N,) detection name, else the raw nuScenes category
    instance_inds: np.ndarray  # (N,) int64, index of the instance token in the instance table
    num_lidar_pts: np.ndarray  # (N,) int64
    ann_tokens: np.ndarray  # (N,) str ("" when the infos do not carry them)
    labels_path: str  # the Occ3D labels.npz of this sample
    where: str  # the file the record came from, for messages


# ----------------------------------------------------------------------------- classes


@dataclass(frozen=True)
class BoxClasses:
    """Per box: Occ3D class it claims, general-object code (-1: none), detection label (-1: none)."""

    occ_class: np.ndarray
    general_code: np.ndarray
    det_label: np.ndarray


def box_classes(names: np.ndarray, protocol: Protocol, where: str) -> BoxClasses:
    """Section 2 step 2: a detection name (or its raw category) claims its Occ3D class; one of
    the general categories claims class 0 with code 18 + k; any other name is an error."""
    bg = protocol.build_gt
    det = protocol.detection_classes
    occ_class = np.empty(len(names), np.int64)
    code = np.full(len(names), -1, np.int64)
    label = np.full(len(names), -1, np.int64)
    for n, name in enumerate(names.tolist()):
        det_name = name if name in det else protocol.category_to_detection.get(name)
        if det_name is not None:
            occ_class[n] = protocol.occ3d_index(det_name)
            label[n] = det.index(det_name)
        elif name in bg.general_categories:
            occ_class[n] = bg.general_occ3d_class
            code[n] = bg.general_code_base + bg.general_categories.index(name)
        else:
            raise UserError(
                f"{where}: annotation {n} has unknown category name {name!r}; expected one of the "
                f"detection classes, their nuScenes categories or the general categories "
                f"{list(bg.general_categories)}"
            )
    return BoxClasses(occ_class, code, label)


# ----------------------------------------------------------------------------- infos


def _arr(info: dict, key: str, where: str, dtype, n: int | None = None):
    """Field ``key`` as an array of ``dtype``; with ``n``, it must have shape (n,) (any empty
    array passes for n = 0)."""
    try:
        a = np.asarray(info[key], dtype=dtype)
    except (TypeError, ValueError) as e:
        raise UserError(f"{where}: field {key} cannot be read as {np.dtype(dtype).name} ({e})") from None
    if n is not None and a.shape != (n,):
        if not (n == 0 and a.size == 0):
            raise UserError(f"{where}: field {key} has shape {a.shape}, expected {(n,)}")
        a = a.reshape(n)
    return a


def sample_from_info(info, occ3d_dir: Path, where: str, token_index: dict | None,
                     protocol: Protocol) -> SampleInput:
    """Check one infos entry and turn it into a :class:`SampleInput`."""
    if not isinstance(info, dict):
        raise UserError(f"{where}: expected a dict per sample, got {type(info).__name__}")
    token = info.get("token", "?")
    where = f"{where} (sample {token})"
    missing = [k for k in INFO_KEYS if k not in info]
    if missing:
        raise UserError(f"{where}: infos entry lacks {missing}")
    if not info["lidar_token"]:
        raise UserError(f"{where}: sample has no LIDAR_TOP (empty lidar_token)")
    gt = _arr(info, "gt_boxes", where, np.float64)
    if gt.size == 0:
        gt = gt.reshape(0, 7)
    if gt.ndim != 2 or gt.shape[1] < 7:
        raise UserError(f"{where}: field gt_boxes has shape {gt.shape}, expected (N, 7)")
    gt = gt[:, :7]  # infos with velocities carry (N, 9); the builder uses the first 7
    if not np.isfinite(gt).all():
        raise UserError(f"{where}: field gt_boxes has non-finite values")
    n = len(gt)
    names = _arr(info, "gt_names", where, str, n)
    inst = _arr(info, "instance_inds", where, np.int64, n)
    npts = _arr(info, "num_lidar_pts", where, np.int64, n)
    anns = _arr(info, "ann_tokens", where, str, n) if "ann_tokens" in info else np.full(n, "")
    box_classes(names, protocol, where)  # unknown names fail here, not per worker
    scene_name = info.get("scene_name")
    if scene_name:
        labels = occ3d_dir / scene_name / str(token) / "labels.npz"
    else:  # GUIDE's own infos carry no scene name: find the sample in the Occ3D tree
        found = (token_index or {}).get(str(token))
        if found is None:
            raise FileNotFoundError(f"{where}: no Occ3D labels for this sample under {occ3d_dir}")
        labels = found
        scene_name = found.parent.parent.name
    try:
        timestamp = int(info["timestamp"])
    except (TypeError, ValueError):
        raise UserError(f"{where}: field timestamp {info['timestamp']!r} is not an integer") from None
    return SampleInput(
        token=str(token),
        lidar_token=str(info["lidar_token"]),
        scene_name=str(scene_name),
        scene_token=str(info["scene_token"]),
        timestamp=timestamp,
        ego2global_translation=_arr(info, "ego2global_translation", where, np.float64, 3),
        ego2global_rotation=_arr(info, "ego2global_rotation", where, np.float64, 4),
        lidar2ego_translation=_arr(info, "lidar2ego_translation", where, np.float64, 3),
        lidar2ego_rotation=_arr(info, "lidar2ego_rotation", where, np.float64, 4),
        gt_boxes=np.ascontiguousarray(gt),
        names=names,
        instance_inds=inst,
        num_lidar_pts=npts,
        ann_tokens=anns,
        labels_path=str(labels),
        where=where,
    )


def occ3d_token_index(occ3d_dir: Path) -> dict[str, Path]:
    """sample token -> labels.npz for an Occ3D tree ``<scene>/<token>/labels.npz``."""
    index = {}
    if not occ3d_dir.is_dir():
        raise FileNotFoundError(f"Occ3D directory {occ3d_dir} does not exist")
    for scene in sorted(os.scandir(occ3d_dir), key=lambda e: e.name):
        if scene.is_dir():
            for tok in os.scandir(scene.path):
                if tok.is_dir():
                    index[tok.name] = Path(tok.path) / "labels.npz"
    return index


def load_infos(path: str | os.PathLike, occ3d_dir: str | os.PathLike,
               protocol: Protocol) -> tuple[list[SampleInput], dict]:
    """Samples of an mmdet3d / GUIDE infos pickle (restricted unpickler), checked."""
    path, occ3d_dir = Path(path), Path(occ3d_dir)
    data = safe_load(path)
    infos = data.get("infos") if isinstance(data, dict) else data
    if not isinstance(infos, list):
        raise UserError(f"{path}: expected a dict with an 'infos' list (mmdet3d infos), got "
                         f"{type(data).__name__}")
    index = None
    if any(isinstance(i, dict) and not i.get("scene_name") for i in infos):
        index = occ3d_token_index(occ3d_dir)
    samples = [sample_from_info(info, occ3d_dir, f"{path}: infos[{n}]", index, protocol)
               for n, info in enumerate(infos)]
    meta = data.get("metadata", {}) if isinstance(data, dict) else {}
    return samples, (meta if isinstance(meta, dict) else {})


def split_from_infos_name(path: str | os.PathLike) -> str:
    m = re.search(r"infos_([A-Za-z0-9]+)", Path(path).stem)
    return m.group(1) if m else Path(path).stem


# ----------------------------------------------------------------------------- tables


def load_devkit(dataroot: str | os.PathLike, version: str, split: str,
                occ3d_dir: str | os.PathLike, protocol: Protocol) -> list[SampleInput]:
    """Samples of ``split`` read from the nuScenes tables (boxes global -> LIDAR frame), in the
    order of :func:`guide_bench.formats.nuscenes.keyframes` (the split rule is there). The tables
    are checked first (guide_bench.formats.nusc_tables): a broken table fails in one line."""
    from guide_bench.formats.nusc_tables import load_tables

    tables = nuscenes.Tables.of_devkit(load_tables(dataroot, version))
    occ3d_dir = Path(occ3d_dir)
    out = []
    for k in nuscenes.keyframes(tables, split):
        out.append(_infos_names(_devkit_sample(tables, k, occ3d_dir), protocol))
        box_classes(out[-1].names, protocol, out[-1].where)
    return out


def _infos_names(s: SampleInput, protocol: Protocol) -> SampleInput:
    """Names as the mmdet3d converter writes them into infos: the detection name where the
    category has one, else the raw category (SparseOcc's tool skips raw names)."""
    names = [protocol.category_to_detection.get(n, n) for n in s.names.tolist()]
    return dataclasses.replace(s, names=np.array(names, dtype=str).reshape(len(names)))


def _devkit_sample(tables: nuscenes.Tables, k: nuscenes.Keyframe, occ3d_dir: Path) -> SampleInput:
    where = f"{tables.where} (sample {k.token})"
    anns = tables.annotations(k.token)
    n = len(anns)
    f = np.float64
    centre = np.array([a["translation"] for a in anns], f).reshape(n, 3)
    wlh = np.array([a["size"] for a in anns], f).reshape(n, 3)
    q = np.array([a["rotation"] for a in anns], f).reshape(n, 4)
    gt = global_to_lidar(centre, wlh, q, k.ego2global_translation, k.ego2global_rotation,
                         k.lidar2ego_translation, k.lidar2ego_rotation)
    if not np.isfinite(gt).all():
        raise UserError(f"{where}: an annotation or pose has non-finite values")
    return SampleInput(
        token=k.token,
        lidar_token=k.lidar_token,
        scene_name=k.scene_name,
        scene_token=k.scene_token,
        timestamp=k.timestamp,
        ego2global_translation=k.ego2global_translation,
        ego2global_rotation=k.ego2global_rotation,
        lidar2ego_translation=k.lidar2ego_translation,
        lidar2ego_rotation=k.lidar2ego_rotation,
        gt_boxes=gt,
        names=np.array([tables.category_name(a) for a in anns], dtype=str).reshape(n),
        instance_inds=np.array([tables.index("instance", a["instance_token"]) for a in anns],
                               np.int64).reshape(n),
        num_lidar_pts=np.array([a["num_lidar_pts"] for a in anns], np.int64).reshape(n),
        ann_tokens=np.array([a["token"] for a in anns], dtype=str).reshape(n),
        labels_path=str(occ3d_dir / k.scene_name / k.token / "labels.npz"),
        where=where,
    )


def global_to_lidar(centre_g, wlh, q_g, pose_t, pose_q, cs_t, cs_q) -> np.ndarray:
    """Global annotation boxes -> mmdet3d infos ``gt_boxes`` in the LIDAR_TOP frame, as
    ``nusc.get_sample_data`` + the converter do: centre through the inverse ego pose and
    inverse calibrated sensor, size reordered to (l, w, h), yaw = pyquaternion's
    ``yaw_pitch_roll[0]`` of the sensor-frame orientation (pitch and roll dropped)."""
    R_p, R_c = quat_to_matrix(pose_q), quat_to_matrix(cs_q)
    c = rows_times(rows_times(centre_g - pose_t, R_p) - cs_t, R_c)  # row-vector form of R^T (x - t)
    q = quat_mul(quat_conj(cs_q), quat_mul(quat_conj(pose_q), q_g))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q.T
    yaw = np.arctan2(2 * (w * z - x * y), 1 - 2 * (y ** 2 + z ** 2))  # pyquaternion's formula
    return np.concatenate([c, wlh[:, [1, 0, 2]], yaw[:, None]], axis=1).reshape(-1, 7)
