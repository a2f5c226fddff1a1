"""metrics_analysis.json and per_sample.csv: what `guide-bench score` writes for the analysis
(docs/analysis.md). The summary and details files are not touched by any of it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from guide_bench import __version__
from guide_bench.core.fileio import atomic_write
from guide_bench.formats.run_dir import ANALYSIS as ANALYSIS_FILE
from guide_bench.formats.run_dir import ANALYSIS_SCHEMA as SCHEMA
from guide_bench.formats.run_dir import PER_SAMPLE as PER_SAMPLE_FILE
from metrics.analysis import AnalysisStats
from metrics.breakdown import all_breakdowns
from metrics.data_classes import OccupancyStats
from metrics.errors import error_breakdown
from metrics.per_sample import per_sample_table, worst_samples
from metrics.summary import write_json

SCHEMA_VERSION = 1


def analysis_numbers(a: AnalysisStats, protocol, parallel: bool = False) -> tuple[dict, dict]:
    """(error breakdown, breakdowns by GT property): the parts that need the analysis pass only;
    ``parallel``: the two on two threads (their numpy sorts and reductions release the GIL)."""
    if not parallel:
        return error_breakdown(a, protocol), all_breakdowns(a, protocol)
    from concurrent.futures import ThreadPoolExecutor

    from metrics.analysis import class_orders

    class_orders(a, protocol.occupancy_map.tie_order == "later_first")  # cached once, used by both
    with ThreadPoolExecutor(1) as pool:
        breakdowns = pool.submit(all_breakdowns, a, protocol)
        errors = error_breakdown(a, protocol)
        return errors, breakdowns.result()


def build_analysis(stats: OccupancyStats, a: AnalysisStats, protocol, sample_tokens,
                   numbers: tuple[dict, dict] | None = None) -> tuple[dict, dict]:
    """(metrics_analysis.json data, per-sample columns); ``numbers``: analysis_numbers(a, protocol)
    if already computed."""
    errors, breakdowns = numbers if numbers is not None else analysis_numbers(a, protocol)
    table = per_sample_table(stats, protocol, sample_tokens, a)
    thr = protocol.crowding.iou_threshold
    worst = worst_samples(table, protocol.analysis.n_worst_samples, thr)
    data = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "toolkit_version": __version__,
        "protocol": protocol.name, "analysis_config": protocol.to_dict()["analysis"],
        "n_samples": stats.n_samples, "n_predictions": int(len(a.pred_label)), "n_gt": int(len(a.gt_label)),
        "errors": errors,
        "breakdowns": breakdowns,
        "worst_samples": {"threshold": thr, "ranked_by": "fp + fn, then lowest miou_contribution",
                          "samples": [str(table["sample"][i]) for i in worst]},
    }
    return data, table


def write_analysis(out_dir, data: dict, table: dict) -> None:
    out = Path(out_dir)
    write_json(out / ANALYSIS_FILE, data)
    write_per_sample_csv(out / PER_SAMPLE_FILE, table)


def write_per_sample_csv(path, table: dict) -> None:
    """One row per sample and threshold (floats round-trip exactly)."""
    import pandas as pd

    df = pd.DataFrame({k: np.asarray(v) for k, v in table.items()})
    with atomic_write(path, "w") as f:
        df.to_csv(f, index=False)  # floats as repr: shortest round-trip
