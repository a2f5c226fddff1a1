"""Row-wise layers over the 28,800 Gaussian tokens in cache-sized blocks at inference."""

from __future__ import annotations

import torch

# rows per block: a block's widest intermediate (2048 x 1024 floats, 8 MB, the FFN's hidden layer)
# stays in the L3 cache, so the bias copies, ReLUs and norms between the GEMMs do not go to memory
BLOCK_ROWS = 2048


def rowwise(fn, x: torch.Tensor) -> torch.Tensor:
    """``fn(x)`` for an ``fn`` that maps each row (last dimension) on its own: in blocks of
    BLOCK_ROWS rows when no gradient is recorded, in one call otherwise (training keeps its
    autograd graph as it is). The result is the same up to float rounding (GEMM blocking)."""
    flat = x.reshape(-1, x.shape[-1])
    if torch.is_grad_enabled() or flat.shape[0] <= BLOCK_ROWS:
        return fn(x)
    first = fn(flat[:BLOCK_ROWS])
    out = first.new_empty(flat.shape[0], first.shape[-1])
    out[:BLOCK_ROWS] = first
    for s in range(BLOCK_ROWS, flat.shape[0], BLOCK_ROWS):
        out[s:s + BLOCK_ROWS] = fn(flat[s:s + BLOCK_ROWS])
    return out.view(*x.shape[:-1], out.shape[-1])
