"""The run directory `guide-bench score` writes, as a format: its file names, their schemas and
versions, one reader that checks them, and the one staged write that replaces a run's results.

    OUT/metrics_summary.json    every headline number, the protocol, the inputs and their hashes
    OUT/metrics_details.json    per class / threshold / crowding level detail, PR curves
    OUT/metrics_analysis.json   error types, breakdowns by GT property (unless --no-analysis)
    OUT/per_sample.csv          one row per sample and threshold (with the analysis)
    OUT/occupancy_stats.npz     the occupancy statistics: `compare` resamples them, nothing re-scored
    OUT/results_nusc_detection.json, results_nusc_tracking.json   the boxes given to the devkit
    OUT/nusc_detection/, nusc_tracking/                           the devkit's own output

A run holds OUT's lock, works in a private temp directory, and writes its results into a
staging directory that replaces the old results only when everything succeeded
(guide_bench/core/outdir.py): a failed, refused or interrupted run changes nothing, and no
file of an earlier run survives beside a new summary (``RESULT_PATTERNS`` is every file a
`score` may write).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from guide_bench.core.errors import UserError

SUMMARY = "metrics_summary.json"
DETAILS = "metrics_details.json"
ANALYSIS = "metrics_analysis.json"
PER_SAMPLE = "per_sample.csv"
STATS = "occupancy_stats.npz"  # the occupancy statistics, for `compare` (metrics/stats_file.py)
NUSC_RESULTS = ("results_nusc_detection.json", "results_nusc_tracking.json")
NUSC_DIRS = ("nusc_detection", "nusc_tracking")
# every file a `score` may write (globs relative to OUT): a new run replaces all of them
RESULT_PATTERNS = (SUMMARY, DETAILS, ANALYSIS, PER_SAMPLE, STATS, *NUSC_RESULTS,
                   *(f"{d}/**/*" for d in NUSC_DIRS))

SUMMARY_SCHEMA = "guide-bench-metrics-summary"
DETAILS_SCHEMA = "guide-bench-metrics-details"
ANALYSIS_SCHEMA = "guide-bench-metrics-analysis"
SCHEMAS = {SUMMARY: (SUMMARY_SCHEMA, 1), DETAILS: (DETAILS_SCHEMA, 1), ANALYSIS: (ANALYSIS_SCHEMA, 1)}


def read(run: str | os.PathLike, name: str, required: bool = True) -> dict | None:
    """One JSON file of a run directory, its schema and version checked; None if absent and not
    ``required``."""
    path = Path(run) / name
    if not path.is_file():
        if required:
            raise FileNotFoundError(f"{path} does not exist (run `guide-bench score` first)")
        return None
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    schema, version = SCHEMAS[name]
    if not isinstance(data, dict) or data.get("schema") != schema:
        raise UserError(f"{path}: field 'schema' is not {schema!r}")
    if data.get("schema_version") != version:
        raise UserError(f"{path}: schema_version {data.get('schema_version')!r}; this guide-bench reads "
                        f"version {version}")
    return data


def summary_inputs(run: str | os.PathLike) -> dict | None:
    """The ``inputs`` block of a run's summary (None: no finished run there or unreadable)."""
    try:
        data = read(run, SUMMARY, required=False)
    except UserError:
        return None
    inputs = data.get("inputs") if data else None
    return inputs if isinstance(inputs, dict) else None


def check_replace(out: Path, preds_sha256: str | None, gt_sha256: str | None, overwrite: bool) -> None:
    """Refuse an ``out`` that holds the finished results of another run (other predictions or
    another GT store) unless ``overwrite``; the same run may be scored again."""
    if overwrite or not (out / SUMMARY).is_file():
        return
    inputs = summary_inputs(out) or {}
    have = ((inputs.get("predictions") or {}).get("sha256"), (inputs.get("gt_store") or {}).get("sha256"))
    if have != (preds_sha256, gt_sha256):
        what = "predictions" if have[0] != preds_sha256 else "GT store"
        raise UserError(f"--out {out} holds the scores of another run (other {what}); choose another "
                        "--out, or --overwrite to replace them")


def remove_empty_result_dirs(out: Path) -> None:
    """The devkit's output folders that a replacement left empty (their files were the old run's)."""
    for name in NUSC_DIRS:
        d = out / name
        if d.is_dir():
            for sub in sorted((p for p in d.rglob("*") if p.is_dir()), key=lambda p: -len(p.parts)):
                if not any(sub.iterdir()):
                    sub.rmdir()
            if not any(d.iterdir()):
                d.rmdir()
