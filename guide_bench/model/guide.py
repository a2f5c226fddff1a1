"""The GUIDE model: images -> ResNet -> FPN -> (depth) -> sparse head (docs/model.md)."""

from __future__ import annotations

import torch
from torch import nn

from guide_bench.core.errors import UserError
from guide_bench.model.backbone import build_backbone, build_depth_branch, build_neck, focal_from_projection
from guide_bench.model.config import ModelConfig
from guide_bench.model.deformable import FeatureTables
from guide_bench.model.head import GuideHead

BATCH_KEYS = ("img", "projection_mat", "image_wh", "T_global", "T_global_inv", "timestamp", "scene")
# "release": the released code's bugs kept (a stale cache is attended to; cls_scores in the
# top-k order, postprocess.decode); "fixed": the intended behaviour (docs/model.md)
QUIRKS = ("release", "fixed")


class GUIDE(nn.Module):
    """``forward(batch) -> {"layers", "depth", "track_ids", "num_temporal"}`` (docs/model.md,
    "The model batch and its outputs")."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.img_backbone = build_backbone(cfg)
        self.img_neck = build_neck(cfg, self.img_backbone)
        self.depth_branch = build_depth_branch(cfg)
        self.head = GuideHead(cfg)
        self.compute_depth = None   # None: only in training mode
        self.quirks = "fixed"

    def set_quirks(self, quirks: str) -> None:
        """``release`` or ``fixed`` (QUIRKS): which behaviour of the instance bank runs."""
        if quirks not in QUIRKS:
            raise UserError(f"quirks must be one of {list(QUIRKS)}, not {quirks!r}")
        self.quirks = quirks
        self.head.det_head.instance_bank.quirks = quirks

    def reset_temporal(self, keep_ids: bool = False) -> None:
        """Forget the instance bank's cache (a new sequence starts); ``keep_ids``: track ids go
        on counting, so ids stay unique within the sequence (frames run without the bank)."""
        self.head.det_head.instance_bank.reset(keep_ids)

    def extract_features(self, img: torch.Tensor) -> list[torch.Tensor]:
        # channels-last: oneDNN's convolutions run ~1.4x faster on it than on NCHW on a CPU
        x = img.flatten(0, 1).contiguous(memory_format=torch.channels_last)
        return self.img_neck(self.img_backbone(x))

    def forward(self, batch: dict) -> dict:
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise UserError(f"GUIDE.forward: batch lacks {missing}")
        img = batch["img"]
        B, N = img.shape[:2]
        if N != self.cfg.num_cameras:
            raise UserError(f"GUIDE.forward: img has {N} cameras, config {self.cfg.name} wants "
                             f"{self.cfg.num_cameras}")
        feats = self.extract_features(img)
        tables = FeatureTables(feats, B, N, self.cfg.num_groups)
        out = self.head(tables, batch)
        want_depth = self.training if self.compute_depth is None else self.compute_depth
        if want_depth:
            focal = batch.get("focal")
            if focal is None:
                focal = focal_from_projection(batch["projection_mat"])
            out["depth"] = self.depth_branch(feats[: self.cfg.depth_levels], focal.reshape(-1))
        else:
            out["depth"] = []
        out.setdefault("track_ids", None)
        return out
