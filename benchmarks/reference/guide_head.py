"""Slow restatement of the released GUIDE head's orchestration (CN-ADLab/GUIDE @9dfa45d, which
builds on SparseDrive's blocks), structured after the released files, not after guide_bench's:

- :class:`ReleasedBank`: ``instance_bank.py`` (``get``: the cache projected with the ego motion
  and the whole gap, the ``|dt| <= 2`` mask that only flags the gap, the cache returned either
  way; ``update``; ``cache``; ``get_instance_id`` / ``update_instance_id``);
- :class:`ReleasedHead`: ``detection3d/detection3d_head.py`` ``Sparse4DHead.forward`` over the
  released ``operation_order`` of ``projects/configs/guide.py`` (one single-frame decoder, then
  the Gaussian decoders), with the blocks it calls restated: ``graph_model`` and SparseDrive's
  ``MultiheadFlashAttention`` (the attention written out), ``AsymmetricFFN``,
  ``DeformableFeatureAggregation`` (key points, camera-embedded weights with the joint softmax,
  projection, ``cat`` residual), ``SparseBox3DKeyPointsGenerator`` /
  ``SparseGaussian3DKeyPointsGenerator``, ``SparseBox3DEncoder`` / ``GSEncoder`` (cat mode),
  ``SparseBox3DRefinementModule``, ``DualRefinementModule_GS``, ``SparseConv3D``'s voxelisation;
- :func:`released_decode`: ``detection3d/decoder.py`` ``SparseBox3DDecoder.decode`` with
  instance ids and quality (``cls_scores`` emitted in the top-k order, the release's quirk) and
  the occupancy selection of its ``eval_occ`` branch (score > 0.2, centre strictly in range).

Parameters are read from a guide_bench ``GUIDE`` (same state dict as the release). Leaf ops that
are checked on their own elsewhere are called, not restated: the image backbone / FPN (the
caller passes the feature maps), ``nn.Linear`` / ``nn.LayerNorm`` / ReLU stacks, the SubM conv
on given voxel indices (``SubMConv3d``), and the deformable aggregation's bilinear sampling with
the released kernel's visibility rule (``deformable.sample_dense``).

Not covered: training (dropout, attention drop, gradients), denoising queries, batch > 1
(the released one-dict-for-all post-processing and batch-wide SubM origin), the Gaussian splat
of the decoder's ``cal_occ_single`` (a leaf checked in benchmarks.reference.splat), and the
release's ``num_output=300`` top-k, which raises on fewer queries (here ``min(300, N)``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from guide_bench.model.deformable import sample_dense

# projects/configs/guide.py
NUM_SINGLE_FRAME_DECODER = 1
SINGLE_FRAME_OPS = ["deformable_ins", "ffn_ins", "norm_ins", "refine_ins"]
GS_DECODER_OPS = ["temp_gnn_ins", "gnn_ins", "norm_gs", "sparse_conv_gs", "norm_gs", "deformable_gs",
                  "ffn_gs", "norm_gs", "refine_gs"]
FIX_SCALE = [[0, 0, 0], [0.45, 0, 0], [-0.45, 0, 0], [0, 0.45, 0], [0, -0.45, 0], [0, 0, 0.45],
             [0, 0, -0.45]]
UNIT_XYZ = [0.8, 0.8, 0.2]          # DualRefinementModule_GS unit_xyz
GS_MAX_SCALE = 100                  # gs_max_scale
CONFIDENCE_DECAY = 0.6              # instance_bank confidence_decay
MAX_TIME_INTERVAL = 2               # InstanceBank defaults
DEFAULT_TIME_INTERVAL = 0.5
SIGMOID_CLAMP = 9.21                # safe_sigmoid (GaussianFormer's safe_ops)
NUM_OUTPUT = 300
OCC_SCORE_THRESHOLD = 0.2
OCC_POST_FILTER_RANGE = [-45.0, -45.0, -5.0, 45.0, 45.0, 8.0]
CNS = 0                             # quality index of centerness

# SparseDrive core/box3d.py state layout
X, Y, Z, W, L, H, SIN_YAW, COS_YAW, VX = 0, 1, 2, 3, 4, 5, 6, 7, 8
REFINE_STATE = [X, Y, Z, W, L, H, SIN_YAW, COS_YAW]


def released_operation_order(num_decoder: int) -> list[str]:
    return (SINGLE_FRAME_OPS * NUM_SINGLE_FRAME_DECODER
            + GS_DECODER_OPS * (num_decoder - NUM_SINGLE_FRAME_DECODER))


def safe_sigmoid(x):
    return torch.sigmoid(torch.clamp(x, -SIGMOID_CLAMP, SIGMOID_CLAMP))


def topk(confidence, k, *inputs):
    """instance_bank.topk: rows of each input at the top-k confidences (flattened batch index)."""
    bs, n = confidence.shape[:2]
    confidence, indices = torch.topk(confidence, k, dim=1)
    flat = (indices + torch.arange(bs, device=indices.device)[:, None] * n).reshape(-1)
    return confidence, [x.flatten(end_dim=1)[flat].reshape(bs, k, -1) for x in inputs]


def anchor_projection(anchor, T_src2dst, time_interval):
    """SparseBox3DKeyPointsGenerator.anchor_projection with ``time_intervals=[-dt]``: the centre
    minus v * (-dt), then the rigid motion; (cos, sin) and v rotated."""
    vel = anchor[..., VX:]
    T = T_src2dst.to(anchor.dtype)[:, None]
    neg_dt = -time_interval
    center = anchor[..., [X, Y, Z]] - (vel.transpose(0, -1) * neg_dt).transpose(0, -1)
    center = (T[..., :3, :3] @ center[..., None]).squeeze(-1) + T[..., :3, 3]
    yaw = (T[..., :2, :2] @ anchor[..., [COS_YAW, SIN_YAW], None]).squeeze(-1)[..., [1, 0]]
    vel = (T[..., :3, :3] @ vel[..., None]).squeeze(-1)
    return torch.cat([center, anchor[..., [W, L, H]], yaw, vel], dim=-1)


class ReleasedBank:
    """instance_bank.py's InstanceBank state machine on the parameters of a guide_bench bank."""

    def __init__(self, bank, cfg):
        self.p = bank
        self.num_anchor, self.num_temp = cfg.num_queries, cfg.num_cached   # the config's sizes
        self.decay, self.max_dt = CONFIDENCE_DECAY, MAX_TIME_INTERVAL        # the released constants
        self.default_dt = DEFAULT_TIME_INTERVAL
        self.reset()

    def reset(self):
        self.cached_feature = self.cached_anchor = self.metas = self.mask = None
        self.confidence = self.temp_confidence = self.instance_id = None
        self.prev_id = 0

    def get(self, bs, metas):
        p = self.p
        tile = [t[None].tile(bs, 1, 1) for t in (p.instance_feature, p.anchor, p.gs_feature, p.gs_anchor)]
        inst = tile[0]
        if self.cached_anchor is not None and bs == self.cached_anchor.shape[0]:
            dt = (metas["timestamp"] - self.metas["timestamp"]).to(inst.dtype)
            self.mask = torch.abs(dt) <= self.max_dt
            T = torch.stack([metas["T_global_inv"][i].double() @ self.metas["T_global"][i].double()
                             for i in range(bs)]).to(self.cached_anchor.dtype)
            self.cached_anchor = anchor_projection(self.cached_anchor, T, dt)
            dt = torch.where((dt != 0) & self.mask, dt, dt.new_tensor(self.default_dt))
        else:
            self.reset()
            dt = inst.new_tensor([self.default_dt] * bs)
        return (*tile, self.cached_feature, self.cached_anchor, dt)

    def update(self, inst, anchor, cls):
        if self.cached_feature is None:
            return inst, anchor
        conf = cls.max(dim=-1).values
        _, (sel_f, sel_a) = topk(conf, self.num_anchor - self.num_temp, inst, anchor)
        sel_f = torch.cat([self.cached_feature, sel_f], dim=1)
        sel_a = torch.cat([self.cached_anchor, sel_a], dim=1)
        inst = torch.where(self.mask[:, None, None], sel_f, inst)
        anchor = torch.where(self.mask[:, None, None], sel_a, anchor)
        self.confidence = torch.where(self.mask[:, None], self.confidence, self.confidence.new_tensor(0))
        if self.instance_id is not None:
            self.instance_id = torch.where(self.mask[:, None], self.instance_id,
                                           self.instance_id.new_tensor(-1))
        return inst, anchor

    def cache(self, inst, anchor, cls, metas):
        if self.num_temp <= 0:
            return
        self.metas = metas
        conf = cls.detach().max(dim=-1).values.sigmoid()
        if self.confidence is not None:
            conf[:, :self.num_temp] = torch.maximum(self.confidence * self.decay, conf[:, :self.num_temp])
        self.temp_confidence = conf
        self.confidence, (self.cached_feature, self.cached_anchor) = topk(
            conf, self.num_temp, inst.detach(), anchor.detach())

    def get_instance_id(self, cls, threshold=None):
        conf = cls.max(dim=-1).values.sigmoid()
        ids = conf.new_full(conf.shape, -1).long()
        if self.instance_id is not None and self.instance_id.shape[0] == ids.shape[0]:
            ids[:, :self.instance_id.shape[1]] = self.instance_id
        new = ids < 0
        if threshold is not None:   # the released config's decoder has no score_threshold
            new = new & (conf >= threshold)
        n = int(new.sum())
        ids[torch.where(new)] = torch.arange(n).to(ids) + self.prev_id
        self.prev_id += n
        temp_conf = self.temp_confidence if self.temp_confidence is not None else conf
        kept = topk(temp_conf, self.num_temp, ids)[1][0].squeeze(-1)
        self.instance_id = F.pad(kept, (0, self.num_anchor - self.num_temp), value=-1)
        return ids


