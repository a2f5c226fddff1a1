"""Key-point generators and deformable feature aggregation (DFG) over 6 cameras x FPN levels.

Semantics (docs/model.md, "Semantics kept from the release"): per camera,
weights_fc(feat + embed + camera_encoder(P[:3]))
gives (level, point, group) logits; the softmax runs *jointly* over cameras x levels x points
per group, invisible cameras included. A sample counts only if its normalised pixel (u, v) is
strictly inside (0, 1); it is bilinear at ``u * W_l - 0.5`` with zero padding (what
``grid_sample(align_corners=False)`` does). Channel c belongs to group c // (C / groups).

The sampling never materialises [B, M, cams, levels, points, C]: the visible (instance, camera,
point) triples are pruned first, then one ``embedding_bag(mode="sum")`` per (level, group) sums
the four bilinear corners times the softmax weight straight into each instance's output.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from guide_bench.model import state as S
from guide_bench.model.encoders import linear_relu_ln

# the 7 fixed key points of the released config: centre and +-0.45 per axis (times the size)
FIX_SCALE = ((0.0, 0.0, 0.0), (0.45, 0.0, 0.0), (-0.45, 0.0, 0.0), (0.0, 0.45, 0.0),
             (0.0, -0.45, 0.0), (0.0, 0.0, 0.45), (0.0, 0.0, -0.45))


class BoxKeyPoints(nn.Module):
    """Fixed + learnable ``(sigmoid(fc) - 0.5) * lwh`` points, rotated by yaw, at the centre."""

    def __init__(self, embed_dims, num_learnable=6, fix_scale=FIX_SCALE):
        super().__init__()
        self.fix_scale = nn.Parameter(torch.tensor(fix_scale, dtype=torch.float32), requires_grad=False)
        self.num_learnable = num_learnable
        if num_learnable:
            self.learnable_fc = nn.Linear(embed_dims, num_learnable * 3)
        self.num_pts = len(fix_scale) + num_learnable

    def forward(self, anchor, feat=None):
        size = anchor[..., None, S.SIZE].exp()
        pts = self.fix_scale * size
        if self.num_learnable and feat is not None:
            learn = self.learnable_fc(feat).unflatten(-1, (self.num_learnable, 3)).sigmoid() - 0.5
            pts = torch.cat([pts, learn * size], dim=-2)
        rot = S.yaw_matrix(anchor)
        return (rot[..., None, :, :] @ pts[..., None]).squeeze(-1) + anchor[..., None, S.POS]

    @staticmethod
    def anchor_projection(anchor, T_src2dst, time_interval):
        """Move cached box states into the current ego frame: centre + v dt, then the rigid
        motion ``T_src2dst [B, 4, 4]``; yaw (via cos, sin) and velocity rotated."""
        rot, trans = T_src2dst[:, None, :3, :3], T_src2dst[:, None, :3, 3]
        centre = anchor[..., S.POS] + anchor[..., S.VEL] * time_interval[:, None, None]
        centre = (rot @ centre[..., None]).squeeze(-1) + trans
        cs = (rot[..., :2, :2] @ anchor[..., [S.COS, S.SIN], None]).squeeze(-1)
        vel = (rot @ anchor[..., S.VEL, None]).squeeze(-1)
        return torch.cat([centre, anchor[..., S.SIZE], cs[..., [1, 0]], vel], dim=-1)


class GaussianKeyPoints(nn.Module):
    """Fixed + learnable points at ``R(q)^T (pts * scale) + mean`` of a Gaussian state."""

    def __init__(self, embed_dims, num_learnable=2, fix_scale=FIX_SCALE):
        super().__init__()
        # not a parameter in the released code (a float64 array made a tensor of the input's
        # dtype at use): python floats, out of the state dict, exact in float64 runs
        self.fix_scale = tuple(tuple(float(v) for v in p) for p in fix_scale)
        self.num_learnable = num_learnable
        if num_learnable:
            self.learnable_fc = nn.Linear(embed_dims, num_learnable * 3)
        self.num_pts = len(fix_scale) + num_learnable

    def forward(self, gs, feat=None):
        pts = gs.new_tensor(self.fix_scale).expand(*gs.shape[:-1], -1, -1)
        if self.num_learnable and feat is not None:
            learn = self.learnable_fc(feat).unflatten(-1, (self.num_learnable, 3)).clamp(-9.21, 9.21)
            pts = torch.cat([pts, learn.sigmoid() - 0.5], dim=-2)
        pts = pts * gs[..., None, 3:6]
        # R(q)^T applied to each point as a row vector: pts @ R (one [P, 3] x [3, 3] per Gaussian)
        rot = S.quat_matrix(F.normalize(gs[..., 6:10], dim=-1))
        return pts @ rot + gs[..., None, 0:3]


def project_points(points, projection_mat, image_wh):
    """points [B, M, P, 3] -> normalised (u, v) [B, cams, M, P, 2] and strict visibility mask."""
    ones = torch.ones_like(points[..., :1])
    hom = torch.cat([points, ones], dim=-1)                       # [B, M, P, 4]
    cam = torch.einsum("bcij,bmpj->bcmpi", projection_mat[..., :3, :], hom)
    uv = cam[..., :2] / cam[..., 2:3].clamp(min=1e-5)
    uv = uv / image_wh[:, :, None, None, :]
    vis = (uv[..., 0] > 0) & (uv[..., 0] < 1) & (uv[..., 1] > 0) & (uv[..., 1] < 1)
    return uv, vis


class FeatureTables:
    """FPN maps in the layout the pruned gather reads: per level ``[G, B*cams*h*w, C/G]``."""

    def __init__(self, feature_maps, batch, num_cams, num_groups):
        self.batch, self.num_cams, self.num_groups = batch, num_cams, num_groups
        self.maps = feature_maps                                   # [B*cams, C, h, w] per level
        self.shapes = [tuple(f.shape[-2:]) for f in feature_maps]
        self.tables = []
        for f in feature_maps:
            n, c, h, w = f.shape
            t = f.reshape(n, num_groups, c // num_groups, h, w).permute(1, 0, 3, 4, 2)
            self.tables.append(t.reshape(num_groups, n * h * w, c // num_groups).contiguous())


def sample_pruned(tables: FeatureTables, uv, vis, weights):
    """Sum over cameras x levels x points of weights * bilinear(features).

    uv [B, cams, M, P, 2], vis [B, cams, M, P] bool, weights: JointWeights.
    Returns [B, M, C].
    """
    B, ncam, M, P = vis.shape
    G = tables.num_groups
    # visible triples ordered by bag (b, m) so that each instance's entries are contiguous
    b, m, c, p = (vis.permute(0, 2, 1, 3)).nonzero(as_tuple=True)
    bag = b * M + m
    counts = torch.bincount(bag, minlength=B * M)
    offsets = torch.cumsum(counts, 0) - counts
    uv_v = uv[b, c, m, p]                                          # [V, 2]
    cam_row = b * ncam + c
    acc = [0.0] * G
    for lvl, (h, w) in enumerate(tables.shapes):
        x = uv_v[:, 0] * w - 0.5
        y = uv_v[:, 1] * h - 0.5
        x0, y0 = x.detach().floor(), y.detach().floor()
        fx, fy = x - x0, y - y0
        x0, y0 = x0.long(), y0.long()
        idx, bil = [], []
        for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                            (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            xi, yi = x0 + dx, y0 + dy
            ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
            idx.append((cam_row * h + yi.clamp(0, h - 1)) * w + xi.clamp(0, w - 1))
            bil.append(wgt * ok)
        idx = torch.stack(idx, 1).reshape(-1)                      # [V*4], bag order kept
        bil = torch.stack(bil, 1)                                  # [V, 4]
        wl = weights.at(b, m, c, lvl, p)                            # [V, G]
        for g in range(G):
            psw = (bil * wl[:, g:g + 1]).reshape(-1)
            acc[g] = acc[g] + F.embedding_bag(idx, tables.tables[lvl][g], offsets * 4, mode="sum",
                                              per_sample_weights=psw)
    return torch.cat(acc, dim=-1).reshape(B, M, -1)


def sample_dense(tables: FeatureTables, uv, vis, weights):
    """Reference: ``grid_sample`` of every point in every camera and level (materialises it all)."""
    B, ncam, M, P = vis.shape
    G = tables.num_groups
    weights = weights.dense()
    total = 0
    for lvl, f in enumerate(tables.maps):
        grid = (uv * 2 - 1).reshape(B * ncam, M, P, 2)
        s = F.grid_sample(f, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        s = s.reshape(B, ncam, G, -1, M, P) * vis[:, :, None, None]           # [B, cam, G, Cg, M, P]
        w = weights[:, :, :, lvl].permute(0, 2, 4, 1, 3)[:, :, :, None]      # [B, cam, G, 1, M, P]
        total = total + (s * w).sum(dim=(1, 5))                               # [B, G, Cg, M]
    return total.permute(0, 3, 1, 2).reshape(B, M, -1)


class JointWeights:
    """DFG's weights, softmax(inst + cam) jointly over cameras x levels x points per group,
    kept factorised: ``inst`` [B, M, L*P, G] depends on the instance, ``cam`` [B, cams, L*P, G]
    on the camera. The normaliser factorises over the cameras,
    ``log Z[b, m, g] = logsumexp_lp(inst[b, m, lp, g] + logsumexp_c cam[b, c, lp, g])``, so only
    the weights of visible samples are ever computed (not the [B, M, cams, L, P, G] tensor).
    ``log Z`` is folded into ``inst`` once; a sample's G weights are then two contiguous rows.
    ``keep`` [B, M, cams, 1, P, 1]: the training's attention dropout (scaled by 1 / (1 - drop))."""

    def __init__(self, inst, cam, sizes, keep=None, drop=0.0):
        self.num_cams, self.num_levels, self.num_pts = sizes
        self.keep, self.drop = keep, drop
        log_z = torch.logsumexp(inst + torch.logsumexp(cam, dim=1)[:, None], dim=2)   # [B, M, G]
        self.inst = (inst - log_z[:, :, None]).contiguous()                          # [B, M, L*P, G]
        self.cam = cam.contiguous()

    def at(self, b, m, c, lvl: int, p):
        """[V, G] weights of the samples (b, m, camera c, level lvl, point p)."""
        _, M, LP, G = self.inst.shape
        lp = lvl * self.num_pts + p
        w = torch.exp(self.inst.view(-1, G).index_select(0, (b * M + m) * LP + lp)
                      + self.cam.view(-1, G).index_select(0, (b * self.num_cams + c) * LP + lp))
        if self.keep is not None:
            w = w * self.keep[b, m, c, 0, p] / (1 - self.drop)
        return w

    def dense(self):
        """The whole [B, M, cams, L, P, G] tensor (references and tests)."""
        B, M, _, G = self.inst.shape
        N, L, P = self.num_cams, self.num_levels, self.num_pts
        w = torch.exp(self.inst[:, :, None] + self.cam[:, None]).view(B, M, N, L, P, G)
        if self.keep is not None:
            w = w * self.keep / (1 - self.drop)
        return w


