"""Deformable feature aggregation against a float64 per-sample loop (docs/model.md, "Tests")."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from guide_bench.model.deformable import (  # noqa: E402
    DeformableAggregation,
    FeatureTables,
    project_points,
    sample_dense,
    sample_pruned,
)

W_IMG, H_IMG = 16, 8
K = np.array([[8.0, 0, 8, 0], [0, 4.0, 4, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


class FixedPoints(torch.nn.Module):
    """Key points given as the 'anchor' itself ([B, M, P, 3])."""

    def __init__(self, num_pts):
        super().__init__()
        self.num_pts = num_pts

    def forward(self, anchor, feat=None):
        return anchor


def _cameras():
    # camera 0 looks along +z of the ego frame; camera 1 is the same camera turned 90 deg about y
    # (looks along ego +x) and shifted, so some points are seen by both
    rot = np.array([[0.0, 0, -1, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    rot[0, 3] = 0.25
    return np.stack([K, K @ rot])


def _points():
    pts = [
        # centre, u = 0, u = 1, border
        [[0.1, 0.2, 2.0], [-1.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.999, 0.0, 1.0]],
        # behind, behind, inside, inside
        [[0.3, -0.1, -1.0], [2.0, 0.0, -1.0], [-0.0625, 0.0, 1.0], [0.5, 0.3, 3.0]],
        # seen by camera 1 too
        [[1.5, 0.1, 1.2], [2.0, -0.2, 2.0], [1.0, 0.2, 0.5], [0.0, 0.999, 1.0]],
    ]
    return np.array(pts)[None]                                  # [1, M=3, P=4, 3]


def _bilinear64(fmap, x, y):
    """Zero-padded bilinear of fmap [C, h, w] at pixel coords (x, y) (align_corners=False frame)."""
    C, h, w = fmap.shape
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    out = np.zeros(C)
    for dx in (0, 1):
        for dy in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (1 - abs(x - xi)) * (1 - abs(y - yi))
            if 0 <= xi < w and 0 <= yi < h:
                out += wgt * fmap[:, yi, xi]
    return out


def _reference(maps, proj, pts, weights, groups):
    """float64 loop: sum_{cam, level, point} w * bilinear, only for 0 < u < 1 and 0 < v < 1."""
    B, M, P, _ = pts.shape
    ncam = proj.shape[1]
    C = maps[0].shape[1]
    cg = C // groups
    out = np.zeros((B, M, C))
    for b in range(B):
        for m in range(M):
            for c in range(ncam):
                for p in range(P):
                    x = proj[b, c] @ np.append(pts[b, m, p], 1.0)
                    u = x[0] / max(x[2], 1e-5) / W_IMG
                    v = x[1] / max(x[2], 1e-5) / H_IMG
                    if not (0 < u < 1 and 0 < v < 1):
                        continue
                    for lvl, fm in enumerate(maps):
                        h, w = fm.shape[-2:]
                        s = _bilinear64(fm[b * ncam + c], u * w - 0.5, v * h - 0.5)
                        for g in range(groups):
                            sl = slice(g * cg, (g + 1) * cg)
                            out[b, m, sl] += weights[b, m, c, lvl, p, g] * s[sl]
    return out


@pytest.fixture
def setup():
    torch.manual_seed(0)
    C, G, L = 8, 2, 2
    maps = [torch.randn(2, C, 4, 8), torch.randn(2, C, 2, 4)]      # 1 sample x 2 cameras, strides 2 and 4
    proj = torch.tensor(_cameras()[None], dtype=torch.float32)
    pts = torch.tensor(_points(), dtype=torch.float32)
    dfg = DeformableAggregation(C, G, L, 2, FixedPoints(pts.shape[2]), attn_drop=0.0).eval()
    with torch.no_grad():
        dfg.weights_fc.weight.normal_(0, 0.5)
        dfg.weights_fc.bias.normal_(0, 0.5)
    feat = torch.randn(1, pts.shape[1], C)
    embed = torch.randn(1, pts.shape[1], C)
    wh = torch.tensor([[W_IMG, H_IMG]] * 2, dtype=torch.float32)[None]
    return dfg, maps, proj, pts, feat, embed, wh, G


def test_visibility_is_strict_and_behind_camera_is_invisible(setup):
    dfg, maps, proj, pts, feat, embed, wh, G = setup
    uv, vis = project_points(pts, proj, wh)
    v = vis[0, 0]                                                  # camera 0
    assert v[0].tolist() == [True, False, False, True]             # u = 0 and u = 1 excluded
    assert v[1, :2].tolist() == [False, False]                     # behind the camera
    assert uv[0, 0, 0, 1, 0].item() == 0.0 and uv[0, 0, 0, 2, 0].item() == 1.0
    assert vis[0, 1].any() and (vis[0, 0] & vis[0, 1]).any()       # some points seen by both cameras


def test_dfg_matches_float64_loop(setup):
    dfg, maps, proj, pts, feat, embed, wh, G = setup
    with torch.no_grad():
        w = dfg.weights(feat, embed, proj)
        uv, vis = project_points(pts, proj, wh)
        got = sample_pruned(FeatureTables(maps, 1, 2, G), uv, vis, w).double().numpy()
        out = dfg(feat, pts, embed, FeatureTables(maps, 1, 2, G), proj, wh)
    ref = _reference([m.double().numpy() for m in maps], proj.double().numpy(), pts.double().numpy(),
                     w.dense().double().numpy(), G)
    assert np.abs(got - ref).max() <= 1e-5
    assert np.abs(ref).max() > 0.1                                  # the case samples something
    # the module output is cat(output_proj(sum), feat)
    w_out, b_out = (t.detach().double().numpy() for t in (dfg.output_proj.weight, dfg.output_proj.bias))
    proj_ref = ref @ w_out.T + b_out
    assert np.abs(out[..., :8].double().numpy() - proj_ref).max() <= 1e-5
    assert torch.equal(out[..., 8:], feat)


def test_pruned_equals_dense_grid_sample(setup):
    dfg, maps, proj, pts, feat, embed, wh, G = setup
    with torch.no_grad():
        w = dfg.weights(feat, embed, proj)
        uv, vis = project_points(pts, proj, wh)
        t = FeatureTables(maps, 1, 2, G)
        a, b = sample_pruned(t, uv, vis, w), sample_dense(t, uv, vis, w)
    assert torch.allclose(a, b, atol=1e-5)


def test_softmax_is_joint_over_cameras_levels_points(setup):
    dfg, maps, proj, pts, feat, embed, wh, G = setup
    L, P = 2, pts.shape[2]
    lvl, pt, grp = 1, 2, 1
    with torch.no_grad():
        dfg.weights_fc.weight.zero_()
        bias = torch.zeros(L * P * G)
        bias[(lvl * P + pt) * G + grp] = 50.0                        # logits laid out (level, point, group)
        dfg.weights_fc.bias.copy_(bias)
        w = dfg.weights(feat, embed, proj).dense()                  # [B, M, cams, L, P, G]
    assert w.shape == (1, 3, 2, L, P, G)
    sums = w.sum(dim=(2, 3, 4))
    assert torch.allclose(sums, torch.ones_like(sums))              # one softmax per group over cams x L x P
    # the one-hot logit wins in both cameras (the same logit there): 1/2 each
    assert torch.allclose(w[0, :, :, lvl, pt, grp], torch.full((3, 2), 0.5), atol=1e-6)
    # the other group is uniform over the 2 x 2 x 4 = 16 slots
    assert torch.allclose(w[..., 0], torch.full_like(w[..., 0], 1 / 16))


def test_dfg_gradients_reach_features_and_points(setup):
    dfg, maps, proj, pts, feat, embed, wh, G = setup
    maps = [m.clone().requires_grad_() for m in maps]
    pts = pts.clone().requires_grad_()
    out = dfg(feat, pts, embed, FeatureTables(maps, 1, 2, G), proj, wh)
    out[..., :8].sum().backward()
    assert maps[0].grad.abs().sum() > 0 and pts.grad.abs().sum() > 0


def _released_weights(dfg, feat, embed, proj):
    """The released computation in float64: weights_fc over feat + embed + camera embedding for
    every (instance, camera), then one softmax per group over cameras x levels x points."""
    B, M = feat.shape[:2]
    N, L, P, G = dfg.num_cams, dfg.num_levels, dfg.num_pts, dfg.num_groups
    d = {k: v.double() for k, v in dfg.state_dict().items()}
    cam_embed = dfg.camera_encoder.double()(proj[:, :, :3].reshape(B, N, 12).double())
    dfg.camera_encoder.float()
    x = (feat + embed).double()[:, :, None] + cam_embed[:, None]                # [B, M, N, C]
    logits = x @ d["weights_fc.weight"].T + d["weights_fc.bias"]                # [B, M, N, L*P*G]
    return logits.reshape(B, M, -1, G).softmax(dim=-2).reshape(B, M, N, L, P, G)


@pytest.mark.parametrize("training", [False, True])
def test_factorised_weights_equal_the_released_softmax(setup, training):
    dfg, maps, proj, pts, feat, embed, wh, G = setup
    dfg.train(training)
    dfg.attn_drop = 0.3
    with torch.no_grad():
        torch.manual_seed(5)
        w = dfg.weights(feat, embed, proj)
        want = _released_weights(dfg, feat, embed, proj)
        if training:                          # the same draw the released layer makes
            torch.manual_seed(5)
            keep = torch.rand(want.shape[0], want.shape[1], want.shape[2], 1, want.shape[4], 1) > 0.3
            want = want * keep / 0.7
            assert 0 < keep.float().mean() < 1
        dense = w.dense()
        assert torch.allclose(dense.double(), want, atol=1e-6, rtol=1e-5)
        b, m, c, p = torch.nonzero(torch.ones(dense.shape[0], dense.shape[1], dense.shape[2], dense.shape[4]),
                                   as_tuple=True)
        for lvl in range(dense.shape[3]):
            assert torch.allclose(w.at(b, m, c, lvl, p), dense[b, m, c, lvl, p], atol=1e-7)
    assert want.max() > 0.05
