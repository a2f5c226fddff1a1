"""Confidence intervals by resampling scenes (samples of a scene are correlated, so scenes are the unit).

A replicate draws scenes with replacement; a scene drawn k times contributes its predictions
and GTs k times: the replicate is the run's statistics with every sample weighted by its
scene's count (``OccupancyStats.reweighted``), scored by the same :func:`metrics.occupancy.compute`
as the run itself (the pooled order of the full run with every prediction repeated by its
weight, copies adjacent, is the pooled list of the resampled split). Numbers are the headline
numbers of metrics_summary.json, keyed by their dotted path there (metrics.schema, e.g.
``occupancy.mAP_occ.10``).
"""

from __future__ import annotations

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.interrupt import Progress
from metrics.data_classes import OccupancyStats
from metrics.occupancy import compute
from metrics.schema import headline_values


class _Prepared:
    """The run's statistics and its scenes; :meth:`values` scores one re-weighting."""

    def __init__(self, stats: OccupancyStats, protocol):
        self.stats, self.protocol = stats, protocol
        self.scenes, self.scene_of_row = np.unique(stats.sample_scene, return_inverse=True)

    def values(self, w_row: np.ndarray) -> dict[str, float]:
        """Headline numbers with sample rows weighted by ``w_row`` (integer counts)."""
        return headline_values(compute(self.stats.reweighted(w_row), self.protocol))

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """Per-row weights of one replicate: how often each row's scene was drawn."""
        n = len(self.scenes)
        counts = rng.multinomial(n, np.full(n, 1.0 / n))
        return counts[self.scene_of_row].astype(np.int64)


def bootstrap(stats: OccupancyStats, protocol, n: int, seed: int = 0, progress: bool = False) -> dict:
    """95% percentile intervals of the headline numbers over ``n`` scene resamples."""
    if n < 2:
        raise UserError(f"--bootstrap needs at least 2 replicates, got {n}")
    prep = _Prepared(stats, protocol)
    rng = np.random.default_rng(seed)
    replicates = Progress(range(n), unit="resamples", desc="bootstrap", disable=not progress)
    draws = [prep.values(prep.draw(rng)) for _ in replicates]
    ci = {}
    for key in draws[0]:
        vals = np.array([d[key] for d in draws], dtype=float)
        vals = vals[~np.isnan(vals)]
        ci[key] = [float(np.percentile(vals, 2.5)), float(np.percentile(vals, 97.5))] if len(vals) else None
    return {"n": n, "seed": seed, "unit": "scene", "n_scenes": int(len(prep.scenes)), "ci95": ci}


def paired_bootstrap(stats_a: OccupancyStats, stats_b: OccupancyStats, protocol, key: str, n: int,
                     seed: int = 0, progress: bool = False) -> dict:
    """Does run A beat run B on ``key``? Both resampled with the same scenes in every replicate."""
    return paired_bootstrap_all(stats_a, stats_b, protocol, n, seed, progress)[key]


def paired_bootstrap_all(stats_a: OccupancyStats, stats_b: OccupancyStats, protocol, n: int,
                         seed: int = 0, progress: bool = False) -> dict[str, dict]:
    """:func:`paired_bootstrap` of every headline number at once (a replicate scores them all):
    key -> {key, a, b, diff, ci95 [lo, hi] of A - B, n, seed, p_a_not_better, n_scenes}."""
    if n < 2:
        raise UserError(f"the paired bootstrap needs at least 2 replicates, got {n}")
    if not np.array_equal(stats_a.sample_index, stats_b.sample_index):
        raise UserError("paired bootstrap needs both runs scored on the same samples")
    pa, pb = _Prepared(stats_a, protocol), _Prepared(stats_b, protocol)
    ones = np.ones(stats_a.n_samples, np.int64)
    va, vb = pa.values(ones), pb.values(ones)
    rng = np.random.default_rng(seed)
    diffs = {k: [] for k in va}
    for _ in Progress(range(n), unit="resamples", desc="paired bootstrap", disable=not progress):
        w = pa.draw(rng)
        ra, rb = pa.values(w), pb.values(w)
        for k in diffs:
            diffs[k].append(ra[k] - rb[k])
    out = {}
    for k, values in diffs.items():
        d = np.array(values, dtype=float)
        d = d[~np.isnan(d)]
        lo, hi = (float(np.percentile(d, 2.5)), float(np.percentile(d, 97.5))) if len(d) else (np.nan, np.nan)
        out[k] = {"key": k, "a": va[k], "b": vb[k], "diff": va[k] - vb[k], "ci95": [lo, hi], "n": n,
                  "seed": seed, "p_a_not_better": float(np.mean(d <= 0)) if len(d) else float("nan"),
                  "n_scenes": int(len(pa.scenes))}
    return out