class DeformableAggregation(nn.Module):
    """DFG with camera embedding, joint softmax and ``cat(output_proj(sum), feat)`` output."""

    def __init__(self, embed_dims, num_groups, num_levels, num_cams, kps_generator, attn_drop=0.15):
        super().__init__()
        self.embed_dims, self.num_groups = embed_dims, num_groups
        self.num_levels, self.num_cams = num_levels, num_cams
        self.attn_drop = attn_drop
        self.kps_generator = kps_generator
        self.num_pts = kps_generator.num_pts
        self.output_proj = nn.Linear(embed_dims, embed_dims)
        self.camera_encoder = nn.Sequential(*linear_relu_ln(embed_dims, 1, 2, 12))
        self.weights_fc = nn.Linear(embed_dims, num_groups * num_levels * self.num_pts)
        self.dense = False  # benchmarks switch to the grid_sample reference

    def weights(self, feat, embed, projection_mat) -> JointWeights:
        """The joint softmax over cameras x levels x points per group (see JointWeights)."""
        B, M = feat.shape[:2]
        N, L, P, G = self.num_cams, self.num_levels, self.num_pts, self.num_groups
        cam_embed = self.camera_encoder(projection_mat[:, :, :3].reshape(B, N, 12))
        # weights_fc(x + e_cam) = weights_fc(x) + W e_cam: one GEMM per instance, not one per
        # (instance, camera)
        inst = self.weights_fc(feat + embed).view(B, M, L * P, G)
        cam = F.linear(cam_embed, self.weights_fc.weight).view(B, N, L * P, G)
        keep = None
        if self.training and self.attn_drop > 0:
            keep = torch.rand(B, M, N, 1, P, 1, device=feat.device) > self.attn_drop
        return JointWeights(inst, cam, (N, L, P), keep, self.attn_drop)

    def forward(self, feat, anchor, embed, tables: FeatureTables, projection_mat, image_wh):
        pts = self.kps_generator(anchor, feat)
        w = self.weights(feat, embed, projection_mat)
        uv, vis = project_points(pts, projection_mat, image_wh)
        sampled = (sample_dense if self.dense else sample_pruned)(tables, uv, vis, w)
        return torch.cat([self.output_proj(sampled), feat], dim=-1)