# ---------------------------------------------------------------- blocks
def box_encoder(enc, box):
    """SparseBox3DEncoder, mode cat, no output_fc: pos, size, yaw (sin, cos), vel branches."""
    return torch.cat([enc.pos_fc(box[..., [X, Y, Z]]), enc.size_fc(box[..., [W, L, H]]),
                      enc.yaw_fc(box[..., [SIN_YAW, COS_YAW]]), enc.vel_fc(box[..., VX:VX + 3])], dim=-1)


def gs_encoder(enc, gs):
    """GSEncoder, mode cat: offset / xyz, scale, rotation branches."""
    return torch.cat([enc.offset_fc(gs[..., :3]), enc.scale_fc(gs[..., 3:6]), enc.rot_fc(gs[..., 6:10])],
                     dim=-1)


def flash_attention(layer, query, key=None, value=None):
    """MultiheadFlashAttention: key = query, value = key when missing; q/k/v from the packed
    in-projection, softmax(q k^T / sqrt(d)) v per head, out_proj; identity = query."""
    key = query if key is None else key
    value = key if value is None else value
    mha = layer.attn
    w_q, w_k, w_v = mha.in_proj_weight.chunk(3)
    b_q, b_k, b_v = mha.in_proj_bias.chunk(3)
    h = mha.num_heads

    def heads(x, w, b):
        y = F.linear(x, w, b)
        return y.reshape(*y.shape[:2], h, -1).transpose(1, 2)        # [B, h, S, d]

    q, k, v = heads(query, w_q, b_q), heads(key, w_k, b_k), heads(value, w_v, b_v)
    attn = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)
    ctx = (attn @ v).transpose(1, 2).reshape(query.shape[0], query.shape[1], -1)
    return query + F.linear(ctx, mha.out_proj.weight, mha.out_proj.bias)


