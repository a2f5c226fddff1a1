"""Model configuration: one frozen dataclass, loaded from frozen JSON files (like the protocols).

``official`` is the released GUIDE architecture (loads ``guide_gs32.pth`` with strict=True);
``tiny`` is the same module tree at CPU size (docs/model.md, "The two configurations").
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from guide_bench.core.errors import UserError

CONFIG_NAMES = ("official", "tiny", "tiny-synth")


@dataclass(frozen=True)
class ModelConfig:
    name: str
    class_names: tuple[str, ...]          # GUIDE detection order
    image_size: tuple[int, int]           # (W, H) of the network input
    backbone_depth: int                   # 18 (BasicBlock) or 50 (Bottleneck)
    backbone_width: int                   # stem / first-stage width (64 torchvision)
    backbone_out_indices: tuple[int, ...]  # stages (0..3) fed to the FPN
    fpn_channels: int
    depth_levels: int                     # DenseDepthNet heads on the first FPN levels
    embed_dims: int
    num_groups: int                       # DFG groups
    num_heads: int                        # attention heads (on 2 * embed_dims)
    num_queries: int
    num_cached: int
    num_gaussians: int
    num_gs_decoders: int
    num_box_learnable_pts: int
    num_gs_learnable_pts: int
    anchor_encoder_dims: tuple[int, int, int, int]  # pos, size, yaw, vel
    gs_encoder_dims: tuple[int, int, int]           # offset, scale, quat
    encoder_loops: int                    # [Linear, ReLU, LN] blocks per encoder branch
    pc_range: tuple[float, ...]           # x0, y0, z0, x1, y1, z1 (metres, ego)
    sparse_voxel: float                   # SubM voxel size (m)
    sparse_kernel: int
    gs_offset_unit: tuple[float, float, float]
    gs_max_scale: float
    gs_offset_range: tuple[float, float]  # initial Gaussian offsets U(lo, hi) * [-1, 1]
    dropout: float
    dfg_drop: float
    confidence_decay: float
    max_time_interval: float
    default_time_interval: float
    num_cameras: int = 6

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    @property
    def num_levels(self) -> int:
        return len(self.backbone_out_indices)

    @property
    def num_layers(self) -> int:
        return 4 + 9 * self.num_gs_decoders

    @property
    def ffn_dims(self) -> int:
        return 4 * self.embed_dims

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _from_dict(d: dict, where: str) -> ModelConfig:
    fields = {f.name: f for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(d) - set(fields))
    required = [n for n, f in fields.items()
                if f.default is dataclasses.MISSING and n not in d]
    if unknown or required:
        raise UserError(f"{where}: model config has unknown fields {unknown} / lacks {required}")
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    cfg = ModelConfig(**kw)
    if cfg.embed_dims % cfg.num_groups or (2 * cfg.embed_dims) % cfg.num_heads:
        raise UserError(f"{where}: embed_dims {cfg.embed_dims} must divide by num_groups and num_heads")
    if cfg.num_cached >= cfg.num_queries:
        raise UserError(f"{where}: num_cached ({cfg.num_cached}) must be below num_queries")
    if sum(cfg.anchor_encoder_dims) != cfg.embed_dims or sum(cfg.gs_encoder_dims) != cfg.embed_dims:
        raise UserError(f"{where}: encoder widths must sum to embed_dims {cfg.embed_dims}")
    return cfg


def load_config(name_or_path: str | Path | dict | ModelConfig = "tiny") -> ModelConfig:
    """A bundled config by name (``official``, ``tiny``), a JSON path, a dict, or a config."""
    if isinstance(name_or_path, ModelConfig):
        return name_or_path
    if isinstance(name_or_path, dict):
        return _from_dict(name_or_path, "model config")
    s = str(name_or_path)
    if s in CONFIG_NAMES:
        text = resources.files("guide_bench.model").joinpath(f"configs/{s}.json").read_text()
        return _from_dict(json.loads(text), f"model config {s}")
    path = Path(s)
    if not path.is_file():
        raise FileNotFoundError(f"model config {s!r}: not one of {list(CONFIG_NAMES)} and no such file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    return _from_dict(data, str(path))
