"""The detection head: runs the operation order over one ``nn.ModuleList`` ``layers``.

Order (official: 4 + 5 x 9 = 49 layers)::

    deformable_ins, ffn_ins, norm_ins, refine_ins,
    num_gs_decoders x [temp_gnn, gnn, norm, sparse_conv, norm, deformable_gs, ffn, norm, refine_gs]

After ``refine_ins`` every instance gets the K-Gaussian template (``gs_feat = inst +
gs_feature``); ``temp_gnn`` attends on ``mean_k(gs_feat)``, ``gnn`` adds the instance feature to
every Gaussian; the sparse conv and ``deformable_gs`` read world Gaussian centres
(box centre + ego-axis offset).
"""

from __future__ import annotations

import torch
from torch import nn

from guide_bench.core.errors import UserError
from guide_bench.model.attention import AsymmetricFFN, DecoupledAttention
from guide_bench.model.deformable import BoxKeyPoints, DeformableAggregation, GaussianKeyPoints
from guide_bench.model.encoders import build_encoders
from guide_bench.model.instance_bank import InstanceBank
from guide_bench.model.refinement import BoxRefinement, GaussianRefinement, gaussian_world
from guide_bench.model.sparse_conv import SparseConv3D

INSTANCE_OPS = ("deformable_ins", "ffn_ins", "norm_ins", "refine_ins")
DECODER_OPS = ("temp_gnn", "gnn", "norm", "sparse_conv", "norm", "deformable_gs", "ffn", "norm", "refine_gs")


def operation_order(num_gs_decoders: int) -> list[str]:
    return list(INSTANCE_OPS) + list(DECODER_OPS) * num_gs_decoders


def build_layer(op: str, cfg) -> nn.Module:
    C = cfg.embed_dims
    if op == "deformable_ins":
        return DeformableAggregation(C, cfg.num_groups, cfg.num_levels, cfg.num_cameras,
                                     BoxKeyPoints(C, cfg.num_box_learnable_pts), cfg.dfg_drop)
    if op == "deformable_gs":
        return DeformableAggregation(C, cfg.num_groups, cfg.num_levels, cfg.num_cameras,
                                     GaussianKeyPoints(C, cfg.num_gs_learnable_pts), cfg.dfg_drop)
    if op in ("ffn_ins", "ffn"):
        return AsymmetricFFN(2 * C, C, cfg.ffn_dims, cfg.dropout)
    if op in ("norm_ins", "norm"):
        return nn.LayerNorm(C)
    if op == "refine_ins":
        return BoxRefinement(C, cfg.num_classes)
    if op == "refine_gs":
        return GaussianRefinement(C, cfg.num_classes, cfg.num_gaussians, cfg.gs_offset_unit, cfg.gs_max_scale)
    if op in ("temp_gnn", "gnn"):
        return DecoupledAttention(2 * C, cfg.num_heads, cfg.dropout)
    if op == "sparse_conv":
        return SparseConv3D(C, cfg.pc_range, cfg.sparse_voxel, cfg.sparse_kernel)
    raise UserError(f"unknown operation {op!r}")


