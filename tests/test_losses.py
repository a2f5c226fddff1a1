"""Matching and losses of the training (docs/model.md, "What a step computes") on hand-built cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from guide_bench.core.protocol import load_protocol  # noqa: E402
from guide_bench.model import losses as L  # noqa: E402
from guide_bench.model.matching import focal_cost, hungarian, match_cost, match_layer  # noqa: E402

GRID = load_protocol().grid
LN2 = math.log(2.0)


def target(x, y, z, length=4.0, w=2.0, h=1.5, yaw=0.0, vx=0.0, vy=0.0):
    return [x, y, z, math.log(length), math.log(w), math.log(h), math.sin(yaw), math.cos(yaw), vx, vy]


def state(t):
    return list(t) + [0.0]


def test_hungarian_with_empty_gt_is_all_background():
    logits = torch.zeros(1, 5, 10)
    boxes = torch.zeros(1, 5, 11)
    m = match_layer(logits, boxes, [torch.zeros(0, dtype=torch.long)], [torch.zeros(0, 10)])
    assert len(m[0][0]) == 0 and len(m[0][1]) == 0
    out, pos = L.layer_losses({"cls": logits, "box": boxes, "quality": None},
                              [{"labels": torch.zeros(0, dtype=torch.long), "targets": torch.zeros(0, 10)}],
                              m, L.LossWeights(), 10)
    # every logit 0 is a negative: 0.75 * 0.5^2 * ln 2 each, 50 of them, / max(#pos, 1) = 1, x2
    assert out["cls"].item() == pytest.approx(2 * 50 * 0.75 * 0.25 * LN2, rel=1e-6)
    assert out["box"].item() == 0.0


def test_hungarian_known_assignment_by_boxes():
    gt_t = torch.tensor([target(10, 0, 0), target(-5, 3, 1)])
    boxes = torch.tensor([state(target(-5, 3, 1)), state(target(30, 30, 0)), state(target(10, 0, 0))])
    logits = torch.zeros(3, 10)
    q, g = hungarian(match_cost(logits, boxes, torch.tensor([0, 0]), gt_t))
    assert dict(zip(q.tolist(), g.tolist())) == {2: 0, 0: 1}


def test_hungarian_known_assignment_by_class():
    gt_t = torch.tensor([target(0, 0, 0), target(0, 0, 0)])
    boxes = torch.tensor([state(target(0, 0, 0))] * 2)
    logits = torch.full((2, 10), -5.0)
    logits[0, 8] = 5.0  # query 0 says pedestrian, query 1 car
    logits[1, 0] = 5.0
    q, g = hungarian(match_cost(logits, boxes, torch.tensor([0, 8]), gt_t))
    assert dict(zip(q.tolist(), g.tolist())) == {0: 1, 1: 0}


def test_non_finite_cost_becomes_large_not_an_error():
    c = torch.tensor([[float("nan"), 1.0], [2.0, float("inf")]])
    q, g = hungarian(c)
    assert dict(zip(q.tolist(), g.tolist())) == {0: 1, 1: 0}


def test_focal_cost_arithmetic():
    # p = 0.5: pos = ln2 * 0.25 * 0.25, neg = ln2 * 0.75 * 0.25
    c = focal_cost(torch.zeros(1, 3), torch.tensor([1]))
    assert c.item() == pytest.approx(LN2 * 0.0625 - LN2 * 0.1875, rel=1e-5)


def test_traffic_cone_box_cost_counts_velocity_and_full_size():
    gt = torch.tensor([target(0, 0, 0)])
    pred = torch.tensor([state(target(0, 0, 0, length=4 * math.e, vx=1.0))])
    logits = torch.zeros(1, 10)
    car = match_cost(logits, pred, torch.tensor([0]), gt) - 2 * focal_cost(logits, torch.tensor([0]))
    cone = match_cost(logits, pred, torch.tensor([9]), gt) - 2 * focal_cost(logits, torch.tensor([9]))
    assert car.item() == pytest.approx(0.25 * 0.5 * 1.0, rel=1e-5)  # log l off by 1, weight .5
    assert cone.item() == pytest.approx(0.25 * (1.0 + 1.0), rel=1e-5)  # weight 1 and vx weight 1


def test_sigmoid_and_gaussian_focal_values():
    z = torch.zeros(2)
    t = torch.tensor([1.0, 0.0])
    expected = [0.25 * 0.25 * LN2, 0.75 * 0.25 * LN2]
    np.testing.assert_allclose(L.sigmoid_focal(z, t).numpy(), expected, rtol=1e-6)
    np.testing.assert_allclose(L.gaussian_focal(z, t).numpy(), [0.25 * LN2, 0.25 * LN2], rtol=1e-6)


def test_layer_losses_regression_and_quality_on_a_matched_query():
    gt_t = torch.tensor([target(1, 2, 0)])
    pred = torch.tensor([[state(target(1.5, 2, 0)), state(target(20, 20, 0))]])
    logits = torch.full((1, 2, 10), -5.0)
    logits[0, 0, 0] = 0.0  # p = 0.5 > 0.05: regression counts
    quality = torch.zeros(1, 2, 2)
    gts = [{"labels": torch.tensor([0]), "targets": gt_t}]
    m = match_layer(logits, pred, [g["labels"] for g in gts], [g["targets"] for g in gts])
    assert m[0][0].tolist() == [0]
    out, pos = L.layer_losses({"cls": logits, "box": pred, "quality": quality}, gts, m, L.LossWeights(), 10)
    assert out["box"].item() == pytest.approx(0.25 * 2 * 0.5, rel=1e-5)
    cns_t = math.exp(-0.5)
    bce = -(cns_t * math.log(0.5) + (1 - cns_t) * math.log(0.5))
    assert out["cns"].item() == pytest.approx(bce, rel=1e-5)
    assert out["yns"].item() == pytest.approx(0.25 * LN2, rel=1e-5)
    # below the 0.05 threshold the query gets no regression
    logits[0, 0, 0] = -5.0
    out, pos = L.layer_losses({"cls": logits, "box": pred, "quality": quality}, gts, m, L.LossWeights(), 10)
    assert out["box"].item() == 0.0 and len(pos[0][0]) == 0


def test_depth_loss_arithmetic_and_pooling():
    target_map = torch.zeros(1, 1, 4, 4)
    target_map[0, 0, 0, 0] = 10.0
    target_map[0, 0, 0, 1] = 70.0  # clipped to 60
    d0 = torch.full((1, 1, 4, 4), 20.0)
    d1 = torch.full((1, 1, 2, 2), 20.0)  # pooled target: min over the 2x2 block = 10
    loss = L.depth_loss([d0, d1], target_map, L.LossWeights())
    # level 0: mean(|20-10|, |20-60|) = 25; level 1: |20-10| = 10; mean 17.5, x0.2
    assert loss.item() == pytest.approx(0.2 * 17.5)


def test_voxel_loss_prefers_the_gaussians_that_fill_the_gt():
    from guide_bench.model.splat_torch import crop_around, crop_targets

    size = (12, 12, 6)
    centre = np.array([0.2, 0.2, 1.0])
    origin = crop_around(centre[None], GRID, size)
    ny, nz = GRID.shape[1], GRID.shape[2]
    c = np.floor((centre - np.asarray(GRID.range_min)) / 0.4).astype(int)
    vox = np.array(sorted((x * ny + y) * nz + z for x in range(c[0] - 2, c[0] + 3)
                          for y in range(c[1] - 1, c[1] + 2) for z in range(c[2] - 1, c[2] + 2)))
    gt = {"labels": torch.tensor([0]), "targets": torch.tensor([target(*centre)]),
          "vox_origin": torch.as_tensor(origin),
          "vox_target": torch.as_tensor(crop_targets([vox], origin, size, GRID)),
          "vox_mask": torch.ones(1, *size, dtype=torch.bool)}

    def loss_of(scale, shift):
        box = torch.tensor([[state(target(*(centre + shift)))]])
        layer = {"box": box, "gs_mean": box[:, :, None, :3].clone(),
                 "gs_scale": torch.tensor([[[[scale * 0.8, scale * 0.5, scale * 0.5]]]]),
                 "gs_quat": torch.tensor([[[[1.0, 0, 0, 0]]]])}
        return L.voxel_loss(layer, [gt], [(np.array([0]), np.array([0]))], load_protocol(),
                            L.LossWeights()).item()

    good = loss_of(1.0, 0.0)
    assert loss_of(1.0, 3.0) == pytest.approx(good, rel=1e-6)  # re-based on the GT centre
    assert loss_of(0.2, 0.0) > good and loss_of(4.0, 0.0) > good
