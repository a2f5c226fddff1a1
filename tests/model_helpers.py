"""Test fixture for the model: camera JPEGs at a synthetic dataset's sample_data paths.

The camera-image branch of the synthetic world is built elsewhere; until it lands, tests draw
simple images (a sky/ground split plus a few blobs, seeded) at the 1600x900 size the
calibrated intrinsics are written for.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def write_camera_images(root, version="v1.0-trainval", size=(1600, 900), seed=0) -> int:
    """Write a JPEG at every camera sample_data filename missing under ``root``; returns the count."""
    from PIL import Image

    root = Path(root)
    rng = np.random.default_rng(seed)
    n = 0
    for sd in json.loads((root / version / "sample_data.json").read_text()):
        if "/CAM_" not in sd["filename"]:
            continue
        path = root / sd["filename"]
        if path.exists():
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        w, h = size
        img = np.zeros((h, w, 3), np.uint8)
        img[: h // 2] = (120, 160, 220)
        img[h // 2:] = (90, 90, 90)
        for _ in range(4):
            x, y = rng.integers(0, w - 200), rng.integers(h // 3, h - 150)
            img[y:y + 150, x:x + 200] = rng.integers(0, 255, 3)
        Image.fromarray(img).save(path, quality=80)
        n += 1
    return n