class DetHead(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.operation_order = operation_order(cfg.num_gs_decoders)
        self.instance_bank = InstanceBank(cfg)
        self.anchor_encoder, self.gs_anchor_encoder = build_encoders(cfg)
        self.layers = nn.ModuleList(build_layer(op, cfg) for op in self.operation_order)
        self.fc_before = nn.Linear(cfg.embed_dims, 2 * cfg.embed_dims, bias=False)
        self.fc_after = nn.Linear(2 * cfg.embed_dims, cfg.embed_dims, bias=False)

    def graph(self, i, query, key=None, value=None, query_pos=None, key_pos=None):
        """Decoupled attention: cat(feature, embedding) as query/key, fc_before on the value."""
        query = torch.cat([query, query_pos], dim=-1)
        if key is not None:
            key = torch.cat([key, key_pos], dim=-1)
        if value is not None:
            value = self.fc_before(value)
        return self.fc_after(self.layers[i](query, key, value))

    def forward(self, tables, metas: dict) -> dict:
        cfg, bank = self.cfg, self.instance_bank
        B, K, C = tables.batch, cfg.num_gaussians, cfg.embed_dims
        proj, wh = metas["projection_mat"], metas["image_wh"]
        inst, anchor, gs_feat0, gs_anchor0, temp_feat, temp_anchor, dt = bank.get(B, metas)
        num_temporal = 0 if temp_feat is None else temp_feat.shape[1]
        N = anchor.shape[1]
        anchor_embed = self.anchor_encoder(anchor)
        temp_embed = None if temp_anchor is None else self.anchor_encoder(temp_anchor)
        layers_out = []
        gs_feat = gs_anchor = gs_embed = kpt_anchor = cls = None
        last = len(self.operation_order) - 1
        for i, op in enumerate(self.operation_order):
            layer = self.layers[i]
            if op in ("ffn_ins", "norm_ins"):
                inst = layer(inst)
            elif op == "deformable_ins":
                inst = layer(inst, anchor, anchor_embed, tables, proj, wh)
            elif op == "refine_ins":
                anchor, cls, qt = layer(inst, anchor, anchor_embed, dt)
                layers_out.append(_layer_dict(anchor, cls, qt))
                if len(layers_out) == 1:
                    inst, anchor = bank.update(inst, anchor, cls)
                anchor_embed = self.anchor_encoder(anchor)
                gs_feat = (inst[:, :, None] + gs_feat0[:, None]).flatten(1, 2)
                gs_anchor = gs_anchor0[:, None].expand(B, N, K, 10)
                # every instance starts from the same template: encode it once
                gs_embed = self.gs_anchor_encoder(gs_anchor0)[:, None].expand(B, N, K, -1).flatten(1, 2)
            elif op == "temp_gnn":
                inst = gs_feat.reshape(B, N, K, C).mean(dim=2)
                inst = self.graph(i, inst, temp_feat, temp_feat, anchor_embed, temp_embed)
            elif op == "gnn":
                inst = self.graph(i, inst, value=inst, query_pos=anchor_embed)
                gs_feat = gs_feat + inst[:, :, None].expand(B, N, K, C).flatten(1, 2)
            elif op in ("norm", "ffn"):
                gs_feat = layer(gs_feat)
            elif op == "sparse_conv":
                world = gaussian_world(anchor, gs_anchor)
                kpt_anchor = torch.cat([world, gs_anchor[..., 3:]], dim=-1).flatten(1, 2)
                gs_feat = layer(gs_feat, kpt_anchor)
            elif op == "deformable_gs":
                # kpt_anchor is gs_anchor with world positions: gs_embed has its other parts
                kpt_embed = self.gs_anchor_encoder.with_position(kpt_anchor[..., 0:3], gs_embed)
                gs_feat = layer(gs_feat, kpt_anchor, kpt_embed, tables, proj, wh)
            elif op == "refine_gs":
                anchor, gs_anchor, cls, qt = layer(gs_feat, anchor, anchor_embed, gs_anchor.flatten(1, 2),
                                                   gs_embed, dt)
                layers_out.append(_layer_dict(anchor, cls, qt, gs_anchor))
                anchor_embed = self.anchor_encoder(anchor)
                if temp_embed is not None:
                    temp_embed = anchor_embed[:, :cfg.num_cached]
                if i < last:  # the last refinement's Gaussian embedding has no reader
                    gs_embed = self.gs_anchor_encoder(gs_anchor).flatten(1, 2)
                inst = gs_feat.reshape(B, N, K, C).mean(dim=2)
        bank.cache(inst, anchor, cls, metas)
        out = {"layers": layers_out, "num_temporal": num_temporal}
        if not self.training:
            out["track_ids"] = bank.track_ids(cls)
        return out


def _layer_dict(box, cls, quality, gs=None) -> dict:
    d = {"cls": cls, "box": box, "quality": quality, "gs_mean": None, "gs_scale": None, "gs_quat": None}
    if gs is not None:
        d.update(gs_mean=gaussian_world(box, gs), gs_scale=gs[..., 3:6], gs_quat=gs[..., 6:10])
    return d


class GuideHead(nn.Module):
    """Wrapper kept for the released names (``head.det_head.*``)."""

    def __init__(self, cfg):
        super().__init__()
        self.det_head = DetHead(cfg)

    def forward(self, tables, metas):
        return self.det_head(tables, metas)
