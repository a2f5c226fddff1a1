"""SubM sparse conv (spconv's native SubM pair rule on the released spatial_shape = max index).

The rule, restated from spconv's index generation (hash of every site under its linear key, no
bounds check, first inserted wins; a centre tap for every site; for each offset f < kv // 2 a
site looks up ``c + k//2 - r_f`` when that lies in ``[0, S)`` and a found pair is emitted as
(i -> j, f) and (j -> i, kv - 1 - f)), is checked on hand-built sites with the expected pairs
written out, on random clouds against a literal loop, and against dense conv3d where the rule
is an ordinary convolution (unique, in-shape coordinates)."""

from __future__ import annotations

import itertools

import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional

from guide_bench.model import sparse_conv  # noqa: E402
from guide_bench.model.sparse_conv import SparseConv3D, SubMConv3d, subm_pairs, voxel_indices  # noqa: E402


def _sites(n, size, seed):
    g = torch.Generator().manual_seed(seed)
    lin = torch.randperm(size ** 3, generator=g)[:n]
    return torch.stack([lin // size ** 2, (lin // size) % size, lin % size], dim=1)


def _dense(conv, feat, idx, shape):
    """Dense conv3d (padding k//2) of the features scattered into a grid, read back at the sites."""
    C = feat.shape[1]
    grid = torch.zeros(1, C, *shape, dtype=feat.dtype)
    grid[0, :, idx[:, 0], idx[:, 1], idx[:, 2]] = feat.t()
    w = conv.weight.permute(0, 4, 1, 2, 3)    # KRSC -> Conv3d layout
    out = F.conv3d(grid, w, padding=conv.kernel // 2)
    return out[0, :, idx[:, 0], idx[:, 1], idx[:, 2]].t()


def _literal_pairs(idx, kernel, shape=None):
    """spconv's SubM pairs written as its loops, one sample at a time (batch 1 each)."""
    kv, pad = kernel ** 3, kernel // 2
    pairs = []
    B, M, _ = idx.shape
    for b in range(B):
        sites = [tuple(int(v) for v in c) for c in idx[b]]
        S = [max(c[a] for c in sites) for a in range(3)] if shape is None else [int(v) for v in shape]
        table = {}
        for i, c in enumerate(sites):                        # hash insert: the first one keeps a key
            table.setdefault((c[0] * S[1] + c[1]) * S[2] + c[2], i)
        for i in range(M):
            pairs.append((kv // 2, b * M + i, b * M + i))    # the centre tap
        for f, r in enumerate(itertools.product(range(kernel), repeat=3)):
            if f >= kv // 2:
                break
            for i, c in enumerate(sites):
                q = [c[a] + pad - r[a] for a in range(3)]
                if all(0 <= q[a] < S[a] for a in range(3)):
                    j = table.get((q[0] * S[1] + q[1]) * S[2] + q[2])
                    if j is not None:
                        pairs.append((f, b * M + i, b * M + j))
                        pairs.append((kv - 1 - f, b * M + j, b * M + i))
    return sorted(pairs)


def _pairs(idx, kernel, shape=None):
    off, rin, rout = subm_pairs(idx, kernel, shape)
    return list(zip(off.tolist(), rin.tolist(), rout.tolist()))


def _centre(n, kv=27):
    return [(kv // 2, i, i) for i in range(n)]


# ------------------------------------------------------------------ hand-built sites, k = 3
# offset f = 9 r0 + 3 r1 + r2; a pair (f, i, o) means c_o = c_i + 1 - r_f


def test_a_max_plane_site_pairs_only_through_its_own_lookups():
    # S = max = (2, 2, 2). m = (1, 0, 2) lies on the z max plane, t = (2, 2, 0) on the x and y ones.
    # m looks up (1, 1, 1) = s (delta (0, 1, -1), r = (1, 0, 2), f = 11): s -> m at 15, m -> s at 11.
    # s would reach t by delta (1, 1, -1) but (2, 2, 0) is outside [0, S): no pair, although the
    # dense conv pairs them; t's own lookups all need x = 1 (delta x -1: not looked up).
    idx = torch.tensor([[[1, 1, 1], [1, 0, 2], [2, 2, 0]]])
    want = sorted(_centre(3) + [(11, 1, 0), (15, 0, 1)])
    assert _pairs(idx, 3) == want == _literal_pairs(idx, 3)


def test_an_aliased_key_takes_the_place_of_the_real_voxel():
    # S = (2, 2, 2). p = (0, 0, 2) is hashed under (0 * 2 + 0) * 2 + 2 = 2, the key of (0, 1, 0),
    # before the real site r = (0, 1, 0) (row 2): p keeps key 2. a = (0, 0, 1) looks up (0, 1, 0)
    # (delta (0, 1, -1), f = 11) and finds p: a -> p at 11, p -> a at 15; r, a's true neighbour,
    # gets nothing. m = (2, 2, 0) (key 12, beyond every in-shape key) pairs with nobody.
    idx = torch.tensor([[[0, 0, 2], [0, 0, 1], [0, 1, 0], [2, 2, 0]]])
    want = sorted(_centre(4) + [(11, 1, 0), (15, 0, 1)])
    assert _pairs(idx, 3) == want == _literal_pairs(idx, 3)


def test_a_duplicate_that_lost_the_hash_keeps_only_its_own_lookups():
    # shape (2, 2, 2) given, every site inside. u = v = (0, 0, 1) (rows 1, 2: u keeps the key).
    # w = (0, 0, 0) looks up (0, 0, 1) (f = 12) -> u only, and (0, 1, 1) (f = 9) -> x;
    # u and v both look up (0, 1, 1) (delta (0, 1, 0), f = 10) -> x; x finds nothing.
    # So x receives w, u and v; v receives x but not w; w receives u and x.
    idx = torch.tensor([[[0, 0, 0], [0, 0, 1], [0, 0, 1], [0, 1, 1]]])
    want = sorted(_centre(4) + [(12, 0, 1), (14, 1, 0), (9, 0, 3), (17, 3, 0),
                                (10, 1, 3), (16, 3, 1), (10, 2, 3), (16, 3, 2)])
    assert _pairs(idx, 3, (2, 2, 2)) == want == _literal_pairs(idx, 3, (2, 2, 2))


def test_a_flat_sample_has_only_centre_taps():
    idx = torch.tensor([[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]])   # S_z = 0: nothing inside
    assert _pairs(idx, 3) == _centre(4)


def test_hand_built_pairs_drive_the_convolution():
    # the aliased case through the conv: pair (11, a, p) adds W_11 x_a to p, (15, p, a) W_15 x_p to a
    torch.manual_seed(0)
    conv = SubMConv3d(3, 2, kernel=3).double()
    idx = torch.tensor([[[0, 0, 2], [0, 0, 1], [0, 1, 0], [2, 2, 0]]])
    x = torch.randn(4, 3, dtype=torch.float64)
    W = conv.weight.permute(1, 2, 3, 4, 0).reshape(27, 3, 2)
    got = conv(x[None], idx)[0]
    assert torch.allclose(got[0], x[0] @ W[13] + x[1] @ W[11])
    assert torch.allclose(got[1], x[1] @ W[13] + x[0] @ W[15])
    assert torch.allclose(got[2:], x[2:] @ W[13])


# ------------------------------------------------------------------ random clouds


@pytest.mark.parametrize("kernel,size,seed", [(3, 4, 0), (5, 5, 1), (5, 7, 2), (3, 3, 3)])
def test_pairs_equal_the_literal_rule_on_random_clouds(kernel, size, seed):
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, size, (2, 70, 3), generator=g)        # duplicates, max planes, 2 samples
    idx[1, :, 2] //= 2                                            # another shape in sample 1
    assert _pairs(idx, kernel) == _literal_pairs(idx, kernel)


def test_conv_equals_a_loop_over_the_literal_pairs():
    torch.manual_seed(5)
    g = torch.Generator().manual_seed(5)
    conv = SubMConv3d(4, 3, kernel=5).double()
    idx = torch.randint(0, 6, (2, 50, 3), generator=g)
    x = torch.randn(2, 50, 4, dtype=torch.float64)
    W = conv.weight.permute(1, 2, 3, 4, 0).reshape(125, 4, 3)
    want = torch.zeros(100, 3, dtype=torch.float64)
    flat = x.reshape(100, 4)
    for f, i, o in _literal_pairs(idx, 5):
        want[o] += flat[i] @ W[f]
    with torch.no_grad():
        fast = conv(x, idx).reshape(100, 3)
    grad_path = conv(x.requires_grad_(), idx).reshape(100, 3)
    assert torch.allclose(fast, want, atol=1e-12) and torch.allclose(grad_path, want, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_subm_equals_dense_conv3d_on_unique_in_shape_sites(seed):
    torch.manual_seed(seed)
    conv = SubMConv3d(6, 5, kernel=5).double()
    idx = _sites(60, 7, seed)
    feat = torch.randn(60, 6, dtype=torch.float64)
    got = conv(feat[None], idx[None], shape=(7, 7, 7))[0]
    assert torch.allclose(got, _dense(conv, feat, idx, (7, 7, 7)), atol=1e-10)
    released = conv(feat[None], idx[None])[0]                    # S = max index: the max planes differ
    assert not torch.allclose(released, got)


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


def test_lookup_table_and_binary_search_give_the_same_pairs(monkeypatch):
    g = torch.Generator().manual_seed(4)
    idx = torch.randint(0, 9, (2, 300, 3), generator=g)          # duplicates and two samples
    table = subm_pairs(idx, 5)
    monkeypatch.setattr(sparse_conv, "_MAX_LOOKUP", 0)
    search = subm_pairs(idx, 5)
    assert len(table[0]) > 1000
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
    assert torch.allclose(with_grad.detach(), without, atol=1e-13) and without.abs().sum() > 0


def test_bad_indices_are_refused():
    conv = SubMConv3d(2, 2, kernel=3)
    with pytest.raises(ValueError, match="integer"):
        conv(torch.zeros(1, 2, 2), torch.zeros(1, 2, 3))
    with pytest.raises(ValueError, match=">= 0"):
        conv(torch.zeros(1, 2, 2), torch.tensor([[[0, 0, 0], [-1, 0, 0]]]))
