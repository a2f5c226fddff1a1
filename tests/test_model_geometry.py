"""Gaussian covariance convention, key points and the ego-axis Gaussian offsets."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from guide_bench.model import state as S  # noqa: E402
from guide_bench.model.deformable import BoxKeyPoints, GaussianKeyPoints  # noqa: E402
from guide_bench.model.refinement import GaussianRefinement, gaussian_world  # noqa: E402


def _quat_z(deg):
    a = math.radians(deg) / 2
    return torch.tensor([math.cos(a), 0.0, 0.0, math.sin(a)], dtype=torch.float64)


def test_rt_s2_r_major_axis_at_minus_30_degrees():
    cov = S.gaussian_covariance(torch.tensor([2.0, 0.5, 0.5], dtype=torch.float64), _quat_z(30))
    vals, vecs = torch.linalg.eigh(cov)
    major = vecs[:, -1] * torch.sign(vecs[0, -1])
    assert vals[-1].item() == pytest.approx(4.0)
    assert math.degrees(math.atan2(major[1].item(), major[0].item())) == pytest.approx(-30.0, abs=1e-9)


def test_gaussian_key_points_follow_the_rows_of_r():
    gen = GaussianKeyPoints(8, num_learnable=0).double()
    mean, scale = torch.tensor([1.0, 2.0, 3.0]).double(), torch.tensor([2.0, 0.5, 0.5]).double()
    gs = torch.cat([mean, scale, _quat_z(30)])[None, None]
    pts = gen(gs)[0, 0]                                            # [7, 3]
    d = pts[1] - pts[0]                                            # the (+0.45, 0, 0) point
    assert pts[0].tolist() == [1.0, 2.0, 3.0]
    assert d.norm().item() == pytest.approx(0.9)
    assert math.degrees(math.atan2(d[1].item(), d[0].item())) == pytest.approx(-30.0, abs=1e-9)


def test_box_key_points_rotate_with_yaw():
    gen = BoxKeyPoints(8, num_learnable=0).double()
    box = torch.zeros(1, 1, 11, dtype=torch.float64)
    box[..., S.SIZE] = torch.log(torch.tensor([4.0, 2.0, 1.0])).double()
    box[..., S.SIN], box[..., S.COS] = 1.0, 0.0                     # yaw 90 deg
    pts = gen(box)[0, 0]
    assert torch.allclose(pts[1], torch.tensor([0.0, 1.8, 0.0], dtype=torch.float64))  # +0.45 l along heading


def test_a_yaw_change_leaves_gaussian_world_positions_unchanged():
    torch.manual_seed(0)
    C, N, K = 16, 3, 4
    ref = GaussianRefinement(C, 10, K, (0.03125, 0.03125, 0.0769), 100.0).double()
    gs_feat, gs_embed = torch.randn(1, N * K, C).double(), torch.randn(1, N * K, C).double()
    gs_anchor = torch.randn(1, N * K, 10).double()
    embed = torch.randn(1, N, C).double()
    a1 = torch.randn(1, N, 11).double()
    a2 = a1.clone()
    a2[..., S.SIN], a2[..., S.COS] = torch.sin(torch.tensor(1.3)), torch.cos(torch.tensor(1.3))
    dt = torch.tensor([0.5]).double()
    box1, g1, _, _ = ref(gs_feat, a1, embed, gs_anchor, gs_embed, dt)
    box2, g2, _, _ = ref(gs_feat, a2, embed, gs_anchor, gs_embed, dt)
    assert not torch.allclose(box1[..., S.YAW], box2[..., S.YAW])
    assert torch.equal(g1, g2)
    assert torch.allclose(gaussian_world(box1, g1), gaussian_world(box2, g2))
    # offsets move by at most the unit per layer, in ego axes
    step = (g1[0].reshape(-1, 10)[:, :3] - gs_anchor[0, :, :3]).abs().max(dim=0).values
    assert (step <= torch.tensor([0.03125, 0.03125, 0.0769]).double() + 1e-12).all()


def test_float64_runs_use_the_float64_constants():
    # 0.45 and 1/13 are not float32 numbers: a float32 constant cast up would be off by ~1e-8
    gen = GaussianKeyPoints(8, num_learnable=0).double()
    gs = torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)[None, None]
    pts = gen(gs)[0, 0]
    assert pts[1, 0].item() == 0.45 and pts[1].dtype == torch.float64
    assert abs(float(torch.tensor(0.45, dtype=torch.float32)) - 0.45) > 1e-9       # the test can fail
    unit = (0.03125, 0.03125, 1 / 13)
    ref = GaussianRefinement(4, 10, 1, unit, 100.0).double()
    torch.nn.init.zeros_(ref.layers_gs[-2].weight)
    with torch.no_grad():
        ref.layers_gs[-2].bias.copy_(torch.tensor([0.0, 0.0, 20.0] + [0.0] * 7))  # z offset saturates
    z = torch.zeros(1, 1, 4, dtype=torch.float64)
    box, gs0 = torch.zeros(1, 1, 11, dtype=torch.float64), torch.zeros(1, 1, 10, dtype=torch.float64)
    _, g, _, _ = ref(z, box, z, gs0, z, torch.ones(1, dtype=torch.float64))
    want = (2 / (1 + math.exp(-9.21)) - 1) * (1 / 13)
    assert g[0, 0, 0, 2].item() == pytest.approx(want, rel=1e-15, abs=0)
    assert float(torch.tensor(1 / 13, dtype=torch.float32)) != pytest.approx(1 / 13, rel=1e-9, abs=0)
    # and the state dict is unchanged: the constants are no buffers
    assert not any("offset_unit" in k for k in ref.state_dict()) and "fix_scale" not in gen.state_dict()
