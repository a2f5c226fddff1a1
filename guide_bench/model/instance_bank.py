"""Instance bank: learnable anchors and Gaussian template, temporal cache and track ids.

Per frame (docs/model.md, "Semantics kept from the release"): cached anchors are moved into
the current ego frame with
``T_global^-1(now) T_global(prev)`` after ``centre += v dt``; after the first refine the
current frame's top ``num_queries - num_cached`` (by max logit) follow the cached ones. The
cache is dropped when the scene changes or ``|dt| > max_time_interval`` (intended behaviour:
with no valid sample in the batch the cache is not attended to either). After the last layer
the confidence ``max(decay * prev, sigmoid(max logit))`` on the cached slots picks the top
``num_cached`` (detached). Track ids: cached slots keep theirs, every other slot gets a fresh
id each frame; ids follow the top-``num_cached`` re-ordering.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from guide_bench.model import state as S
from guide_bench.model.deformable import BoxKeyPoints


def default_anchors(n: int, pc_range, seed: int = 0) -> torch.Tensor:
    """Anchors without k-means: centres on rings over the range, size 1 m, yaw 90 deg, v = 0."""
    g = torch.Generator().manual_seed(seed)
    rmax = min(abs(pc_range[0]), abs(pc_range[3]), abs(pc_range[1]), abs(pc_range[4])) * 0.9
    r = rmax * torch.sqrt(torch.rand(n, generator=g))
    a = 2 * math.pi * torch.rand(n, generator=g)
    anchor = torch.zeros(n, 11)
    anchor[:, S.X], anchor[:, S.Y] = r * torch.cos(a), r * torch.sin(a)
    anchor[:, S.Z] = -0.5
    anchor[:, S.SIN] = 1.0
    return anchor


def default_gs_anchor(k: int, offset_range=(0.0, 1.0), seed: int = 1) -> torch.Tensor:
    """Offsets U[-1, 1] (scaled into the range), scales inverse-sigmoid of U(0, 1), q = (1,0,0,0)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = offset_range
    off = lo + (hi - lo) * (torch.rand(k, 3, generator=g) - 0.5) * 2
    u = torch.rand(k, 3, generator=g).clamp(1e-4, 1 - 1e-4)
    quat = torch.zeros(k, 4)
    quat[:, 0] = 1
    return torch.cat([off, torch.log(u / (1 - u)), quat], dim=-1)


def _topk(conf, k, *tensors):
    val, idx = conf.topk(k, dim=1)
    return val, [t.gather(1, idx[..., None].expand(-1, -1, t.shape[-1])) for t in tensors]


