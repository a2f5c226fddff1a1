"""Image side: ResNet (torchvision parameter names, no ``fc``), FPN (mmdet names), DenseDepthNet.

ResNet style "pytorch": the stride sits on the 3x3 conv of a Bottleneck. BasicBlock gives the
ResNet-18 layout used by the tiny config, Bottleneck the ResNet-50 of the released model.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from guide_bench.core.errors import UserError


def _conv_bn(cin, cout, k, stride=1):
    return nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout)


def conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d, x: torch.Tensor) -> torch.Tensor:
    """``bn(conv(x))``. With running statistics (eval mode) BN is an affine map per channel, so
    it is folded into the convolution's weight and bias: one pass over the output instead of
    two (the same numbers up to float rounding)."""
    if bn.training or not bn.track_running_stats:
        return bn(conv(x))
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    bias = bn.bias - bn.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    return F.conv2d(x, conv.weight * scale[:, None, None, None], bias, conv.stride, conv.padding,
                    conv.dilation, conv.groups)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin, width, stride=1, downsample=None):
        super().__init__()
        self.conv1, self.bn1 = _conv_bn(cin, width, 3, stride)
        self.conv2, self.bn2 = _conv_bn(width, width, 3)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        idt = x if self.downsample is None else conv_bn(self.downsample[0], self.downsample[1], x)
        out = self.relu(conv_bn(self.conv1, self.bn1, x))
        return self.relu(conv_bn(self.conv2, self.bn2, out) + idt)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin, width, stride=1, downsample=None):
        super().__init__()
        self.conv1, self.bn1 = _conv_bn(cin, width, 1)
        self.conv2, self.bn2 = _conv_bn(width, width, 3, stride)
        self.conv3, self.bn3 = _conv_bn(width, width * 4, 1)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        idt = x if self.downsample is None else conv_bn(self.downsample[0], self.downsample[1], x)
        out = self.relu(conv_bn(self.conv1, self.bn1, x))
        out = self.relu(conv_bn(self.conv2, self.bn2, out))
        return self.relu(conv_bn(self.conv3, self.bn3, out) + idt)


LAYOUTS = {18: (BasicBlock, (2, 2, 2, 2)), 34: (BasicBlock, (3, 4, 6, 3)),
           50: (Bottleneck, (3, 4, 6, 3)), 101: (Bottleneck, (3, 4, 23, 3))}


class ResNet(nn.Module):
    """Returns the feature maps of the stages in ``out_indices`` (0 = layer1)."""

    def __init__(self, depth=50, width=64, out_indices=(0, 1, 2, 3)):
        super().__init__()
        if depth not in LAYOUTS:
            raise UserError(f"ResNet depth {depth}: use one of {sorted(LAYOUTS)}")
        block, counts = LAYOUTS[depth]
        self.out_indices = tuple(out_indices)
        self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = width
        self.out_channels = []
        for i, n in enumerate(counts):
            w = width * 2 ** i
            stride = 1 if i == 0 else 2
            down = None
            if stride != 1 or cin != w * block.expansion:
                down = nn.Sequential(nn.Conv2d(cin, w * block.expansion, 1, stride, bias=False),
                                     nn.BatchNorm2d(w * block.expansion))
            blocks = [block(cin, w, stride, down)]
            cin = w * block.expansion
            blocks += [block(cin, w) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
            self.out_channels.append(cin)
        self.out_channels = [self.out_channels[i] for i in self.out_indices]

    def forward(self, x):
        x = self.maxpool(self.relu(conv_bn(self.conv1, self.bn1, x)))
        outs = []
        for i in range(4):
            x = getattr(self, f"layer{i + 1}")(x)
            if i in self.out_indices:
                outs.append(x)
            if i >= max(self.out_indices):
                break
        return outs


class _ConvModule(nn.Module):
    """mmcv's ConvModule without norm/activation: only to keep the ``.conv`` parameter names."""

    def __init__(self, cin, cout, k):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, padding=k // 2)

    def forward(self, x):
        return self.conv(x)


class FPN(nn.Module):
    """1x1 laterals, top-down nearest upsampling to the previous level's size, 3x3 outputs."""

    def __init__(self, in_channels, out_channels):
        super().__init__()
        self.lateral_convs = nn.ModuleList(_ConvModule(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList(_ConvModule(out_channels, out_channels, 3) for _ in in_channels)

    def forward(self, feats):
        lat = [conv(f) for conv, f in zip(self.lateral_convs, feats)]
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[-2:], mode="nearest")
        return [conv(x) for conv, x in zip(self.fpn_convs, lat)]


class DenseDepthNet(nn.Module):
    """Auxiliary dense depth: ``exp(conv1x1(f)) * focal / equal_focal`` per camera (metres)."""

    def __init__(self, embed_dims, num_levels, equal_focal=100.0):
        super().__init__()
        self.equal_focal = equal_focal
        self.depth_layers = nn.ModuleList(nn.Conv2d(embed_dims, 1, 1) for _ in range(num_levels))

    def forward(self, feats, focal):
        """feats: FPN maps [B*N, C, h, w]; focal: [B*N] pixels. Returns depth maps [B*N, 1, h, w]."""
        scale = (focal / self.equal_focal).reshape(-1, 1, 1, 1)
        return [layer(f).exp() * scale for layer, f in zip(self.depth_layers, feats)]


def build_backbone(cfg):
    return ResNet(cfg.backbone_depth, cfg.backbone_width, cfg.backbone_out_indices)


def build_neck(cfg, backbone: ResNet):
    return FPN(backbone.out_channels, cfg.fpn_channels)


def build_depth_branch(cfg):
    return DenseDepthNet(cfg.fpn_channels, cfg.depth_levels)


def focal_from_projection(projection_mat: torch.Tensor) -> torch.Tensor:
    """fx of ``K [R|t]`` from the 3x3 block: row0 = fx r0 + cx r2 with r2 a unit row."""
    m = projection_mat[..., :3, :3]
    r2 = m[..., 2, :]
    r0 = m[..., 0, :] - (m[..., 0, :] * r2).sum(-1, keepdim=True) * r2
    return r0.norm(dim=-1)
