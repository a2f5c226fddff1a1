"""The torch splat (training's voxel loss) against the numba splat with return_probs."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from guide_bench.core.protocol import Grid, load_protocol  # noqa: E402
from guide_bench.model.splat_torch import crop_around, crop_targets, splat_probs  # noqa: E402
from guide_bench.splat import splat_instances  # noqa: E402

PROTO = load_protocol()
GRID = PROTO.grid
SMALL = Grid((-4.0, -4.0, -1.0), (4.0, 4.0, 2.2), 0.4, (20, 20, 8))


def random_gaussians(rng, n, k, centres, spread=2.0, scale=(0.1, 0.8)):
    means = centres[:, None, :] + rng.uniform(-spread, spread, (n, k, 3)) * [1, 1, 0.5]
    scales = rng.uniform(*scale, (n, k, 3))
    rots = rng.normal(size=(n, k, 4))
    return means, scales, rots


def numba_dense(idx, probs, grid):
    out = np.zeros(grid.n_voxels)
    out[idx] = probs
    return out.reshape(grid.shape)


def crop_of(dense, origin, size):
    """Dense grid values on a crop (0 outside the grid)."""
    out = np.zeros(size)
    sl_src, sl_dst = [], []
    for a in range(3):
        a0, a1 = max(origin[a], 0), min(origin[a] + size[a], dense.shape[a])
        sl_src.append(slice(a0, a1))
        sl_dst.append(slice(a0 - origin[a], a1 - origin[a]))
    out[tuple(sl_dst)] = dense[tuple(sl_src)]
    return out


@pytest.mark.parametrize("voxel", [0.4, 0.2])
def test_exact_equals_numba_on_whole_small_grid(voxel):
    grid = SMALL.scaled(voxel)
    rng = np.random.default_rng(3)
    means, scales, rots = random_gaussians(rng, 4, 6, np.zeros((4, 3)) + [0, 0, 0.6], spread=2.5)
    valid = np.ones((4, 6), dtype=bool)
    valid[1, 4:] = False  # K varies per instance: the support cut uses the valid count
    means[1, 4:] = np.nan
    idx, probs = splat_instances(means, scales, rots, grid, threshold=1e-300, return_probs=True,
                                 valid=valid, protocol=PROTO)
    t = [torch.tensor(x, dtype=torch.float64) for x in (means, scales, rots)]
    p, inside = splat_probs(*t, grid, np.zeros((4, 3), dtype=np.int64), grid.shape, valid=valid,
                            protocol=PROTO)
    assert inside.all()
    for i in range(4):
        ref = numba_dense(idx[i], probs[i], grid)
        np.testing.assert_allclose(p[i].numpy(), ref, atol=1e-9, rtol=1e-9)
    assert (p.numpy() > 0.5).any()  # the case is not vacuous


def test_exact_equals_numba_on_crops_sticking_out_of_the_grid():
    rng = np.random.default_rng(5)
    centres = np.array([[0.0, 0.0, 1.5], [39.0, -39.5, 0.5], [-20.0, 10.0, 4.8]])
    means, scales, rots = random_gaussians(rng, 3, 8, centres, spread=1.5)
    idx, probs = splat_instances(means, scales, rots, GRID, threshold=1e-300, return_probs=True,
                                 protocol=PROTO)
    size = (24, 24, 12)
    origin = crop_around(centres, GRID, size)
    t = [torch.tensor(x, dtype=torch.float64) for x in (means, scales, rots)]
    p, inside = splat_probs(*t, GRID, origin, size, protocol=PROTO)
    assert not inside[1].all() and not inside[2].all() and inside[0].all()
    for i in range(3):
        ref = crop_of(numba_dense(idx[i], probs[i], GRID), origin[i], size)
        np.testing.assert_allclose(p[i].numpy(), ref, atol=1e-9)
    assert (p[0].numpy() > 0.5).any()


def test_guide_cuda_equals_numba_inside_the_footprint():
    rng = np.random.default_rng(7)
    boxes = np.array([[1.3, -2.1, 0.7, 4.5, 1.9, 1.6, 0.4],     # car
                      [-10.2, 5.5, 1.2, 10.0, 2.9, 3.2, -1.2],  # bus: fill box
                      [38.9, 0.3, 0.2, 0.8, 0.7, 1.8, 2.0]])    # pedestrian at the grid border
    labels = np.array([0, 3, 8])
    means, scales, rots = random_gaussians(rng, 3, 8, boxes[:, :3], spread=1.8, scale=(0.1, 1.0))
    idx, probs = splat_instances(means, scales, rots, GRID, threshold=1e-300, return_probs=True,
                                 convention="guide-cuda", labels=labels, boxes=boxes, protocol=PROTO)
    size = (50, 50, 20)
    origin = crop_around(boxes[:, :3], GRID, size)
    t = [torch.tensor(x, dtype=torch.float64) for x in (means, scales, rots)]
    p, inside = splat_probs(*t, GRID, origin, size, convention="guide-cuda", labels=labels, boxes=boxes,
                            protocol=PROTO)
    for i in range(3):
        ref = crop_of(numba_dense(idx[i], probs[i], GRID), origin[i], size)
        # numba returns every footprint voxel at this threshold: the same set as `inside`
        got_inside = inside[i].numpy()
        members = crop_of(numba_dense(idx[i], np.ones(len(idx[i])), GRID), origin[i], size) > 0
        assert (got_inside == members).all()
        # numba evaluates p in float64 from float32 points and local means: same here
        np.testing.assert_allclose(p[i].numpy(), ref, atol=1e-6)
    assert (p[1].numpy() == 1.0).sum() > 0  # the bus's fill box
    assert 0 < (p[0].numpy() > 0.3).sum() < inside[0].sum()


def test_gradients_flow_to_means_scales_and_rotations():
    rng = np.random.default_rng(0)
    means, scales, rots = random_gaussians(rng, 2, 4, np.array([[0.0, 0, 1], [5, 5, 1]]), spread=1.0)
    t = [torch.tensor(x, dtype=torch.float32, requires_grad=True) for x in (means, scales, rots)]
    p, _ = splat_probs(*t, GRID, crop_around(means[:, 0], GRID, (16, 16, 8)), (16, 16, 8), protocol=PROTO)
    p.sum().backward()
    for x in t:
        assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_crop_targets_places_voxels():
    ny, nz = GRID.shape[1], GRID.shape[2]
    vox = [np.array([(10 * ny + 20) * nz + 3, (11 * ny + 20) * nz + 3]), np.array([], dtype=np.int64)]
    origin = np.array([[9, 19, 0], [0, 0, 0]])
    t = crop_targets(vox, origin, (4, 4, 4), GRID)
    assert t[0, 1, 1, 3] and t[0, 2, 1, 3] and t[0].sum() == 2 and t[1].sum() == 0