class InstanceBank(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.num_queries, self.num_cached = cfg.num_queries, cfg.num_cached
        self.decay, self.max_dt = cfg.confidence_decay, cfg.max_time_interval
        self.default_dt = cfg.default_time_interval
        self.quirks = "fixed"       # or "release": GUIDE.set_quirks
        self.anchor = nn.Parameter(default_anchors(cfg.num_queries, cfg.pc_range))
        self.instance_feature = nn.Parameter(torch.zeros(cfg.num_queries, cfg.embed_dims),
                                             requires_grad=False)
        self.gs_anchor = nn.Parameter(default_gs_anchor(cfg.num_gaussians, cfg.gs_offset_range))
        self.gs_feature = nn.Parameter(torch.zeros(cfg.num_gaussians, cfg.embed_dims), requires_grad=False)
        self.anchor_handler = BoxKeyPoints(cfg.embed_dims, 0, ((0.0, 0.0, 0.0),))
        self.reset()

    def reset(self, keep_ids: bool = False):
        """Drop the cache; ``keep_ids``: the track-id counter goes on (ids stay unique)."""
        next_id = self.prev_id if keep_ids else 0
        self.cached_feature = self.cached_anchor = None
        self.confidence = self.temp_confidence = None
        self.mask = None
        self.instance_id = None
        self.prev = None            # timestamp, T_global, scene of the cached frame
        self.prev_id = next_id

    # ------------------------------------------------------------------ per frame
    def get(self, batch: int, metas: dict):
        """Fresh queries + (projected) cache. Returns inst, anchor, gs_feat, gs_anchor,
        cached feature or None, cached anchor or None, time_interval [B]."""
        inst = self.instance_feature[None].expand(batch, -1, -1)
        anchor = self.anchor[None].expand(batch, -1, -1)
        gs_feat = self.gs_feature[None].expand(batch, -1, -1)
        gs_anchor = self.gs_anchor[None].expand(batch, -1, -1)
        ts = torch.as_tensor(metas["timestamp"], dtype=torch.float64, device=anchor.device)
        if self.cached_anchor is not None and self.cached_anchor.shape[0] == batch:
            dt64 = ts - self.prev["timestamp"]
            release = self.quirks == "release"
            if release:  # the released mask: the gap in the features' dtype, no scene test
                mask = dt64.to(anchor.dtype).abs() <= self.max_dt
            else:
                same = torch.tensor([a == b for a, b in zip(metas["scene"], self.prev["scene"])],
                                    device=anchor.device)
                mask = (dt64.abs() <= self.max_dt) & same
            if release or bool(mask.any()):
                self.mask = mask
                dt = dt64.to(anchor.dtype)
                t_now_inv = torch.as_tensor(metas["T_global_inv"], dtype=torch.float64,
                                            device=anchor.device)
                T = (t_now_inv @ self.prev["T_global"]).to(anchor.dtype)
                self.cached_anchor = self.anchor_handler.anchor_projection(self.cached_anchor, T, dt)
                dt = torch.where((dt != 0) & mask, dt, torch.full_like(dt, self.default_dt))
                return inst, anchor, gs_feat, gs_anchor, self.cached_feature, self.cached_anchor, dt
        self.reset(keep_ids=True)   # ids stay unique over a whole run
        dt = torch.full((batch,), self.default_dt, dtype=anchor.dtype, device=anchor.device)
        return inst, anchor, gs_feat, gs_anchor, None, None, dt

    def update(self, inst, anchor, cls):
        """After the first refine: cached instances first, then the current top N - cached."""
        if self.cached_feature is None:
            return inst, anchor
        n_new = self.num_queries - self.num_cached
        _, (sel_f, sel_a) = _topk(cls.max(dim=-1).values, n_new, inst, anchor)
        sel_f = torch.cat([self.cached_feature, sel_f], dim=1)
        sel_a = torch.cat([self.cached_anchor, sel_a], dim=1)
        m = self.mask[:, None, None]
        inst, anchor = torch.where(m, sel_f, inst), torch.where(m, sel_a, anchor)
        self.confidence = torch.where(self.mask[:, None], self.confidence, torch.zeros_like(self.confidence))
        if self.instance_id is not None:
            self.instance_id = torch.where(self.mask[:, None], self.instance_id,
                                           torch.full_like(self.instance_id, -1))
        return inst, anchor

    def cache(self, inst, anchor, cls, metas):
        if self.num_cached <= 0:
            return
        conf = cls.detach().max(dim=-1).values.sigmoid()
        if self.confidence is not None:
            head = torch.maximum(self.confidence * self.decay, conf[:, :self.num_cached])
            conf = torch.cat([head, conf[:, self.num_cached:]], dim=1)
        self.temp_confidence = conf
        self.confidence, (self.cached_feature, self.cached_anchor) = _topk(
            conf, self.num_cached, inst.detach(), anchor.detach())
        dev = anchor.device
        self.prev = {"timestamp": torch.as_tensor(metas["timestamp"], dtype=torch.float64, device=dev),
                     "T_global": torch.as_tensor(metas["T_global"], dtype=torch.float64, device=dev),
                     "scene": list(metas["scene"])}

    def track_ids(self, cls):
        """Ids of the current slots: cached slots keep theirs, the others get fresh ones."""
        B, N = cls.shape[:2]
        ids = torch.full((B, N), -1, dtype=torch.int64, device=cls.device)
        if self.instance_id is not None and self.instance_id.shape[0] == B:
            ids[:, :self.instance_id.shape[1]] = self.instance_id
        new = ids < 0
        n = int(new.sum())
        ids[new] = torch.arange(self.prev_id, self.prev_id + n, device=cls.device)
        self.prev_id += n
        conf = self.temp_confidence if self.temp_confidence is not None else cls.max(dim=-1).values
        _, (kept,) = _topk(conf, self.num_cached, ids[..., None])
        self.instance_id = torch.cat([kept[..., 0], torch.full((B, N - self.num_cached), -1,
                                                               dtype=torch.int64, device=cls.device)], dim=1)
        return ids