def asymmetric_ffn(layer, x):
    """AsymmetricFFN with pre_norm: identity_fc(LN(x)) + fc2(relu(fc1(LN(x))))."""
    x = layer.pre_norm(x)
    fc1, fc2 = layer.layers[0][0], layer.layers[1]
    return layer.identity_fc(x) + fc2(torch.relu(fc1(x)))


def box_key_points(gen, anchor, feat):
    """SparseBox3DKeyPointsGenerator.forward: fixed and learnable points scaled by the size,
    rotated by yaw, at the centre."""
    bs, n = anchor.shape[:2]
    size = anchor[..., None, [W, L, H]].exp()
    pts = gen.fix_scale * size
    learn = gen.learnable_fc(feat).reshape(bs, n, -1, 3).sigmoid() - 0.5
    pts = torch.cat([pts, learn * size], dim=-2)
    rot = anchor.new_zeros([bs, n, 3, 3])
    rot[..., 0, 0], rot[..., 0, 1] = anchor[..., COS_YAW], -anchor[..., SIN_YAW]
    rot[..., 1, 0], rot[..., 1, 1] = anchor[..., SIN_YAW], anchor[..., COS_YAW]
    rot[..., 2, 2] = 1
    return (rot[:, :, None] @ pts[..., None]).squeeze(-1) + anchor[..., None, [X, Y, Z]]


