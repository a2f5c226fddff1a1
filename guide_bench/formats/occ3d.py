"""Readers for Occ3D ``labels.npz`` files (semantics, mask_lidar, mask_camera) and ``gts`` trees."""

from __future__ import annotations

import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import read_npy_member
from guide_bench.core.protocol import Protocol

KEYS = ("semantics", "mask_lidar", "mask_camera")


@dataclass(frozen=True)
class Occ3DLabels:
    semantics: np.ndarray  # uint8 (X, Y, Z), Occ3D class indices
    mask_lidar: np.ndarray  # uint8 0/1
    mask_camera: np.ndarray  # uint8 0/1


def read_occ3d_labels(path: str | os.PathLike, protocol: Protocol, sample: str | None = None) -> Occ3DLabels:
    """Read and check one Occ3D labels file against ``protocol`` (its grid shape and Occ3D class
    count); errors name the file, the sample and the field. Safe to call from several threads
    (members are read with core.fileio.read_npy_member)."""
    shape = tuple(protocol.grid.shape)
    n_classes = len(protocol.occ3d_classes)
    where = f"{path}" + (f" (sample {sample})" if sample else "")
    if not os.path.exists(path):
        raise FileNotFoundError(f"Occ3D labels file {where} does not exist")
    arrays, names = read_npz_fields(path, where, KEYS, "corrupt labels.npz")
    missing = [k for k in KEYS if k not in arrays]
    if missing:
        raise UserError(f"{where}: missing field(s) {missing} (has {names})")
    for k in KEYS:
        a = arrays[k]
        if a.shape != shape:
            raise UserError(f"{where}: field {k} has shape {a.shape}, expected {shape}")
        if a.dtype != np.uint8:
            raise UserError(f"{where}: field {k} has dtype {a.dtype}, expected uint8")
    if arrays["semantics"].max() >= n_classes:
        raise UserError(
            f"{where}: field semantics has class {int(arrays['semantics'].max())}, "
            f"Occ3D has {n_classes} classes"
        )
    for k in ("mask_lidar", "mask_camera"):
        if arrays[k].max() > 1:
            raise UserError(f"{where}: field {k} must be 0/1, has {int(arrays[k].max())}")
    return Occ3DLabels(**{k: arrays[k] for k in KEYS})


def read_npz_fields(path, where: str, wanted, corrupt: str = "corrupt .npz"):
    """``(arrays, names)``: the members of an .npz named in ``wanted`` (None: all) and the names
    of all its members, read without np.load (thread-safe). A file that is not a readable npz,
    or an object-array member: ValueError naming ``where``."""
    try:
        with zipfile.ZipFile(path) as z:
            members = {n[:-4]: n for n in z.namelist() if n.endswith(".npy")}
            arrays = {}
            for k, n in members.items():
                if wanted is None or k in wanted:
                    try:
                        arrays[k] = read_npy_member(z, n)
                    except ValueError as e:
                        raise UserError(f"{where}: field {k}: {e}") from None
            return arrays, sorted(members)
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
        raise UserError(f"{where}: {corrupt} ({e})") from None


class Occ3DTree:
    """An Occ3D ``gts`` tree: ``<root>/<scene_name>/<sample_token>/labels.npz``.

    ``samples``: the (scene, token) pairs that have a labels.npz, sorted; ``get(scene, token)``
    reads and checks one against ``protocol`` (:func:`read_occ3d_labels`); ``scene_of(token)``
    finds a token's scene.
    """

    def __init__(self, root: str | os.PathLike, protocol: Protocol):
        self.root = Path(root)
        self.protocol = protocol
        if not self.root.is_dir():
            raise FileNotFoundError(f"Occ3D gts directory {self.root} does not exist")
        samples = []
        for scene in os.scandir(self.root):
            if scene.is_dir():
                samples += [(scene.name, t.name) for t in os.scandir(scene.path)
                            if t.is_dir() and os.path.isfile(os.path.join(t.path, "labels.npz"))]
        self.samples = sorted(samples)
        self._scene_of = {}
        for scene, token in self.samples:
            if token in self._scene_of:
                first = self._scene_of[token]
                raise UserError(f"{self.root}: sample {token} is in scenes {first} and {scene}")
            self._scene_of[token] = scene

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def tokens(self) -> list[str]:
        return [t for _, t in self.samples]

    def scene_of(self, token: str) -> str | None:
        return self._scene_of.get(token)

    def path(self, scene: str, token: str) -> Path:
        return self.root / scene / token / "labels.npz"

    def get(self, scene: str, token: str) -> Occ3DLabels:
        return read_occ3d_labels(self.path(scene, token), self.protocol, sample=token)
