"""SubM sparse conv (k = 5) against dense conv3d, and the released spatial_shape = max quirk."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional

from guide_bench.model.sparse_conv import SparseConv3D, SubMConv3d, voxel_indices  # noqa: E402


def _sites(n, size, seed):
    g = torch.Generator().manual_seed(seed)
    lin = torch.randperm(size ** 3, generator=g)[:n]
    return torch.stack([lin // size ** 2, (lin // size) % size, lin % size], dim=1)


def _dense(conv, feat, idx, shape, drop_max_planes=False):
    """Dense conv3d (padding k//2) of the features scattered into a grid, read back at the sites."""
    C = feat.shape[1]
    grid = torch.zeros(1, C, *shape, dtype=feat.dtype)
    x = feat.clone()
    if drop_max_planes:                       # inputs on a max plane never reach any output
        mx = idx.max(dim=0).values
        x[(idx == mx).any(dim=1)] = 0
    grid[0, :, idx[:, 0], idx[:, 1], idx[:, 2]] = x.t()
    w = conv.weight.permute(0, 4, 1, 2, 3)    # KRSC -> Conv3d layout
    out = F.conv3d(grid, w, padding=conv.kernel // 2)
    return out[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].t()


@pytest.mark.parametrize("seed", [0, 1])
def test_subm_equals_dense_conv3d_on_unique_sites(seed):
    torch.manual_seed(seed)
    conv = SubMConv3d(6, 5, kernel=5)
    idx = _sites(60, 7, seed)
    feat = torch.randn(60, 6, dtype=torch.float64)
    conv = conv.double()
    got = conv(feat[None], idx[None], max_quirk=False)[0]
    want = _dense(conv, feat, idx, (7, 7, 7))
    assert torch.allclose(got, want, atol=1e-10)


def test_max_quirk_drops_exactly_the_max_plane_neighbours():
    torch.manual_seed(2)
    conv = SubMConv3d(4, 3, kernel=5).double()
    idx = _sites(80, 6, 3)
    feat = torch.randn(80, 4, dtype=torch.float64)
    got = conv(feat[None], idx[None], max_quirk=True)[0]
    want = _dense(conv, feat, idx, (6, 6, 6), drop_max_planes=True)
    assert torch.allclose(got, want, atol=1e-10)
    full = _dense(conv, feat, idx, (6, 6, 6))
    assert not torch.allclose(got, full)      # the quirk changes outputs


def test_duplicate_voxels_use_the_lowest_index_as_input():
    conv = SubMConv3d(2, 2, kernel=5).double()
    idx = torch.tensor([[1, 1, 1], [1, 1, 1], [2, 1, 1], [3, 3, 3]])
    feat = torch.tensor([[1.0, 0], [5.0, 7], [0, 1], [0, 0]], dtype=torch.float64)
    got = conv(feat[None], idx[None], max_quirk=False)[0]
    want = _dense(conv, feat[[0, 2, 3]], idx[[0, 2, 3]], (4, 4, 4))
    assert torch.allclose(got[0], want[0]) and torch.allclose(got[1], want[0])
    assert torch.allclose(got[2], want[1])


def test_voxel_origin_is_per_sample_and_batch_independent():
    torch.manual_seed(4)
    layer = SparseConv3D(8, [-51.2, -51.2, -3, 51.2, 51.2, 7.4], voxel=0.2).double()
    xyz = torch.rand(2, 40, 3, dtype=torch.float64) * 2
    xyz[1] += 10.07                                   # a far, non-aligned second sample
    feat = torch.randn(2, 40, 8, dtype=torch.float64)
    both = layer(feat, xyz)
    one = layer(feat[1:], xyz[1:])
    assert torch.allclose(both[1:], one)
    idx = voxel_indices(xyz[:1], 0.2)
    assert idx.min() == 0 and torch.equal(idx[0, 0], ((xyz[0, 0] - xyz[0].min(0).values) / 0.2).long())


@pytest.mark.parametrize("max_quirk", [True, False])
def test_lookup_table_and_binary_search_give_the_same_pairs(monkeypatch, max_quirk):
    from guide_bench.model import sparse_conv

    g = torch.Generator().manual_seed(4)
    idx = torch.randint(0, 9, (2, 300, 3), generator=g)          # duplicates and two samples
    table = sparse_conv.subm_pairs(idx, 5, max_quirk)
    monkeypatch.setattr(sparse_conv, "_MAX_LOOKUP", 0)
    search = sparse_conv.subm_pairs(idx, 5, max_quirk)
    assert len(table[1]) > 1000
    for a, b in zip(table, search):
        assert torch.equal(a, b)


def test_inference_path_one_offset_at_a_time_equals_the_autograd_path():
    torch.manual_seed(2)
    conv = SubMConv3d(8, 4, kernel=3).double()
    idx = _sites(80, 6, 2)[None]
    feat = torch.randn(1, 80, 8, dtype=torch.float64)
    with_grad = conv(feat, idx)
    with torch.no_grad():
        without = conv(feat, idx)
    assert with_grad.requires_grad and not without.requires_grad
    assert torch.equal(with_grad.detach(), without) and without.abs().sum() > 0
