"""Decoupled multi-head attention (Sparse4D v3): query/key carry ``cat(feature, embedding)``.

The wrapper holds ``nn.MultiheadAttention`` as ``.attn`` (its parameter names are the
checkpoint's) and adds the residual with dropout; ``fc_before`` (value 256 -> 512) and
``fc_after`` (512 -> 256) are shared by every attention layer and live on the head.
"""

from __future__ import annotations

from torch import nn

from guide_bench.model.rowwise import rowwise


class DecoupledAttention(nn.Module):
    def __init__(self, dims, num_heads, dropout=0.1):
        super().__init__()
        self.attn = nn.MultiheadAttention(dims, num_heads, dropout=dropout, batch_first=True)
        self.dropout = nn.Dropout(dropout)

    def forward(self, query, key=None, value=None, key_padding_mask=None):
        """Without key: self-attention; without value: the value is the key (the 2C-d query)."""
        key = query if key is None else key
        value = key if value is None else value
        out = self.attn(query, key, value, key_padding_mask=key_padding_mask, need_weights=False)[0]
        return query + self.dropout(out)


class AsymmetricFFN(nn.Module):
    """Pre-LN FFN 2C -> 4C -> C with a linear identity branch 2C -> C (released names)."""

    def __init__(self, in_dims, dims, hidden, dropout=0.1):
        super().__init__()
        self.pre_norm = nn.LayerNorm(in_dims)
        self.layers = nn.Sequential(
            nn.Sequential(nn.Linear(in_dims, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout)),
            nn.Linear(hidden, dims), nn.Dropout(dropout))
        self.identity_fc = nn.Linear(in_dims, dims)

    def forward(self, x):
        return rowwise(self._rows, x)

    def _rows(self, x):
        x = self.pre_norm(x)
        return self.identity_fc(x) + self.layers(x)
