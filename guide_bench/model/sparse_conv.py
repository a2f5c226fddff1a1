"""Submanifold sparse 3D convolution (spconv ``SubMConv3d``, k = 5, no bias) in plain torch.

Gaussian centres are voxelised at ``voxel`` m relative to their sample's minimum; every input
site is an output site. Pairs (output site, input neighbour) come from linearised voxel keys,
one sort and a ``searchsorted`` per kernel offset; each offset is one GEMM summed with
``index_add_``. Weight layout is spconv-2 KRSC ``[C_out, k, k, k, C_in]``
(= Conv3d weight ``permute(0, 4, 1, 2, 3)``).

Released quirk kept: ``spatial_shape = max index`` (not max + 1), so neighbours lying on a
maximum plane of the sample are outside the grid and never contribute (``max_quirk``).
Intended behaviour chosen over the released one: the voxel origin is the per-sample minimum,
not the batch minimum, so a sample's output does not depend on the other samples of its batch.
Several Gaussians in one voxel: the one with the lowest index represents the voxel as input.
"""

from __future__ import annotations

import torch
from torch import nn

_MAX_LOOKUP = 1 << 25  # key spaces up to this (128 MB of int32) use a lookup table


def voxel_indices(xyz: torch.Tensor, voxel: float) -> torch.Tensor:
    """[B, M, 3] metres -> [B, M, 3] int64 voxel indices from each sample's minimum."""
    rel = xyz - xyz.amin(dim=1, keepdim=True)
    return (rel / voxel).to(torch.int32).to(torch.int64)  # truncation, as the released cast


def subm_pairs(idx: torch.Tensor, kernel: int, max_quirk: bool = True):
    """All (offset, output row, input row) pairs over the flattened [B*M] sites.

    Returns the kernel offsets [k^3, 3] and, sorted by offset, per pair its offset id, output
    row and input row."""
    B, M, _ = idx.shape
    shape = idx.amax(dim=1)                                        # [B, 3] the quirk's spatial shape
    if not max_quirk:
        shape = shape + 1
    dims = (idx.amax(dim=(0, 1)) + 1).tolist()
    flat = idx.reshape(-1, 3)
    bidx = torch.arange(B, device=idx.device).repeat_interleave(M)
    lim = shape[bidx]                                              # [B*M, 3]

    inside = ((flat >= 0) & (flat < lim)).all(dim=1)
    site_keys = torch.where(inside, _keys(flat, bidx, dims), torch.full_like(bidx, -1))
    order = torch.sort(site_keys, stable=True).indices             # stable: lowest index first
    sorted_keys = site_keys[order]
    first = torch.ones_like(sorted_keys, dtype=torch.bool)
    first[1:] = sorted_keys[1:] != sorted_keys[:-1]
    uniq_keys, uniq_rows = sorted_keys[first], order[first]
    # neighbour keys by offset: keys are linear in the voxel index, so a neighbour's key is the
    # site's plus the offset's; whether it lies inside the sample's grid is a per-axis test
    d = torch.arange(kernel, device=idx.device) - kernel // 2
    offs = torch.cartesian_prod(d, d, d) + kernel // 2                                  # [k^3, 3]
    ok = None
    for a in range(3):
        q = flat[None, :, a] + d[:, None]                                                # [k, BM]
        view = [1, 1, 1, -1]
        view[a] = kernel
        inside_a = ((q >= 0) & (q < lim[None, :, a])).view(view)                        # [k?, k?, k?, BM]
        ok = inside_a if ok is None else ok & inside_a
    ok = ok.reshape(kernel ** 3, -1)                                                     # [k^3, BM]
    delta = ((d[:, None, None] * dims[1] + d[None, :, None]) * dims[2] + d[None, None, :]).reshape(-1)
    k = _keys(flat, bidx, dims)[None] + delta[:, None]                 # valid where ok
    n_keys = B * dims[0] * dims[1] * dims[2]
    if n_keys <= _MAX_LOOKUP:  # a dense key -> site table: one gather instead of a binary search
        lut = torch.full((n_keys,), -1, dtype=torch.int32, device=idx.device)
        lut[uniq_keys[uniq_keys >= 0]] = torch.nonzero(uniq_keys >= 0).reshape(-1).to(torch.int32)
        pos = lut[k.clamp(0, n_keys - 1)]
        hit = ok & (pos >= 0)
    else:
        pos = torch.searchsorted(uniq_keys, k.reshape(-1)).clamp(max=len(uniq_keys) - 1).reshape(k.shape)
        hit = ok & (uniq_keys[pos] == k)
    off_id, out_rows = hit.nonzero(as_tuple=True)      # sorted by offset, then output row
    return offs, off_id, out_rows, uniq_rows[pos[off_id, out_rows]]


def _keys(q, bidx, dims):
    q = q.clamp(min=0)
    return ((bidx * dims[0] + q[..., 0]) * dims[1] + q[..., 1]) * dims[2] + q[..., 2]


class SubMConv3d(nn.Module):
    """The conv itself; ``weight`` is a raw KRSC Parameter as in the checkpoint."""

    def __init__(self, cin, cout, kernel=5):
        super().__init__()
        self.kernel = kernel
        self.weight = nn.Parameter(torch.empty(cout, kernel, kernel, kernel, cin))
        nn.init.kaiming_uniform_(self.weight.view(cout, -1), a=5 ** 0.5)

    def forward(self, feat: torch.Tensor, idx: torch.Tensor, max_quirk: bool = True) -> torch.Tensor:
        """feat [B, M, C_in], idx [B, M, 3] int64 -> [B, M, C_out]."""
        B, M, C = feat.shape
        x = feat.reshape(B * M, C)
        offs, off_id, rows_out, rows_in = subm_pairs(idx, self.kernel, max_quirk)
        counts = torch.bincount(off_id, minlength=len(offs)).tolist()
        # [k^3, C_in, C_out] per offset; unbind keeps one backward op (slicing the weight per
        # offset would build a full-size zero gradient 125 times)
        weights = self.weight.permute(1, 2, 3, 4, 0).reshape(len(offs), C, -1).unbind(0)
        out = x.new_zeros(B * M, self.weight.shape[0])
        if torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad):
            used = [o for o, n in enumerate(counts) if n]
            chunks = x[rows_in].split([counts[o] for o in used])   # split, not slices: one backward op
            if used:
                out.index_add_(0, rows_out, torch.cat([c @ weights[o] for c, o in zip(chunks, used)]))
        else:  # gather, GEMM and scatter one offset at a time: no pairs x C copies in memory
            start = 0
            for o, n in enumerate(counts):
                if n:
                    sl = slice(start, start + n)
                    out.index_add_(0, rows_out[sl], torch.index_select(x, 0, rows_in[sl]) @ weights[o])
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
