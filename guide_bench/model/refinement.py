"""Refinement heads: box (instance) refine and the dual Gaussian + instance refine."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from guide_bench.model import state as S
from guide_bench.model.encoders import linear_relu_ln
from guide_bench.model.rowwise import rowwise


class Scale(nn.Module):
    """Per-channel learnable scale (mmcv ``Scale`` with a vector)."""

    def __init__(self, n):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(n))

    def forward(self, x):
        return x * self.scale


def _regressor(dims, out):
    return nn.Sequential(*linear_relu_ln(dims, 2, 2), nn.Linear(dims, out), Scale(out))


def _classifier(dims, out):
    return nn.Sequential(*linear_relu_ln(dims, 1, 2), nn.Linear(dims, out))


def refine_box(delta, anchor, time_interval):
    """X..COS added to the anchor; the velocity head predicts a displacement over dt."""
    pos = delta[..., :8] + anchor[..., S.REFINED]
    vel = delta[..., 8:] / time_interval[:, None, None] + anchor[..., S.VEL]
    return torch.cat([pos, vel], dim=-1)


class BoxRefinement(nn.Module):
    def __init__(self, dims, num_classes):
        super().__init__()
        self.layers = _regressor(dims, 11)
        self.cls_layers = _classifier(dims, num_classes)
        self.quality_layers = _classifier(dims, 2)

    def forward(self, feat, anchor, embed, time_interval):
        x = feat + embed
        box = refine_box(self.layers(x), anchor, time_interval)
        return box, self.cls_layers(feat), self.quality_layers(x)


class GaussianRefinement(nn.Module):
    """Gaussians: offset += (2 sigmoid(o) - 1) * unit in *ego axes* (not yaw-rotated); scale
    ``clamp(softplus_beta10, 0.01, max)`` and quaternion ``normalize`` re-predicted absolutely.
    The instance branch reads ``mean_k(gs_feat + gs_embed)`` (+ the box embedding)."""

    def __init__(self, dims, num_classes, num_gaussians, offset_unit, max_scale):
        super().__init__()
        self.k = num_gaussians
        self.max_scale = max_scale
        # the released unit is a list of python floats: kept so, exact in float64 runs
        self.offset_unit = tuple(float(v) for v in offset_unit)
        self.layers_gs = _regressor(dims, 10)
        self.layers_ins = _regressor(dims, 11)
        self.cls_layers = _classifier(dims, num_classes)
        self.quality_layers = _classifier(dims, 2)

    def forward(self, gs_feat, anchor, embed, gs_anchor, gs_embed, time_interval):
        """gs_feat, gs_embed [B, N*K, C]; gs_anchor [B, N*K, 10] (offsets relative to the box)."""
        B, N = anchor.shape[:2]
        g = gs_feat + gs_embed
        o = rowwise(self.layers_gs, g)
        step = (2 * torch.sigmoid(o[..., :3].clamp(-9.21, 9.21)) - 1) * o.new_tensor(self.offset_unit)
        offset = gs_anchor[..., :3] + step
        scale = F.softplus(o[..., 3:6], beta=10).clamp(0.01, self.max_scale)
        quat = F.normalize(o[..., 6:10], dim=-1)
        new_gs = torch.cat([offset, scale, quat], dim=-1).reshape(B, N, self.k, 10)
        inst = g.reshape(B, N, self.k, -1).mean(dim=2)
        x = inst + embed
        box = refine_box(self.layers_ins(x), anchor, time_interval)
        return box, new_gs, self.cls_layers(inst), self.quality_layers(x)


def gaussian_world(box, gs):
    """World (ego) Gaussian means: the box centre plus the ego-axis offsets, [B, N, K, 3]."""
    return box[..., None, S.POS] + gs[..., 0:3]
