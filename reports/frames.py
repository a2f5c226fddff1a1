"""Run summaries as one pandas frame: every number of metrics_summary.json as a dotted-path
column (what guide_bench.results and the report's tables both read)."""

from __future__ import annotations

import pandas as pd

from guide_bench.core.errors import UserError


def ring_label(lo, hi) -> str:
    """A distance ring's label: ``0-20 m``, ``>=40 m`` (the last ring has no upper edge)."""
    return f">={lo:g} m" if hi is None else f"{lo:g}-{hi:g} m"


def gt_store_sha256(summary: dict) -> str | None:
    """The sha256 of the GT store a run was scored on (None in summaries that lack it)."""
    gt = (summary.get("inputs") or {}).get("gt_store") or {}
    return gt.get("sha256") if isinstance(gt, dict) else None


def gt_store_labels(named_summaries, mixed_gt: bool = False,
                    advice: str = "load them separately, or pass mixed_gt=True to mark each run with its "
                                  "GT store") -> list[str]:
    """The names of (name, summary) runs, checked to share one GT store: runs scored on different
    stores are refused (ValueError naming each run's store, then ``advice``), or with ``mixed_gt``
    named ``<name> [GT <first 8 hex digits>]`` (a name already marked stays as it is). Summaries
    without the hash (older runs) pass."""
    named = list(named_summaries)
    if len({gt_store_sha256(s) for _, s in named} - {None}) <= 1:
        return [n for n, _ in named]
    if not mixed_gt:
        which = ", ".join(f"{n} (GT store {(gt_store_sha256(s) or 'unknown')[:8]}, "
                          f"{s.get('n_samples')} samples)" for n, s in named)
        raise UserError(f"the runs were scored on different GT stores: {which}; {advice}")
    marks = [f" [GT {(gt_store_sha256(s) or 'unknown')[:8]}]" for _, s in named]
    return [n if n.endswith(m) else n + m for (n, _), m in zip(named, marks)]


# Summary fields that are not numbers of the run: the protocol is its configuration (named by the
# ``protocol`` column), as are the Occ3D metrics' choices (their mask is the ``semantic_mask``
# column); the intervals become ``<key>_lo`` / ``<key>_hi`` columns.
_NOT_FLATTENED = ("protocol", "bootstrap.ci95", "semantic.protocol", "panoptic.protocol")


def summary_frame(named_summaries) -> pd.DataFrame:
    """One row per (name, metrics_summary dict): every number of the summary (the protocol's
    configuration aside) as a column named by its dotted path (``occupancy.mAP_occ.10``,
    ``ray.RayIoU``, ``eval_time_s``; list items by their index), NaN for null; ``<key>_lo`` /
    ``<key>_hi`` for bootstrap intervals; and the ``protocol`` name, ``gt_store_sha256``,
    ``predictions_sha256`` and ``semantic_mask`` (the Occ3D mask; None without Occ3D numbers).
    A block that is null (``occupancy`` of a semantic-only run) adds no column: in a frame of
    several runs its columns are NaN for that run. This frame is what the report's tables are cut
    from."""
    rows = []
    for name, summary in named_summaries:
        proto = summary.get("protocol")
        inputs = summary.get("inputs") or {}
        row = {"run": name, "n_samples": summary.get("n_samples"),
               "protocol": proto.get("name") if isinstance(proto, dict) else proto,
               "gt_store_sha256": gt_store_sha256(summary),
               "predictions_sha256": (inputs.get("predictions") or {}).get("sha256"),
               "semantic_mask": ((summary.get("semantic") or {}).get("protocol") or {}).get("mask")}
        for k, v in summary.items():
            if k != "n_samples":
                _flatten(v, k, row)
        for key, ci in ((summary.get("bootstrap") or {}).get("ci95") or {}).items():
            if ci is not None and None not in ci:
                row[f"{key}_lo"], row[f"{key}_hi"] = float(ci[0]), float(ci[1])
        rows.append(row)
    return pd.DataFrame(rows)


def _flatten(node, prefix: str, row: dict) -> None:
    """Numbers of nested dicts and lists as dotted-path columns (list items by index); null -> NaN
    below the top level; strings, booleans and a missing block add nothing."""
    if prefix in _NOT_FLATTENED:
        return
    if isinstance(node, dict):
        for k, v in node.items():
            _flatten(v, f"{prefix}.{k}", row)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _flatten(v, f"{prefix}.{i}", row)
    elif node is None:
        if "." in prefix:
            row[prefix] = float("nan")
    elif isinstance(node, (int, float)) and not isinstance(node, bool):
        row[prefix] = node
