"""Anchor encoders: ``[Linear, ReLU] + LN`` blocks per state part, concatenated (decoupled mode)."""

from __future__ import annotations

import torch
from torch import nn

from guide_bench.model import state as S
from guide_bench.model.rowwise import rowwise


def linear_relu_ln(dims: int, in_loops: int, out_loops: int, in_dims: int | None = None) -> list:
    """``out_loops`` x (``in_loops`` x [Linear, ReLU], LayerNorm): the released index layout."""
    in_dims = dims if in_dims is None else in_dims
    layers = []
    for _ in range(out_loops):
        for _ in range(in_loops):
            layers += [nn.Linear(in_dims, dims), nn.ReLU(inplace=True)]
            in_dims = dims
        layers.append(nn.LayerNorm(dims))
    return layers


def _branch(in_dims, dims, loops):
    return nn.Sequential(*linear_relu_ln(dims, 1, loops, in_dims))


class BoxEncoder(nn.Module):
    """Box state (11) -> cat(pos 3, size 3, yaw 2, vel 3) embeddings."""

    def __init__(self, dims=(128, 32, 32, 64), loops=4):
        super().__init__()
        self.pos_fc = _branch(3, dims[0], loops)
        self.size_fc = _branch(3, dims[1], loops)
        self.yaw_fc = _branch(2, dims[2], loops)
        self.vel_fc = _branch(3, dims[3], loops)

    def forward(self, box: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.pos_fc(box[..., S.POS]), self.size_fc(box[..., S.SIZE]),
                          self.yaw_fc(box[..., S.YAW]), self.vel_fc(box[..., S.VEL])], dim=-1)


class GaussianEncoder(nn.Module):
    """Gaussian state (10: offset or xyz, scale, quaternion w,x,y,z) -> cat(128, 96, 32)."""

    def __init__(self, dims=(128, 96, 32), loops=4):
        super().__init__()
        self.offset_fc = _branch(3, dims[0], loops)
        self.scale_fc = _branch(3, dims[1], loops)
        self.rot_fc = _branch(4, dims[2], loops)

    def forward(self, gs: torch.Tensor) -> torch.Tensor:
        return torch.cat([rowwise(self.offset_fc, gs[..., 0:3]), rowwise(self.scale_fc, gs[..., 3:6]),
                          rowwise(self.rot_fc, gs[..., 6:10])], dim=-1)

    def with_position(self, xyz: torch.Tensor, embed: torch.Tensor) -> torch.Tensor:
        """``forward(cat(xyz, gs[..., 3:]))`` given ``embed = forward(gs)``: the scale and rotation
        parts are the same, so only the position branch runs."""
        return torch.cat([rowwise(self.offset_fc, xyz), embed[..., self.offset_fc[0].out_features:]], dim=-1)


def build_encoders(cfg):
    return (BoxEncoder(cfg.anchor_encoder_dims, cfg.encoder_loops),
            GaussianEncoder(cfg.gs_encoder_dims, cfg.encoder_loops))
