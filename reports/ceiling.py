"""``OUT/ceiling.md`` of ``guide-bench ceiling`` (x100): mAP_occ per run and class set, and the
mean IoU per class of each camera-visible GT with its own prediction. It reads the runs' rows
(plain dicts of OUT/ceiling_summary.json) and the protocol's class names only."""

from __future__ import annotations

import math
from pathlib import Path

from guide_bench.core.fileio import atomic_write


def pct(x) -> str:
    """x100 with two decimals; ``n/a`` for a missing or NaN number."""
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.2f}"


def format_markdown(table: dict, protocol, vs: float) -> str:
    """Two tables (x100): mAP_occ per run and class set; mean IoU per class per run."""
    names = list(table)
    sets = list(protocol.occupancy_map.class_sets)
    lines = [f"# Representation ceiling (voxel size {vs} m, GT from the store; x100)", "",
             "| run | " + " | ".join(f"mAP_occ^{k}" for k in sets) + " | mAP^10 @0.1/0.2/0.3 | mean IoU |",
             "|---|" + "---|" * (len(sets) + 2)]
    for n in names:
        r = table[n]
        thr = " / ".join(pct(v) for v in r["mAP"]["10"].values())
        lines.append(f"| {n} | " + " | ".join(pct(r["mAP_occ"][k]) for k in sets)
                     + f" | {thr} | {pct(r['mean_iou_all'])} |")
    lines += ["", "Mean IoU of each camera-visible GT with its own prediction, per class (x100; n GT):", "",
              "| class | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for c in protocol.detection_classes:
        n_gt = table[names[0]]["mean_iou_per_class"][c]["n_gt"] if names else 0
        lines.append(f"| {c} ({n_gt}) | "
                     + " | ".join(pct(table[n]["mean_iou_per_class"][c]["mean_iou"]) for n in names) + " |")
    return "\n".join(lines) + "\n"


def write_markdown(path: Path, table: dict, protocol, vs: float) -> str:
    """Write format_markdown's page to ``path`` atomically; returns its text."""
    text = format_markdown(table, protocol, vs)
    with atomic_write(path, "w") as f:
        f.write(text)
    return text
