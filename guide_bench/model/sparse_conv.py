"""Submanifold sparse 3D convolution (spconv ``SubMConv3d``, k = 5, no bias) in plain torch.

Gaussian centres are voxelised at ``voxel`` m relative to their sample's minimum; every input
site is an output site. Weight layout is spconv-2 KRSC ``[C_out, k, k, k, C_in]``
(= Conv3d weight ``permute(0, 4, 1, 2, 3)``); offset ``f`` is the row-major index of the tap
``r`` in ``k x k x k``, and a pair (input i, output o) at ``f`` means ``c_o = c_i + k//2 - r``.

The pairs are those of spconv's native SubM index generation (used for kernel volumes > 32,
so for 5^3), on the released ``spatial_shape S = max index`` (not max + 1):

- every site is inserted into a hash under its linear key ``((c0 S1 + c1) S2 + c2)`` without a
  bounds check, so a site on a max plane (``c_a = S_a``) sits under the key of another voxel
  (an aliased key); of several sites with one key the first inserted (lowest row) keeps it;
- every site gets its own centre tap (``f = kv // 2``), duplicates and out-of-shape sites too;
- for each offset ``f < kv // 2`` every site i looks up its neighbour ``c_i + k//2 - r_f``
  only if that coordinate lies inside ``[0, S)``; when the key is found (row j) the pair is
  emitted both ways: (i -> j) at ``f`` and (j -> i) at ``kv - 1 - f``.

So a site looks up only its lexicographically greater neighbours; a max-plane site still
pairs with the in-shape neighbours it looks up itself, but nobody finds it under its own
coordinate (and a site looking up the aliased voxel finds it there); a duplicate that lost the
hash gets only the pairs it looked up. Pairs come from linearised keys (a dense key table, or a
sort and ``searchsorted`` for huge key spaces); each offset is one GEMM summed with
``index_add_``.

Intended behaviour chosen over the released one: the voxel origin and ``S`` are per sample
(each sample is an spconv call at batch 1), not the batch minimum and maximum, so a sample's
output does not depend on the other samples of its batch.
"""

from __future__ import annotations

import torch
from torch import nn

from guide_bench.core.errors import UserError

_MAX_LOOKUP = 1 << 25  # key spaces up to this (128 MB of int32) use a lookup table


def voxel_indices(xyz: torch.Tensor, voxel: float) -> torch.Tensor:
    """[B, M, 3] metres -> [B, M, 3] int64 voxel indices from each sample's minimum."""
    rel = xyz - xyz.amin(dim=1, keepdim=True)
    return (rel / voxel).to(torch.int32).to(torch.int64)  # truncation, as the released cast


def spatial_shape(idx: torch.Tensor) -> torch.Tensor:
    """The released spatial shape of each sample: its max index per axis (not + 1), [B, 3]."""
    return idx.amax(dim=1)


def _check(idx, kernel, shape):
    if idx.dim() != 3 or idx.shape[-1] != 3 or idx.dtype not in (torch.int32, torch.int64):
        raise UserError(f"SubM: voxel indices must be an integer [B, M, 3] tensor, got {tuple(idx.shape)} "
                         f"{idx.dtype}")
    if kernel % 2 != 1:
        raise UserError(f"SubM: the kernel size must be odd, got {kernel}")
    if idx.numel() and int(idx.min()) < 0:
        raise UserError("SubM: voxel indices must be >= 0 (voxelise relative to the minimum)")
    shape = spatial_shape(idx) if shape is None else torch.as_tensor(shape, device=idx.device)
    return idx.long(), shape.long().expand(idx.shape[0], 3)


def _half_pairs(idx: torch.Tensor, kernel: int, shape=None):
    """spconv's lookups for the offsets ``f < kv // 2`` over the flattened [B*M] sites.

    Returns per offset its count [kv // 2] and, sorted by offset then by the looking-up row,
    the looking-up row i and the found row j (pair i -> j at f, j -> i at kv - 1 - f)."""
    idx, shape = _check(idx, kernel, shape)
    B, M, _ = idx.shape
    half = kernel ** 3 // 2
    flat = idx.reshape(-1, 3)
    empty = flat.new_zeros(0)
    if flat.shape[0] == 0:
        return flat.new_zeros(half), empty, empty
    bidx = torch.arange(B, device=idx.device).repeat_interleave(M)
    S = shape[bidx]                                                    # [BM, 3]
    local = (flat[:, 0] * S[:, 1] + flat[:, 1]) * S[:, 2] + flat[:, 2]  # no bounds check: aliases
    # one key range per sample, holding its sites' keys and every in-shape key it looks up
    span = max(int(local.max()) + 1, int(shape.prod(dim=1).max()))
    keys = bidx * span + local
    # tap r_f looks up c + k//2 - r_f; for f < kv // 2 that is a lexicographically greater voxel
    d = kernel // 2 - torch.arange(kernel, device=idx.device)
    ok = None
    for a in range(3):
        q = flat[None, :, a] + d[:, None]                                            # [k, BM]
        view = [1, 1, 1, -1]
        view[a] = kernel
        inside_a = ((q >= 0) & (q < S[None, :, a])).view(view)
        ok = inside_a if ok is None else ok & inside_a
    ok = ok.reshape(kernel ** 3, -1)[:half]                                          # [half, BM]
    # an in-shape neighbour's key is linear in the offset: key(c + d) = key(c) + (d0 S1 + d1) S2 + d2
    dd = torch.cartesian_prod(d, d, d)[:half]                                        # [half, 3]
    dkey = (dd[:, None, 0] * S[None, :, 1] + dd[:, None, 1]) * S[None, :, 2] + dd[:, None, 2]
    qkeys = keys[None] + dkey                                                        # valid where ok
    rows = torch.arange(flat.shape[0], device=idx.device)
    n_keys = B * span
    if n_keys <= _MAX_LOOKUP:  # a dense key -> row table: one gather instead of a binary search
        lut = torch.full((n_keys,), flat.shape[0], dtype=torch.int32, device=idx.device)
        lut.scatter_reduce_(0, keys, rows.to(torch.int32), reduce="amin")  # first inserted wins
        pos = lut[qkeys.clamp(0, n_keys - 1)]
        hit = ok & (pos < flat.shape[0])
    else:
        order = torch.sort(keys, stable=True).indices                      # stable: lowest row first
        sorted_keys = keys[order]
        first = torch.ones_like(sorted_keys, dtype=torch.bool)
        first[1:] = sorted_keys[1:] != sorted_keys[:-1]
        uniq_keys, uniq_rows = sorted_keys[first], order[first]
        at = torch.searchsorted(uniq_keys, qkeys.reshape(-1)).clamp(max=len(uniq_keys) - 1)
        at = at.reshape(qkeys.shape)
        hit = ok & (uniq_keys[at] == qkeys)
        pos = uniq_rows[at]
    off_id, i = hit.nonzero(as_tuple=True)                             # sorted by offset, then row
    return torch.bincount(off_id, minlength=half), i, pos[off_id, i].long()


