"""Ray origins of SparseOcc's RayIoU (docs/ray_metrics.md): the LIDAR_TOP positions of every keyframe
of the sample's scene, in the sample's ego frame, at most 8.

Poses come from an mmdet3d infos pickle or the nuScenes tables. The arithmetic follows the
released ``EgoPoseDataset``: 4x4 matrices from pyquaternion rotation matrices, the inverse
of the reference lidar pose by ``np.linalg.inv``, each other frame's lidar position in the
reference lidar frame rounded to float32, then taken into the reference ego frame.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.safe_pickle import safe_load
from guide_bench.formats import nuscenes

MAX_ORIGINS = 8
XY_BOUND = 39.0  # metres: origins with |x| or |y| >= this are dropped
_KEYS = ("token", "timestamp", "scene_token", "lidar2ego_translation", "lidar2ego_rotation",
         "ego2global_translation", "ego2global_rotation")


@dataclass(frozen=True)
class Keyframe:
    token: str
    timestamp: int
    lidar2ego_t: np.ndarray
    lidar2ego_q: np.ndarray  # w, x, y, z
    ego2global_t: np.ndarray
    ego2global_q: np.ndarray


class ScenePoses:
    """Keyframes grouped by scene, each scene in timestamp order."""

    def __init__(self, frames: dict[str, list[Keyframe]], where: str):
        self.where = where
        self.scenes = {s: sorted(f, key=lambda k: (k.timestamp, k.token)) for s, f in frames.items()}
        self.index = {k.token: (s, i) for s, fs in self.scenes.items() for i, k in enumerate(fs)}
        self._lidar_to_global: dict[str, np.ndarray] = {}

    def __contains__(self, token: str) -> bool:
        return token in self.index

    def origins(self, token: str) -> np.ndarray:
        """(T, 3) float64 ego-frame origins of sample ``token``, T <= 8."""
        if token not in self.index:
            raise UserError(f"{self.where}: no keyframe pose for sample {token}")
        scene, ref = self.index[token]
        frames = self.scenes[scene]
        ref_lidar_from_global = np.linalg.inv(self._pose(frames[ref]))
        ref_ego_from_lidar = _matrix(frames[ref].lidar2ego_t, frames[ref].lidar2ego_q)
        out = []
        for i, k in enumerate(frames):
            if i == ref:
                o = np.zeros(3, np.float32)
            else:
                o = np.array(ref_lidar_from_global.dot(self._pose(k))[:3, 3], dtype=np.float32)
            pad = np.ones(4)
            pad[:3] = o
            o = np.dot(ref_ego_from_lidar[:3], pad.T).T
            if abs(o[0]) < XY_BOUND and abs(o[1]) < XY_BOUND:
                out.append(o)
        if not out:
            return np.zeros((0, 3))
        if len(out) > MAX_ORIGINS:
            out = [out[i] for i in np.round(np.linspace(0, len(out) - 1, MAX_ORIGINS)).astype(np.int64)]
        return np.stack(out)

    def _pose(self, k: Keyframe) -> np.ndarray:
        """global_from_lidar of a keyframe (cached)."""
        m = self._lidar_to_global.get(k.token)
        if m is None:
            m = _matrix(k.ego2global_t, k.ego2global_q).dot(_matrix(k.lidar2ego_t, k.lidar2ego_q))
            self._lidar_to_global[k.token] = m
        return m


def _matrix(t, q) -> np.ndarray:
    from pyquaternion import Quaternion

    m = np.eye(4)
    m[:3, :3] = Quaternion(np.asarray(q, np.float64)).rotation_matrix
    m[:3, 3] = np.asarray(t, np.float64)
    return m


def _vec(info, key, n, where):
    try:
        a = np.asarray(info[key], np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise UserError(f"{where}: field {key} is not numeric ({e})") from None
    if a.shape != (n,) or not np.isfinite(a).all():
        raise UserError(f"{where}: field {key} must be {n} finite numbers")
    return a


def poses_from_infos(path: str | os.PathLike) -> ScenePoses:
    """Keyframe poses of every sample of an mmdet3d infos pickle (restricted unpickler)."""
    path = Path(path)
    data = safe_load(path)
    infos = data.get("infos") if isinstance(data, dict) else data
    if not isinstance(infos, list):
        raise UserError(f"{path}: expected a dict with an 'infos' list (mmdet3d infos)")
    frames: dict[str, list[Keyframe]] = {}
    for n, info in enumerate(infos):
        where = f"{path}: infos[{n}]"
        if not isinstance(info, dict) or any(k not in info for k in _KEYS):
            raise UserError(f"{where}: entry lacks one of {list(_KEYS)}")
        try:
            ts = int(info["timestamp"])
        except (TypeError, ValueError):
            raise UserError(f"{where}: field timestamp is not an integer") from None
        frames.setdefault(str(info["scene_token"]), []).append(Keyframe(
            str(info["token"]), ts, _vec(info, "lidar2ego_translation", 3, where),
            _vec(info, "lidar2ego_rotation", 4, where), _vec(info, "ego2global_translation", 3, where),
            _vec(info, "ego2global_rotation", 4, where)))
    return ScenePoses(frames, str(path))


def poses_from_tables(dataroot: str | os.PathLike, version: str) -> ScenePoses:
    """Keyframe poses of every sample of the nuScenes tables (LIDAR_TOP ego pose and calibration)."""
    tables = nuscenes.Tables(dataroot, version)
    frames: dict[str, list[Keyframe]] = {}
    for k in nuscenes.keyframes(tables, nuscenes.ALL):
        frames.setdefault(k.scene_token, []).append(Keyframe(
            k.token, k.timestamp, k.lidar2ego_translation, k.lidar2ego_rotation,
            k.ego2global_translation, k.ego2global_rotation))
    return ScenePoses(frames, tables.where)


def load_poses(source: str | os.PathLike, version: str = "v1.0-trainval") -> ScenePoses:
    """An infos .pkl file, or a nuScenes dataroot holding ``version``."""
    source = Path(source)
    if source.is_dir():
        return poses_from_tables(source, version)
    if not source.exists():
        raise FileNotFoundError(f"ray origins: {source} does not exist "
                                "(an infos .pkl or a nuScenes dataroot)")
    return poses_from_infos(source)