def quaternion_rotation(q):
    """R(q) of (w, x, y, z), normalised, as the released ``get_rotation_matrix`` builds it:
    the vector block of L(q) R(q)^T (left and right quaternion-product matrices)."""
    w, x, y, z = F.normalize(q, dim=-1).unbind(-1)
    left = torch.stack([w, -x, -y, -z, x, w, -z, y, y, z, w, -x, z, -y, x, w], -1)
    right = torch.stack([w, -x, -y, -z, x, w, z, -y, y, -z, w, x, z, y, -x, w], -1)
    shape = (*q.shape[:-1], 4, 4)
    return (left.reshape(shape) @ right.reshape(shape).transpose(-1, -2))[..., 1:, 1:]


def gaussian_key_points(gen, gs, feat):
    """SparseGaussian3DKeyPointsGenerator.forward: (fixed + safe_sigmoid(fc) - 0.5) * scale,
    R(q)^T applied, at the Gaussian's xyz. The fixed offsets are a float64 array made a
    tensor of the input's dtype."""
    bs, n = gs.shape[:2]
    fix = gs.new_tensor(FIX_SCALE)[None, None].tile([bs, n, 1, 1])
    learn = safe_sigmoid(gen.learnable_fc(feat).reshape(bs, n, -1, 3)) - 0.5
    pts = torch.cat([fix, learn], dim=-2) * gs[..., None, 3:6]
    rot = quaternion_rotation(gs[..., 6:10]).transpose(-1, -2)
    return (rot[:, :, None] @ pts[..., None]).squeeze(-1) + gs[..., None, :3]


DENSE_BLOCK = 64                    # instances per sample_dense call (speed only)


class _Weights:
    """The [B, M, cams, levels, pts, groups] weights in the form sample_dense reads."""

    def __init__(self, w):
        self.w = w

    def dense(self):
        return self.w


