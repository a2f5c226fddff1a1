"""Reader for Occ3D ``labels.npz`` files (semantics, mask_lidar, mask_camera)."""

from __future__ import annotations

import os
import zipfile
import zlib
from dataclasses import dataclass

import numpy as np

from guide_bench.core.protocol import load_protocol

KEYS = ("semantics", "mask_lidar", "mask_camera")


@dataclass(frozen=True)
class Occ3DLabels:
    semantics: np.ndarray  # uint8 (X, Y, Z), Occ3D class indices
    mask_lidar: np.ndarray  # uint8 0/1
    mask_camera: np.ndarray  # uint8 0/1


def read_occ3d_labels(path: str | os.PathLike, sample: str | None = None, shape=None) -> Occ3DLabels:
    """Read and check one Occ3D labels file; errors name the file, the sample and the field."""
    shape = tuple(shape or load_protocol().grid.shape)
    n_classes = len(load_protocol().occ3d_classes)
    where = f"{path}" + (f" (sample {sample})" if sample else "")
    if not os.path.exists(path):
        raise FileNotFoundError(f"Occ3D labels file {where} does not exist")
    try:
        if not zipfile.is_zipfile(path):
            raise zipfile.BadZipFile("not a zip archive")
        with np.load(path, allow_pickle=False) as z:
            files = list(z.files)
            arrays = {k: z[k] for k in KEYS if k in files}
    # zlib.error: a broken deflate stream; ValueError: a broken .npy header or an object array
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error) as e:
        raise ValueError(f"{where}: corrupt labels.npz ({e})") from None
    missing = [k for k in KEYS if k not in files]
    if missing:
        raise ValueError(f"{where}: missing field(s) {missing} (has {sorted(files)})")
    for k, a in arrays.items():
        if a.shape != shape:
            raise ValueError(f"{where}: field {k} has shape {a.shape}, expected {shape}")
        if a.dtype != np.uint8:
            raise ValueError(f"{where}: field {k} has dtype {a.dtype}, expected uint8")
    if arrays["semantics"].max() >= n_classes:
        raise ValueError(
            f"{where}: field semantics has class {int(arrays['semantics'].max())}, "
            f"Occ3D has {n_classes} classes"
        )
    for k in ("mask_lidar", "mask_camera"):
        if arrays[k].max() > 1:
            raise ValueError(f"{where}: field {k} must be 0/1, has {int(arrays[k].max())}")
    return Occ3DLabels(**arrays)
