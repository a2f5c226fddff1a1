"""Range bins shared by every metric that reports numbers per bin: the analysis' property
breakdowns, and the distance rings of the Occ3D semantic metrics and of RayIoU (so one voxel
is in the same ring for both)."""

from __future__ import annotations

import numpy as np


def bin_labels(edges, unit: str = "") -> list[str]:
    """'0-10', '10-20', ..., '>=40' style labels of edges e0 < ... < en (last bin open)."""
    e = [f"{x:g}" for x in edges]
    return [f"{a}-{b}{unit}" for a, b in zip(e, e[1:])] + [f">={e[-1]}{unit}"]


def assign_bins(values: np.ndarray, edges) -> np.ndarray:
    """Bin index of each value: [e_i, e_i+1), last bin [e_n, inf); -1 below e0 or NaN."""
    v = np.asarray(values, float)
    out = np.searchsorted(np.asarray(edges, float), v, side="right") - 1
    out[np.isnan(v)] = -1
    return out.astype(np.int64)


def bin_ranges(edges) -> list[tuple[float, float | None]]:
    """[lo, hi) per bin in the edges' unit; the last bin has no upper edge (None)."""
    e = [float(x) for x in edges]
    return [(lo, hi) for lo, hi in zip(e, e[1:] + [None])]


def bev_distance(shape, range_min, voxel_size: float, at_centre: bool = True) -> np.ndarray:
    """(X, Y) float64: each BEV column's distance from the ego, at its centre or at its lower
    x, y corner ``lo + i * voxel``."""
    half = 0.5 if at_centre else 0.0
    x = range_min[0] + (np.arange(shape[0]) + half) * voxel_size
    y = range_min[1] + (np.arange(shape[1]) + half) * voxel_size
    return np.hypot(x[:, None], y[None, :])
