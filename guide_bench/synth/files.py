"""Byte-reproducible writers: npz with fixed zip timestamps, a grayscale PNG, JSON tables."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np

from guide_bench.core import fileio
from guide_bench.core.fileio import atomic_write


def write_npz(path, arrays: dict[str, np.ndarray]) -> None:
    """Occ3D labels: ``fileio.write_npz`` (fixed member dates) at deflate level 6."""
    fileio.write_npz(path, arrays, compresslevel=6)


def write_png_gray(path, image: np.ndarray) -> None:
    """An 8-bit grayscale PNG (no timestamps or other varying chunks)."""
    image = np.ascontiguousarray(image, np.uint8)
    h, w = image.shape
    raw = b"".join(b"\x00" + image[r].tobytes() for r in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    with atomic_write(path) as f:
        f.write(png)


def write_json(path, data) -> None:
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=0)
