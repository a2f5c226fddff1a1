"""Two runs compared by a paired scene bootstrap (``guide-bench compare``): the comparison as a
JSON-able dict and as markdown.

A side is a scored run directory (its metrics_summary.json and occupancy_stats.npz, nothing
re-scored) or statistics accumulated from a prediction file. Both must be scored on the same GT
store with the same protocol. Differences are A - B, raw fractions in the JSON; the markdown and
the terminal show them x100 with as many decimals as it takes for a bound's sign to show.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import Protocol, protocol_from_dict
from metrics.data_classes import OccupancyStats
from metrics.stats_file import FILENAME, read_occupancy_stats
from reports.frames import gt_store_sha256

SCHEMA = "guide-bench-comparison"
SCHEMA_VERSION = 1


@dataclass
class Side:
    """One run of the comparison: its statistics and what they were scored on."""

    name: str
    path: Path
    kind: str  # "run" (a scored run directory) or "predictions" (scored here)
    stats: OccupancyStats
    protocol: Protocol
    gt_sha256: str | None
    predictions_sha256: str | None


def load_scored_run(run_dir, name: str | None = None) -> Side:
    """A scored run directory as a :class:`Side` (ValueError when its files disagree)."""
    from reports.tables import load_summary  # noqa: PLC0415

    d = Path(run_dir)
    summary = load_summary(d)
    path = d / FILENAME
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: score the run again with this guide-bench (it "
                                "keeps the statistics compare resamples), or compare the prediction files "
                                "with --gt")
    stats, meta = read_occupancy_stats(path)
    gt = gt_store_sha256(summary)
    preds = ((summary.get("inputs") or {}).get("predictions") or {}).get("sha256")
    held = meta.get("inputs") or {}
    for field, want in (("gt_store_sha256", gt), ("predictions_sha256", preds)):
        if held.get(field) is not None and want is not None and held[field] != want:
            raise UserError(f"{path}: field inputs.{field} is {held[field][:12]}, but metrics_summary.json "
                             f"records {want[:12]}: the files are of two scorings; score the run again")
    protocol = protocol_from_dict(summary["protocol"], f"{d / 'metrics_summary.json'}: protocol")
    return Side(name or d.name, d, "run", stats, protocol, gt, preds)


def check_comparable(a: Side, b: Side) -> None:
    """Same GT store (by hash), same protocol, same samples: else ValueError saying which differs."""
    if a.gt_sha256 is None or b.gt_sha256 is None or a.gt_sha256 != b.gt_sha256:
        raise UserError(f"A ({a.name}) and B ({b.name}) were scored on different GT stores "
                         f"({(a.gt_sha256 or 'unknown')[:8]} and {(b.gt_sha256 or 'unknown')[:8]}); "
                         "a paired comparison needs the same samples and GT")
    if a.protocol.to_dict() != b.protocol.to_dict():
        raise UserError(f"A ({a.name}) was scored with protocol {a.protocol.name} and B ({b.name}) with "
                         f"{b.protocol.name} (or another version of it); compare runs of one protocol")
    if a.stats.sample_index.tolist() != b.stats.sample_index.tolist():
        raise UserError(f"A ({a.name}) and B ({b.name}) hold different samples of the GT store")


def verdict(r: dict) -> str:
    lo, hi = r["ci95"]
    if math.isnan(lo) or math.isnan(hi):
        return "undefined"
    if lo > 0:
        return "A beats B"
    if hi < 0:
        return "B beats A"
    return "no significant difference"


def build(a: Side, b: Side, results: dict[str, dict], key: str) -> dict:
    """The comparison.json dict: both sides, the bootstrap settings, the headline ``key`` and
    every compared number (``results`` from metrics.bootstrap.paired_bootstrap_all)."""
    any_r = results[key]

    def side(s: Side) -> dict:
        return {"name": s.name, "path": str(s.path.resolve()), "kind": s.kind,
                "predictions_sha256": s.predictions_sha256}

    return {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "protocol": a.protocol.name,
            "gt_store_sha256": a.gt_sha256, "a": side(a), "b": side(b),
            "bootstrap": {"n": any_r["n"], "seed": any_r["seed"], "unit": "scene",
                          "n_scenes": any_r["n_scenes"]},
            "key": key,
            "results": {k: {"a": _finite(r["a"]), "b": _finite(r["b"]), "diff": _finite(r["diff"]),
                            "ci95": [_finite(v) for v in r["ci95"]],
                            "p_a_not_better": _finite(r["p_a_not_better"]), "verdict": verdict(r)}
                        for k, r in results.items()}}


def _finite(x):
    x = float(x)
    return None if math.isnan(x) else x


def signed_pct(x, decimals: int = 2, max_decimals: int = 6) -> str:
    """A difference x100 with its sign, with more decimals where two would round a non-zero value
    to 0 (``+0.0031``, ``-0.004``); an exact 0 is ``0.00`` and NaN ``n/a``."""
    if x is None or math.isnan(x):
        return "n/a"
    v = 100 * x
    if v == 0:
        return f"{0:.{decimals}f}"
    d = decimals
    while d < max_decimals and round(v, d) == 0:
        d += 1
    return f"{v:+.{d}f}"


def _pct(x) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{100 * x:.2f}"


def line(key: str, r: dict) -> str:
    """The terminal lines of one compared number."""
    lo, hi = r["ci95"]
    return (f"{key}: A {_pct(r['a'])}  B {_pct(r['b'])}  A-B {signed_pct(r['diff'])} "
            f"(95% CI [{signed_pct(lo)}, {signed_pct(hi)}], {r['n']} resamples of {r['n_scenes']} scenes)\n"
            f"{verdict(r)} (share of resamples with A <= B: {r['p_a_not_better']:.3f})")


def to_markdown(comp: dict, keys: list[str]) -> str:
    """The comparison's table over ``keys`` (x100), headline first; every key is in the JSON."""
    a, b, boot = comp["a"], comp["b"], comp["bootstrap"]
    nan = float("nan")
    lines = ["# guide-bench compare", "",
             f"- **A**: {a['name']} ({a['kind']}, {a['path']})",
             f"- **B**: {b['name']} ({b['kind']}, {b['path']})",
             f"- protocol {comp['protocol']}, GT store sha256 {(comp['gt_store_sha256'] or 'unknown')[:12]}",
             f"- paired bootstrap: {boot['n']} resamples of {boot['n_scenes']} scenes (seed {boot['seed']}), "
             "the same scene draw for A and B in every resample",
             "", "| metric | A | B | A - B | 95% interval of A - B | share A <= B | verdict |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for k in [comp["key"], *[k for k in keys if k != comp["key"]]]:
        r = comp["results"][k]
        lo, hi = (nan if v is None else v for v in r["ci95"])
        share = "n/a" if r["p_a_not_better"] is None else f"{r['p_a_not_better']:.3f}"
        name = f"**{k}**" if k == comp["key"] else k
        a_b = (_pct(_nan(r["a"])), _pct(_nan(r["b"])), signed_pct(_nan(r["diff"])))
        lines.append(f"| {name} | {' | '.join(a_b)} | [{signed_pct(lo)}, {signed_pct(hi)}] | {share} | "
                     f"{r['verdict']} |")
    lines += ["", "Fractions shown x100; a bound shows as many decimals as its sign needs. A beats B "
              "where the whole interval is above 0. Per-class AP differences are in comparison.json."]
    return "\n".join(lines) + "\n"


def _nan(x):
    return float("nan") if x is None else x


def to_json(comp: dict) -> str:
    return json.dumps(comp, indent=1, allow_nan=False) + "\n"
