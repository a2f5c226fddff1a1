"""A tiny training cache and a stand-in model that follows the output of docs/model.md ("The model
batch and its outputs"), so the
training loop (resume, NaN stop, DDP) is tested fast and independently of the network."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from guide_bench.core.protocol import load_protocol
from guide_bench.model.train_data import build_cache

W, H = 32, 16


def _projection(cam: int, w: int = W, h: int = H) -> np.ndarray:
    """ego -> pixels of a pinhole camera looking along yaw = cam * 60 deg."""
    yaw = math.radians(60 * cam)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    r = np.stack([-left, [0, 0, -1.0], fwd])  # rows: camera x (right), y (down), z (forward)
    ego2cam = np.eye(4)
    ego2cam[:3, :3] = r
    ego2cam[:3, 3] = -r @ np.array([0, 0, 1.5])
    k = np.eye(4)
    k[0, 0] = k[1, 1] = w / 2
    k[0, 2], k[1, 2] = w / 2, h / 2
    return k @ ego2cam


def make_cache(root: Path, n_scenes: int = 2, per_scene: int = 3, seed: int = 0, w: int = W, h: int = H):
    """A cache of n_scenes x per_scene samples with random images, lidar and boxes."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    frames, infos = [], {}
    names = ["car", "pedestrian", "traffic_cone", "bus"]
    for s in range(n_scenes):
        for k in range(per_scene):
            tok = f"s{s}k{k}"
            pts = rng.uniform(-20, 20, (300, 5)).astype(np.float32)
            pts[:, 2] = rng.uniform(-1, 2, 300)
            pts.tofile(root / f"{tok}.pcd.bin")
            n = int(rng.integers(1, 5))
            boxes = np.concatenate([rng.uniform(-15, 15, (n, 2)), rng.uniform(0, 1, (n, 1)),
                                    rng.uniform(1, 4, (n, 3)), rng.uniform(-3, 3, (n, 1))], 1)
            infos[tok] = {"token": tok, "lidar_path": f"{tok}.pcd.bin", "gt_boxes": boxes,
                          "gt_names": np.array([names[i % 4] for i in range(n)]),
                          "gt_velocity": rng.normal(size=(n, 2)), "num_lidar_pts": np.full(n, 5),
                          "lidar2ego_translation": [0.9, 0.0, 1.8], "lidar2ego_rotation": [1.0, 0, 0, 0],
                          "ann_tokens": np.array([f"{tok}a{i}" for i in range(n)])}
            t_global = np.eye(4)
            t_global[:3, 3] = [10.0 * k, 3.0 * s, 0]
            frames.append({"img": rng.integers(0, 255, (6, h, w, 3), dtype=np.uint8),
                           "projection_mat": np.stack([_projection(c, w, h) for c in range(6)]),
                           "image_wh": np.tile([w, h], (6, 1)), "T_global": t_global,
                           "timestamp": 1e9 + 0.5 * k, "scene_token": f"scene{s}", "sample_token": tok})
    return build_cache(frames, infos, None, root / "cache", (w, h), root, load_protocol(), progress=False)


class FakeConfig:
    name = "fake"
    num_queries = 12
    class_names = ("car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle",
                   "bicycle", "pedestrian", "traffic_cone")


class FakeGUIDE(nn.Module):
    """Images -> conv + BN + dropout -> pooled feature -> per-query heads; two layers (one
    instance refine, one Gaussian refine with K = 2), one depth level."""

    def __init__(self, cfg=None, nan_at_call: int | None = None):
        super().__init__()
        n, c = FakeConfig.num_queries, 10
        self.conv = nn.Conv2d(3, 8, 3, stride=4, padding=1)
        self.bn = nn.BatchNorm2d(8)
        self.drop = nn.Dropout(0.2)
        self.anchor = nn.Parameter(torch.zeros(n, 11))
        self.q = nn.Parameter(torch.randn(n, 8) * 0.1)
        self.cls = nn.Linear(8, c)
        self.reg = nn.Linear(8, 11)
        self.qual = nn.Linear(8, 2)
        self.gs = nn.Linear(8, 2 * 10)
        self.depth = nn.Conv2d(8, 1, 1)
        nn.init.constant_(self.cls.bias, -math.log(99) + 3)
        self.calls, self.nan_at_call = 0, nan_at_call

    def reset_temporal(self):
        pass

    def forward(self, batch):
        self.calls += 1
        img = batch["img"]
        b = img.shape[0]
        f = self.drop(torch.relu(self.bn(self.conv(img.flatten(0, 1)))))  # B*6, 8, h, w
        g = f.mean((2, 3)).view(b, 6, 8).mean(1)  # B, 8
        h = g[:, None, :] + self.q[None]
        layers = []
        for i in range(2):
            box = self.anchor[None] + self.reg(h) * (i + 1)
            layer = {"cls": self.cls(h), "box": box, "quality": self.qual(h),
                     "gs_mean": None, "gs_scale": None, "gs_quat": None}
            if i == 1:
                gsp = self.gs(h).view(b, -1, 2, 10)
                layer["gs_mean"] = box[:, :, None, :3] + gsp[..., :3]
                layer["gs_scale"] = nn.functional.softplus(gsp[..., 3:6]) + 0.3
                layer["gs_quat"] = gsp[..., 6:10] + torch.tensor([1.0, 0, 0, 0])
            layers.append(layer)
        if self.nan_at_call is not None and self.calls >= self.nan_at_call:
            layers[0]["cls"] = layers[0]["cls"] * float("nan")
        depth = torch.exp(self.depth(f)) * 10
        return {"layers": layers, "depth": [depth], "track_ids": None, "num_temporal": [0]}