def dfg(layer, kps, feat, anchor, embed, tables, metas):
    """DeformableFeatureAggregation.forward (camera embed, residual cat). ``kps`` builds the key
    points; the weights' softmax runs jointly over cameras x levels x points per group."""
    bs, m = feat.shape[:2]
    cams, levels, groups, pts_n = layer.num_cams, layer.num_levels, layer.num_groups, layer.num_pts
    points = kps(layer.kps_generator, anchor, feat)
    proj = metas["projection_mat"]
    cam_embed = layer.camera_encoder(proj[:, :, :3].reshape(bs, cams, -1))
    logits = layer.weights_fc((feat + embed)[:, :, None] + cam_embed[:, None]).reshape(bs, m, -1, groups)
    weights = logits.softmax(dim=-2).reshape(bs, m, cams, levels, pts_n, groups)
    hom = torch.cat([points, torch.ones_like(points[..., :1])], dim=-1)
    p2d = (proj[:, :, None, None] @ hom[:, None, ..., None]).squeeze(-1)          # [B, cams, M, P, 4]
    uv = p2d[..., :2] / torch.clamp(p2d[..., 2:3], min=1e-5) / metas["image_wh"][:, :, None, None]
    # the deformable-aggregation kernel samples only strictly inside the image
    vis = (uv[..., 0] > 0) & (uv[..., 0] < 1) & (uv[..., 1] > 0) & (uv[..., 1] < 1)
    # blocks of instances (each one's sum is its own): the dense sampling's [cams, G, C/G, M, P]
    # temporaries stay in cache, ~3x faster at the official widths; equal up to rounding
    sampled = torch.cat([sample_dense(tables, uv[:, :, i:i + DENSE_BLOCK], vis[:, :, i:i + DENSE_BLOCK],
                                      _Weights(weights[:, i:i + DENSE_BLOCK]))
                         for i in range(0, m, DENSE_BLOCK)], dim=1)
    return torch.cat([layer.output_proj(sampled), feat], dim=-1)


def sparse_conv(layer, gs_feature, kpt_anchor):
    """SparseConv3D.forward: indices from the batch minimum / grid_size, int32 truncation; the
    SubM conv itself (spatial shape = max index) is the leaf."""
    bs, g = gs_feature.shape[:2]
    xyz = kpt_anchor[..., :3].flatten(0, 1)
    idx = ((xyz - xyz.min(0, keepdim=True)[0]) / layer.grid_size[None, :]).to(torch.int32)
    return layer.layer(gs_feature, idx.reshape(bs, g, 3).long())


def velocity_refine(output, anchor, time_interval):
    output[..., REFINE_STATE] = output[..., REFINE_STATE] + anchor[..., REFINE_STATE]
    translation = torch.transpose(output[..., VX:], 0, -1)
    output[..., VX:] = torch.transpose(translation / time_interval, 0, -1) + anchor[..., VX:]
    return output


def refine_ins(layer, inst, anchor, anchor_embed, time_interval):
    """SparseBox3DRefinementModule: box on feat + embed, cls on feat, quality on feat + embed."""
    feature = inst + anchor_embed
    box = velocity_refine(layer.layers(feature), anchor, time_interval)
    return box, layer.cls_layers(inst), layer.quality_layers(feature)


def refine_gs(layer, gs_feature, anchor, anchor_embed, gs_anchor, gs_anchor_embed, time_interval, unit,
              n, k):
    """DualRefinementModule_GS (restrict_xyz): offsets += (2 safe_sigmoid - 1) * unit, scale
    clamp(softplus_10, 0.01, max), quaternion normalised; the box from mean_k(gs + embed).
    ``n``, ``k``: the module's constructor sizes, which its reshapes use (the released config
    writes ``n=900`` apart from the bank's ``num_anchor``; a run with fewer queries sets both)."""
    bs = anchor.shape[0]
    c = gs_feature.shape[-1]
    gs_feature = gs_feature + gs_anchor_embed
    out = layer.layers_gs(gs_feature)
    prob = 2 * safe_sigmoid(out[..., :3]) - 1
    delta = torch.stack([prob[..., i] * unit[i] for i in range(3)], dim=-1)
    xyz = delta + gs_anchor[..., :3]
    scales = torch.clamp(F.softplus(out[..., 3:6], beta=10), 0.01, GS_MAX_SCALE)
    rot = F.normalize(out[..., 6:10], dim=-1)
    new_gs = torch.cat([xyz, scales, rot], dim=-1).reshape(bs, n, k, 10)
    inst = torch.mean(gs_feature.reshape(bs, n, k, c), dim=2)
    feature = inst + anchor_embed
    box = velocity_refine(layer.layers_ins(feature), anchor, time_interval)
    return box, new_gs, layer.cls_layers(inst), layer.quality_layers(feature)


