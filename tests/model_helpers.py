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


def tiny_batch(cfg, ts: float, seed: int = 0, scene: str = "s") -> dict:
    """One random model batch (batch 1) at ``cfg``'s image size: six pinhole cameras 60 deg
    apart at 1.5 m, ego at the global origin, timestamp ``ts`` seconds."""
    import math

    import torch

    from guide_bench.model import data

    w, h = cfg.image_size
    rng = np.random.default_rng(seed)
    proj = []
    for cam in range(cfg.num_cameras):
        yaw = math.radians(60 * cam)
        fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        ego2cam = np.eye(4)
        ego2cam[:3, :3] = np.stack([-left, [0, 0, -1.0], fwd])
        ego2cam[:3, 3] = -ego2cam[:3, :3] @ np.array([0, 0, 1.5])
        k = np.eye(4)
        k[0, 0] = k[1, 1] = w / 2
        k[0, 2], k[1, 2] = w / 2, h / 2
        proj.append(k @ ego2cam)
    frame = {"img": rng.integers(0, 255, (cfg.num_cameras, h, w, 3), dtype=np.uint8),
             "projection_mat": np.stack(proj), "image_wh": np.tile([w, h], (cfg.num_cameras, 1)),
             "T_global": np.eye(4), "T_global_inv": np.eye(4), "timestamp": ts, "scene_token": scene,
             "sample_token": f"{scene}-{ts}"}
    batch = data.to_batch([frame])
    batch["timestamp"] = torch.tensor([ts], dtype=torch.float64)
    return batch
