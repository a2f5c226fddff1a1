"""The compact GT store: everything scoring needs, in one ``.npz`` per split.

Written by ``guide-bench build-gt``, read by ``score``, ``ceiling`` and ``report``, so that
scoring never opens thousands of labels.npz files or the nuScenes tables. Format and
version are documented in docs/formats.md; :func:`read_gt_store` checks both, and every
array's dtype, shape and offsets, before anything uses it.

Voxel indices are linear C-order indices into the grid ``[x, y, z]``:
``index = (x * ny + y) * nz + z``.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write, read_npy_member, zip_add_array, zip_add_bytes

FORMAT = "guide-bench-gt-store"
VERSION = 1

# name -> (dtype kind, ndim); dtype kinds: "U" str, "i" signed int, "f" float, "u" uint8.
_ARRAYS = {
    "sample_token": ("U", 1),
    "scene_name": ("U", 1),
    "scene_token": ("U", 1),
    "lidar_token": ("U", 1),
    "timestamp": ("i", 1),
    "ego2global_translation": ("f", 2),
    "ego2global_rotation": ("f", 2),
    "inst_offsets": ("i", 1),
    "inst_label": ("i", 1),
    "inst_id": ("i", 1),
    "inst_ann_token": ("U", 1),
    "inst_box": ("f", 2),
    "inst_num_lidar_pts": ("i", 1),
    "vox_offsets": ("i", 1),
    "vox_index": ("i", 1),
    "camera_bits": ("u", 2),
    "fg_offsets": ("i", 1),
    "fg_index": ("i", 1),
    "fg_class": ("u", 1),
}


@dataclass(frozen=True, eq=False)
class GTStore:
    """Evaluation GT of one split.

    Samples (S) are in evaluation order (timestamp). Evaluation GT instances (N) are grouped
    by sample: sample s owns instances ``inst_offsets[s]:inst_offsets[s+1]``, in the order the
    sample lists its annotations. Instance n owns voxels ``vox_offsets[n]:vox_offsets[n+1]``
    of ``vox_index`` (sorted, already AND-ed with mask_camera; empty for a hidden GT).
    ``inst_label`` indexes the protocol's detection classes (GUIDE order); ``inst_box`` is
    ``[x, y, z, l, w, h, yaw]`` in the ego frame of the LIDAR_TOP keyframe.
    ``camera_bits[s]`` is ``np.packbits`` of the flattened mask_camera of sample s.
    ``fg_*`` hold, per sample, the camera-visible voxels whose Occ3D semantics is one of the
    foreground classes (``fg_class``, Occ3D index), for mIoU. Every attribute and helper is
    listed in docs/formats.md.
    """

    meta: dict
    sample_token: np.ndarray
    scene_name: np.ndarray
    scene_token: np.ndarray
    lidar_token: np.ndarray
    timestamp: np.ndarray
    ego2global_translation: np.ndarray
    ego2global_rotation: np.ndarray
    inst_offsets: np.ndarray
    inst_label: np.ndarray
    inst_id: np.ndarray
    inst_ann_token: np.ndarray
    inst_box: np.ndarray
    inst_num_lidar_pts: np.ndarray
    vox_offsets: np.ndarray
    vox_index: np.ndarray
    camera_bits: np.ndarray
    fg_offsets: np.ndarray
    fg_index: np.ndarray
    fg_class: np.ndarray

    @property
    def n_samples(self) -> int:
        return len(self.sample_token)

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        return tuple(self.meta["grid_shape"])

    def instances(self, s: int) -> slice:
        return slice(int(self.inst_offsets[s]), int(self.inst_offsets[s + 1]))

    def voxels(self, n: int) -> np.ndarray:
        return self.vox_index[self.vox_offsets[n] : self.vox_offsets[n + 1]]

    def camera_mask(self, s: int) -> np.ndarray:
        """Flat boolean mask_camera of sample s."""
        n = int(np.prod(self.grid_shape))
        return np.unpackbits(self.camera_bits[s], count=n).astype(bool)

    def foreground(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        sl = slice(int(self.fg_offsets[s]), int(self.fg_offsets[s + 1]))
        return self.fg_index[sl], self.fg_class[sl]

    def n_instances_per_sample(self) -> np.ndarray:
        return np.diff(self.inst_offsets)


def write_gt_store(path: str | os.PathLike, store: GTStore) -> None:
    """Write atomically (temp file, then rename); same inputs give the same bytes."""
    _validate(store, str(path))
    arrays = {f.name: getattr(store, f.name) for f in fields(store) if f.name != "meta"}
    meta = dict(store.meta, format=FORMAT, version=VERSION)
    with atomic_write(path) as f, zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zip_add_bytes(zf, "meta.json", json.dumps(meta, sort_keys=True).encode())
        for name, arr in arrays.items():
            zip_add_array(zf, f"{name}.npy", arr)


def read_gt_store(path: str | os.PathLike) -> GTStore:
    """Read and check a GT store; a directory holding exactly one store is accepted."""
    path = resolve_store_path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            meta = _read_meta(zf, path)
            if meta.get("format") != FORMAT:
                raise UserError(f"{path}: not a guide-bench GT store (format {meta.get('format')!r})")
            if meta.get("version") != VERSION:
                raise UserError(
                    f"{path}: GT store version {meta.get('version')!r}, this guide-bench reads "
                    f"version {VERSION}; rebuild it with `guide-bench build-gt`"
                )
            missing = sorted(f"{k}.npy" for k in _ARRAYS if f"{k}.npy" not in zf.namelist())
            if missing:
                raise UserError(f"{path}: GT store lacks {missing}")
            arrays = _read_members(zf, list(_ARRAYS))
    except (zipfile.BadZipFile, KeyError, EOFError, OSError, zlib.error) as e:  # zlib: a broken deflate
        raise UserError(f"{path}: corrupt GT store ({e})") from None
    store = GTStore(meta=meta, **arrays)
    _validate(store, str(path))
    return store


def _read_meta(zf: zipfile.ZipFile, path) -> dict:
    try:
        meta = json.loads(zf.read("meta.json"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: corrupt GT store (meta.json: {e})") from None
    if not isinstance(meta, dict):
        raise UserError(f"{path}: GT store member meta.json holds a {type(meta).__name__}, "
                         "expected an object")
    return meta


def resolve_store_path(path: str | os.PathLike, split: str | None = None) -> Path:
    """The GT store file ``path`` names: the file itself, or in a directory the store of
    ``split`` (``gt_store_<split>.npz``, as build-gt names it), else its only ``gt_store*.npz``.
    ValueError if a directory holds none, or several and none of ``split``; FileNotFoundError if
    nothing is at ``path``."""
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob("gt_store*.npz"))
        if split is not None and (path / f"gt_store_{split}.npz") in found:
            return path / f"gt_store_{split}.npz"
        if len(found) == 1:
            return found[0]
        if not found:
            raise UserError(f"{path}: no gt_store*.npz in the directory (`guide-bench build-gt` writes one)")
        names = ", ".join(f.name for f in found)
        which = f"none is gt_store_{split}.npz" if split is not None else "name the file, or give the split"
        raise UserError(f"{path}: {len(found)} GT stores in the directory ({names}); {which}")
    if not path.exists():
        raise FileNotFoundError(f"GT store {path} does not exist")
    return path


def _validate(st: GTStore, where: str) -> None:
    for name, (kind, ndim) in _ARRAYS.items():
        arr = getattr(st, name)
        if not isinstance(arr, np.ndarray) or arr.ndim != ndim:
            raise UserError(f"{where}: field {name} must be a {ndim}-d array")
        ok = {"U": arr.dtype.kind == "U", "i": arr.dtype.kind == "i",
              "f": arr.dtype.kind == "f", "u": arr.dtype == np.uint8}[kind]
        if not ok:
            raise UserError(f"{where}: field {name} has dtype {arr.dtype}, expected kind {kind}")
    if "grid_shape" not in st.meta:
        raise UserError(f"{where}: meta lacks grid_shape")
    S, V = st.n_samples, int(np.prod(st.meta["grid_shape"]))
    for name in ("scene_name", "scene_token", "lidar_token", "timestamp"):
        _expect_len(where, name, getattr(st, name), S)
    _expect_len(where, "ego2global_translation", st.ego2global_translation, S, (3,))
    _expect_len(where, "ego2global_rotation", st.ego2global_rotation, S, (4,))
    _expect_len(where, "camera_bits", st.camera_bits, S, ((V + 7) // 8,))
    N = _check_offsets(where, "inst_offsets", st.inst_offsets, S)
    for name in ("inst_label", "inst_id", "inst_ann_token", "inst_num_lidar_pts"):
        _expect_len(where, name, getattr(st, name), N)
    _expect_len(where, "inst_box", st.inst_box, N, (7,))
    _expect_len(where, "vox_index", st.vox_index, _check_offsets(where, "vox_offsets", st.vox_offsets, N))
    _expect_len(where, "fg_index", st.fg_index, _check_offsets(where, "fg_offsets", st.fg_offsets, S))
    _expect_len(where, "fg_class", st.fg_class, len(st.fg_index))
    for name in ("vox_index", "fg_index"):
        arr = getattr(st, name)
        if arr.size and (arr.min() < 0 or arr.max() >= V):
            raise UserError(f"{where}: field {name} has voxel indices outside the grid")
    if len(set(st.sample_token.tolist())) != S:
        raise UserError(f"{where}: duplicate sample tokens")


def _expect_len(where, name, arr, n, tail=()):
    if arr.shape != (n, *tail):
        raise UserError(f"{where}: field {name} has shape {arr.shape}, expected {(n, *tail)}")


def _check_offsets(where, name, off, n) -> int:
    if off.shape != (n + 1,) or off[0] != 0 or np.any(np.diff(off) < 0):
        raise UserError(f"{where}: field {name} must be {n + 1} non-decreasing offsets from 0")
    return int(off[-1])


def _read_members(zf: zipfile.ZipFile, names: list[str]) -> dict[str, np.ndarray]:
    """``<name>.npy`` members, inflated on two threads (zlib releases the GIL; a val store's
    members inflate to ~1 GB), largest first."""
    from concurrent.futures import ThreadPoolExecutor

    largest_first = sorted(names, key=lambda n: -zf.getinfo(f"{n}.npy").file_size)
    try:
        with ThreadPoolExecutor(2) as pool:
            done = dict(zip(largest_first, pool.map(lambda n: read_npy_member(zf, f"{n}.npy"),
                                                    largest_first)))
    except ValueError as e:  # a bad .npy header (read_npy_member names the member)
        raise UserError(f"{zf.filename}: corrupt GT store ({e})") from None
    return {n: done[n] for n in names}