# ---------------------------------------------------------------- the head
class ReleasedHead:
    """Sparse4DHead.forward on the parameters of a guide_bench ``GUIDE`` (eval, no dropout).
    ``forward(tables, metas)`` -> classification / prediction / quality / prediction_gs lists
    (one entry per refine) and instance_id; the bank's state lives in ``self.bank``."""

    def __init__(self, model):
        head = model.head.det_head
        cfg = model.cfg
        self.cfg, self.p = cfg, head
        self.order = released_operation_order(1 + cfg.num_gs_decoders)
        if len(self.order) != len(head.layers):
            raise ValueError(f"{len(head.layers)} layers, the released order has {len(self.order)}")
        self.bank = ReleasedBank(head.instance_bank, cfg)
        pc = cfg.pc_range
        self.unit = [4 * (UNIT_XYZ[i] / (pc[i + 3] - pc[i])) for i in range(3)]

    def graph_model(self, i, query, key=None, value=None, query_pos=None, key_pos=None):
        """decouple_attn: cat(feature, embedding) as query / key, fc_before on the value."""
        query = torch.cat([query, query_pos], dim=-1)
        if key is not None:
            key = torch.cat([key, key_pos], dim=-1)
        if value is not None:
            value = self.p.fc_before(value)
        return self.p.fc_after(flash_attention(self.p.layers[i], query, key, value))

    def forward(self, tables, metas):
        p, bank, k, c = self.p, self.bank, self.cfg.num_gaussians, self.cfg.embed_dims
        bs = tables.batch
        inst, anchor, init_gs_feature, gs_anchor, temp_inst, temp_anchor, dt = bank.get(bs, metas)
        n = anchor.shape[1]
        anchor_embed = box_encoder(p.anchor_encoder, anchor)
        temp_embed = None if temp_anchor is None else box_encoder(p.anchor_encoder, temp_anchor)
        out = {"classification": [], "prediction": [], "quality": [], "prediction_gs": []}
        gs_feature = gs_anchor_embed = kpt_anchor = cls = None
        for i, op in enumerate(self.order):
            layer = p.layers[i]
            if op in ("norm_ins", "norm_gs"):
                if op == "norm_ins":
                    inst = layer(inst)
                else:
                    gs_feature = layer(gs_feature)
            elif op == "ffn_ins":
                inst = asymmetric_ffn(layer, inst)
            elif op == "ffn_gs":
                gs_feature = asymmetric_ffn(layer, gs_feature)
            elif op == "deformable_ins":
                inst = dfg(layer, box_key_points, inst, anchor, anchor_embed, tables, metas)
            elif op == "refine_ins":
                anchor, cls, qt = refine_ins(layer, inst, anchor, anchor_embed, dt)
                self._append(out, anchor, cls, qt, "no_gs")
                if len(out["prediction"]) == NUM_SINGLE_FRAME_DECODER:
                    inst, anchor = bank.update(inst, anchor, cls)
                anchor_embed = box_encoder(p.anchor_encoder, anchor)
                gs_feature = (inst.unsqueeze(2) + init_gs_feature.unsqueeze(1)).flatten(1, 2)
                gs_anchor = gs_anchor.unsqueeze(1).repeat(1, n, 1, 1)
                gs_anchor_embed = gs_encoder(p.gs_anchor_encoder, gs_anchor).flatten(1, 2)
            elif op == "temp_gnn_ins":
                inst = gs_feature.reshape(bs, n, k, c).mean(dim=2)
                inst = self.graph_model(i, inst, temp_inst, temp_inst, query_pos=anchor_embed,
                                        key_pos=temp_embed)
            elif op == "gnn_ins":
                inst = self.graph_model(i, inst, value=inst, query_pos=anchor_embed)
                gs_feature = inst.unsqueeze(2).repeat(1, 1, k, 1).flatten(1, 2) + gs_feature
            elif op == "sparse_conv_gs":
                xyz = anchor[..., None, :3] + gs_anchor[..., :3]
                kpt_anchor = torch.cat([xyz, gs_anchor[..., 3:]], dim=-1).flatten(1, 2)
                gs_feature = sparse_conv(layer, gs_feature, kpt_anchor)
            elif op == "deformable_gs":
                kpt_embed = gs_encoder(p.gs_anchor_encoder, kpt_anchor)
                gs_feature = dfg(layer, gaussian_key_points, gs_feature, kpt_anchor, kpt_embed, tables, metas)
            elif op == "refine_gs":
                anchor, gs_anchor, cls, qt = refine_gs(layer, gs_feature, anchor, anchor_embed,
                                                       gs_anchor.flatten(1, 2), gs_anchor_embed, dt,
                                                       self.unit, self.cfg.num_queries, k)
                self._append(out, anchor, cls, qt, gs_anchor)
                anchor_embed = box_encoder(p.anchor_encoder, anchor)
                if len(out["prediction"]) > NUM_SINGLE_FRAME_DECODER and temp_embed is not None:
                    temp_embed = anchor_embed[:, :bank.num_temp]
                gs_anchor_embed = gs_encoder(p.gs_anchor_encoder, gs_anchor).flatten(1, 2)
                inst = gs_feature.reshape(bs, n, k, c).mean(dim=2)
            else:
                raise ValueError(f"{op} is not supported")
        bank.cache(inst, anchor, cls, metas)
        out["instance_id"] = bank.get_instance_id(cls)
        return out

    @staticmethod
    def _append(out, box, cls, qt, gs):
        out["prediction"].append(box)
        out["classification"].append(cls)
        out["quality"].append(qt)
        out["prediction_gs"].append(gs)