def subm_pairs(idx: torch.Tensor, kernel: int, shape=None):
    """Every (offset, input row, output row) of spconv's SubM over the flattened [B*M] sites:
    the centre taps, then each looked-up pair both ways. ``shape``: [3] or [B, 3] spatial shape
    (default: the released max index per sample). Sorted by offset, then input row."""
    counts, i, j = _half_pairs(idx, kernel, shape)
    n = idx.shape[0] * idx.shape[1]
    half = kernel ** 3 // 2
    f = torch.repeat_interleave(torch.arange(half, device=idx.device), counts)
    rows = torch.arange(n, device=idx.device)
    off = torch.cat([f, torch.full((n,), half, device=idx.device, dtype=torch.int64), 2 * half - f])
    rin, rout = torch.cat([i, rows, j]), torch.cat([j, rows, i])
    order = torch.argsort((off * n + rin) * n + rout)
    return off[order], rin[order], rout[order]


class SubMConv3d(nn.Module):
    """The conv itself; ``weight`` is a raw KRSC Parameter as in the checkpoint."""

    def __init__(self, cin, cout, kernel=5):
        super().__init__()
        self.kernel = kernel
        self.weight = nn.Parameter(torch.empty(cout, kernel, kernel, kernel, cin))
        nn.init.kaiming_uniform_(self.weight.view(cout, -1), a=5 ** 0.5)

    def forward(self, feat: torch.Tensor, idx: torch.Tensor, shape=None) -> torch.Tensor:
        """feat [B, M, C_in], idx [B, M, 3] int64 -> [B, M, C_out]; ``shape`` as in subm_pairs."""
        B, M, C = feat.shape
        x = feat.reshape(B * M, C)
        counts, rows_i, rows_j = _half_pairs(idx, self.kernel, shape)
        kv = self.kernel ** 3
        # [kv, C_in, C_out] per offset; unbind keeps one backward op (slicing the weight per
        # offset would build a full-size zero gradient 125 times)
        weights = self.weight.permute(1, 2, 3, 4, 0).reshape(kv, C, -1).unbind(0)
        out = x @ weights[kv // 2]                           # every site is its own centre tap
        counts = counts.tolist()
        used = [f for f, n in enumerate(counts) if n]
        if not used:
            return out.reshape(B, M, -1)
        if torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad):
            # pair i -> j at f and j -> i at kv - 1 - f: one gather, one scatter for both halves
            sizes = [counts[f] for f in used] * 2
            chunks = x[torch.cat([rows_i, rows_j])].split(sizes)   # split, not slices: one backward op
            ws = [weights[f] for f in used] + [weights[kv - 1 - f] for f in used]
            prods = torch.cat([c @ w for c, w in zip(chunks, ws)])
            out = out.index_add(0, torch.cat([rows_j, rows_i]), prods)
        else:  # gather, GEMM and scatter one offset at a time: no pairs x C copies in memory
            start = 0
            for f, n in enumerate(counts):
                if n:
                    i, j = rows_i[start:start + n], rows_j[start:start + n]
                    out.index_add_(0, j, torch.index_select(x, 0, i) @ weights[f])
                    out.index_add_(0, i, torch.index_select(x, 0, j) @ weights[kv - 1 - f])
                    start += n
        return out.reshape(B, M, -1)


class SparseConv3D(nn.Module):
    """The released layer: buffers ``pc_range`` and ``grid_size`` (the voxel size) + ``layer``."""

    def __init__(self, dims, pc_range, voxel=0.2, kernel=5):
        super().__init__()
        self.layer = SubMConv3d(dims, dims, kernel)
        self.register_buffer("pc_range", torch.tensor(pc_range, dtype=torch.float32))
        self.register_buffer("grid_size", torch.tensor([voxel] * 3, dtype=torch.float32))

    def forward(self, feat: torch.Tensor, gs_state: torch.Tensor) -> torch.Tensor:
        """feat [B, M, C], gs_state [B, M, >=3] with world xyz first."""
        xyz = gs_state[..., :3].detach()
        return self.layer(feat, voxel_indices(xyz, float(self.grid_size[0])))