def decode_box(box):
    """decoder.decode_box: [x, y, z, exp(size), yaw, v]."""
    yaw = torch.atan2(box[..., SIN_YAW], box[..., COS_YAW])
    return torch.cat([box[..., [X, Y, Z]], box[..., [W, L, H]].exp(), yaw[..., None], box[..., VX:]], dim=-1)


def released_decode(out, output_idx=-1):
    """SparseBox3DDecoder.decode with instance ids and quality (so the per-query max class);
    per sample: boxes, scores, labels, cls_scores (top-k order), instance_ids, gs (relative
    offsets, scales, quaternions) and ``occ``: the rows the eval_occ branch splats."""
    cls_scores, cls_ids = out["classification"][output_idx].sigmoid().max(dim=-1)
    cls_scores = cls_scores.unsqueeze(-1)
    box_preds, gs_preds = out["prediction"][output_idx], out["prediction_gs"][output_idx]
    bs, num_pred, num_cls = cls_scores.shape
    cls_scores, indices = cls_scores.flatten(start_dim=1).topk(min(NUM_OUTPUT, num_pred), dim=1)
    centerness = torch.gather(out["quality"][output_idx][..., CNS], 1, indices // num_cls)
    cls_scores_origin = cls_scores.clone()
    cls_scores = cls_scores * centerness.sigmoid()
    cls_scores, idx = torch.sort(cls_scores, dim=1, descending=True)
    indices = torch.gather(indices, 1, idx)
    result = []
    for i in range(bs):
        box = decode_box(box_preds[i, indices[i] // num_cls])
        scores = cls_scores[i]
        lo, hi = OCC_POST_FILTER_RANGE[:3], OCC_POST_FILTER_RANGE[3:]
        in_range = torch.ones_like(scores, dtype=torch.bool)
        for a in range(3):
            in_range &= (box[:, a] > lo[a]) & (box[:, a] < hi[a])
        result.append({"boxes_3d": box, "scores_3d": scores, "labels_3d": cls_ids[i][indices[i]],
                       "cls_scores": cls_scores_origin[i], "instance_ids": out["instance_id"][i, indices[i]],
                       "gs": gs_preds[i, indices[i] // num_cls],
                       "occ": (scores > OCC_SCORE_THRESHOLD) & in_range})
    return result
