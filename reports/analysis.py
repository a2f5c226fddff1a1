"""The report's analysis section: error breakdown, breakdowns by GT property, worst samples.

Every table here is a pandas DataFrame from :mod:`guide_bench.results` rendered to markdown
(fractions x100) and CSV (raw values); every plot is drawn from the same frames.
"""

from __future__ import annotations

import io
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from guide_bench import results as results_mod
from guide_bench.core.fileio import atomic_write
from reports import plots

log = logging.getLogger(__name__)
PROPERTIES = ("distance", "size", "visibility", "class", "crowding")
PROPERTY_TITLES = {"distance": "BEV distance from the ego (m, box centre)",
                   "size": "size (camera-visible voxels)",
                   "visibility": "visibility (fraction of the box's voxels inside mask_camera)",
                   "class": "class", "crowding": "crowding level of the sample"}


@dataclass
class FrameTable:
    """A DataFrame with how to show it: which columns are fractions (x100 in markdown)."""

    name: str
    title: str
    frame: pd.DataFrame
    pct: list[str]
    notes: list[str] = field(default_factory=list)


def _cell(v, pct: bool) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if pct:
        return f"{100 * float(v):.2f}"
    if isinstance(v, (float, np.floating)):
        return f"{int(v)}" if float(v).is_integer() else f"{float(v):.4g}"
    return str(v)


def to_markdown(t: FrameTable) -> str:
    cols = list(t.frame.columns)
    align = ["---:" if pd.api.types.is_numeric_dtype(t.frame[c]) else "---" for c in cols]
    lines = [f"### {t.title}", "", "| " + " | ".join(cols) + " |", "|" + "|".join(align) + "|"]
    for rec in t.frame.itertuples(index=False):
        lines.append("| " + " | ".join(_cell(v, c in t.pct) for c, v in zip(cols, rec)) + " |")
    notes = (["Fractions shown x100."] if t.pct else []) + t.notes
    for n in notes:
        lines += ["", n]
    return "\n".join(lines) + "\n"


def to_csv(t: FrameTable) -> str:
    buf = io.StringIO()
    t.frame.to_csv(buf, index=False, lineterminator="\n")  # floats as repr, raw fractions
    return buf.getvalue()


def analysis_tables(res: results_mod.Results, protocol) -> list[FrameTable]:
    """Error breakdown (10-class set), one table per GT property, the worst samples."""
    ths = [f"{t:g}" for t in protocol.occupancy_map.iou_thresholds]
    bg = protocol.analysis.background_iou
    e = res.errors()
    e = e[e["class_set"] == "10"].drop(columns="class_set")
    out = [FrameTable(
        "errors", "Error breakdown (10 classes): false positives and missed GTs per IoU threshold, "
        "and the mAP gain when an oracle fixes one type", e,
        [f"dmAP@{t}" for t in ths] + ["dmAP_occ"],
        [f"Types (docs/analysis.md): classification = IoU > t with a GT of another class; localisation = "
         f"right class, {bg:g} < IoU <= t; both = wrong class, {bg:g} < IoU <= t; duplicate = IoU > t "
         f"with a GT of its class already taken by a higher score; background = IoU <= {bg:g} with every "
         "GT; missed = GTs no prediction took. dmAP = mAP gain of the type's oracle (they overlap and do "
         "not add up); false_positives = every false positive removed."])]
    for prop in PROPERTIES:
        b = res.bins(prop)
        if prop == "class":
            continue  # per-class AP already has its own tables
        out.append(FrameTable(
            f"bins_{prop}", f"mAP_occ by {PROPERTY_TITLES[prop]} (10 classes)", b,
            [f"mAP@{t}" for t in ths] + ["mAP_occ"],
            ["COCO-style on the full run's matching: a bin counts its GTs, the TPs that took them and the "
             "false positives whose own property is in the bin (their voxels' centre, size, visibility)."]))
    w = res.worst_samples()
    keep = ["run", "rank", "sample", "n_gt", "crowding_level", "tp", "fp", "fn", "miou_contribution",
            *[c for c in ("classification", "localisation", "both", "duplicate", "background") if c in w]]
    thr = protocol.crowding.iou_threshold
    out.append(FrameTable("worst_samples", f"Worst samples at IoU {thr:g} (most FP + FN)", w[keep],
                          ["miou_contribution"],
                          ["miou_contribution = mIoU^10 of the split minus mIoU^10 without the sample."]))
    return out


# ----------------------------------------------------------------------------- plots


def plot_errors(res: results_mod.Results, path) -> Path:
    """Per run: mAP_occ^10 gain of each oracle (left) and false positives by type per threshold
    (right). The runs share one gain axis and one count axis, so their rows compare at a glance."""
    e = res.errors()
    e = e[e["class_set"] == "10"]
    runs = res.names
    fig, axes = plots.plt.subplots(len(runs), 2, figsize=(12, 3.4 * len(runs)), squeeze=False)
    for ax in axes[1:, 0]:
        ax.sharex(axes[0, 0])
    for ax in axes[1:, 1]:
        ax.sharey(axes[0, 1])
    gains = 100 * e["dmAP_occ"].dropna().to_numpy(float)
    lo, hi = float(np.min(np.r_[0.0, gains])), float(np.max(np.r_[0.0, gains]))
    pad = 0.18 * (hi - lo) if hi > lo else 1.0  # room for the value labels; all zero: 0..1
    axes[0, 0].set_xlim(lo - (pad if lo < 0 else 0), hi + pad)
    for ax_d, ax_c, run in zip(axes[:, 0], axes[:, 1], runs):
        d = e[e["run"] == run]
        ax_d.barh(d["type"], 100 * d["dmAP_occ"].fillna(0), color="tab:red")
        for y, v in enumerate(d["dmAP_occ"]):
            ax_d.text(0 if math.isnan(v) else 100 * v, y, " n/a" if math.isnan(v) else f" {100 * v:.2f}",
                      va="center", fontsize=8)
        ax_d.invert_yaxis()
        ax_d.set_xlabel("mAP_occ^10 gain when fixed by an oracle (x100)")
        ax_d.set_title(f"{run}: what to fix", fontsize=10)
        ax_d.grid(axis="x", alpha=0.3)
        counts = d[~d["type"].isin(["false_positives"])].set_index("type")
        cc = [c for c in counts.columns if c.startswith("count@")]
        x = np.arange(len(cc))
        bottom = np.zeros(len(cc))
        for typ, colour in zip(counts.index, plots.plt.cm.tab10(np.arange(len(counts)))):
            vals = counts.loc[typ, cc].to_numpy(float)
            if typ == "missed":  # GTs, not predictions: a bar of its own beside the FP stack
                ax_c.bar(x + 0.2, vals, 0.38, label="missed (GTs)", color=colour)
                continue
            ax_c.bar(x - 0.2, vals, 0.38, bottom=bottom, label=typ, color=colour)
            bottom += vals
        ax_c.set_xticks(x)
        ax_c.set_xticklabels([c.split("@")[1] for c in cc])
        ax_c.set_xlabel("IoU threshold (left: false positives by type, right: missed GTs)")
        ax_c.set_ylabel("count (10 classes)")
        ax_c.set_title(f"{run}: errors by type", fontsize=10)
        ax_c.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.tight_layout()
    return plots.save_figure(fig, path)


COUNT_BAND, COUNT_Y = (102, 116), 109  # AP x100 axis: the GT counts' band, above every line (AP <= 100)


def plot_ap_by_distance(res: results_mod.Results, path, protocol) -> Path:
    """AP (mean over IoU thresholds) per distance bin, a panel per class, a line per run."""
    b = res.bins("distance", per_class=True)
    ap = b.groupby(["run", "class", "bin"], observed=True)["AP"].mean().reset_index()
    npos = b.groupby(["run", "class", "bin"], observed=True)["npos"].first().reset_index()
    classes = protocol.detection_classes
    bins = list(b["bin"].cat.categories)
    ncol = 5
    nrow = int(np.ceil(len(classes) / ncol))
    fig, axes = plots.plt.subplots(nrow, ncol, figsize=(3.2 * ncol, 2.9 * nrow), sharex=True, sharey=True,
                                   squeeze=False)
    x = np.arange(len(bins))
    for ax, c in zip(axes.flat, classes):
        for run in res.names:
            s = ap[(ap["run"] == run) & (ap["class"] == c)].set_index("bin")["AP"].reindex(bins)
            ax.plot(x, 100 * s.to_numpy(float), marker="o", ms=4, label=run)
        n = npos[(npos["run"] == res.names[0]) & (npos["class"] == c)].set_index("bin")["npos"].reindex(bins)
        ax.set_title(f"{c} (GT {int(np.nansum(n.to_numpy(float)))})", fontsize=10)
        for xi, ni in zip(x, n.to_numpy(float)):  # in a band above AP 100, where no line goes
            ax.text(xi, COUNT_Y, "" if math.isnan(ni) else f"n={int(ni)}", ha="center", va="center",
                    fontsize=6.5, color="0.3")
        ax.axhspan(*COUNT_BAND, color="0.95", zorder=0)
        ax.grid(alpha=0.3)
        ax.set_xlim(-0.5, len(bins) - 0.5)
        ax.set_ylim(-3, COUNT_BAND[1])
        ax.set_yticks(range(0, 101, 20))
    for ax in axes[-1]:
        ax.set_xticks(x)
        ax.set_xticklabels([lab.replace(" m", "") for lab in bins], rotation=30)
        ax.set_xlabel("distance (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("AP_occ x100")
    fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="lower center", ncol=min(len(res.names), 6),
               fontsize=8, frameon=False)
    fig.suptitle("AP_occ (mean over IoU thresholds) by BEV distance; n = GTs per bin (grey band; "
                 "missing point: no GT)", fontsize=11)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    return plots.save_figure(fig, path)


def plot_pr_per_bin(res: results_mod.Results, run: str, path, protocol) -> Path:
    """One run: class-mean interpolated precision-recall per bin; a row per property, a column per
    threshold."""
    props = [p for p in PROPERTIES if p != "class"]
    ths = protocol.occupancy_map.iou_thresholds
    fig, axes = plots.plt.subplots(len(props), len(ths), figsize=(3.6 * len(ths), 2.8 * len(props)),
                                   sharex=True, sharey=True, squeeze=False)
    one = results_mod.Results([r for r in res.runs if r.name == run])
    for i, prop in enumerate(props):
        pr = one.bin_pr(prop)
        bins = one.bins(prop).set_index("bin")
        labels = list(dict.fromkeys(pr["bin"]))
        colours = plots.plt.cm.viridis(np.linspace(0, 0.9, len(labels)))
        for j, t in enumerate(ths):
            ax = axes[i, j]
            for lab, colour in zip(labels, colours):
                s = pr[(pr["bin"] == lab) & np.isclose(pr["threshold"], t)]
                if s["precision"].isna().all():
                    continue
                m = bins.loc[lab, f"mAP@{t:g}"]
                ax.plot(s["recall"], s["precision"], color=colour, lw=1.4,
                        label=f"{lab}: {100 * m:.1f} (GT {bins.loc[lab, 'npos']})")
            ax.axvline(protocol.occupancy_map.ap_min_recall, color="0.7", lw=0.8, ls=":")
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1.02)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6, loc="upper right")
            if i == 0:
                ax.set_title(f"IoU > {t:g}", fontsize=10)
            if j == 0:
                ax.set_ylabel(f"{prop}\nprecision")
    for ax in axes[-1]:
        ax.set_xlabel("recall")
    fig.suptitle(f"{run}: precision-recall per bin (mean over the classes with GT in the bin; "
                 "legend: bin, mAP x100, GTs)", fontsize=11)
    plots.fixed_layout(fig, left=0.8, right=0.2, bottom=0.55, top=0.75, wspace=0.12, hspace=0.12)
    return plots.save_figure(fig, path, crop=False)


# ----------------------------------------------------------------------------- section


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


def _write(path: Path, text: str) -> None:
    with atomic_write(path, "w") as f:
        f.write(text)


def write_section(run_dirs, names, out: Path, protocol, worst_bevs=(), mixed_gt: bool = False) -> list[str]:
    """Write the analysis tables and plots of the runs that have metrics_analysis.json; return the
    report.md lines of the section (empty when no run has it). ``mixed_gt``: as results.load."""
    res = results_mod.load(run_dirs, names, mixed_gt)
    res = results_mod.Results([r for r in res.runs if r.analysis is not None], mixed_gt)
    if not res.runs:
        log.info("no run has metrics_analysis.json: no analysis section")
        return []
    lines = ["## Why AP is lost: error analysis", ""]
    for t in analysis_tables(res, protocol):
        _write(out / "tables" / f"{t.name}.md", to_markdown(t))
        _write(out / "tables" / f"{t.name}.csv", to_csv(t))
        lines += [to_markdown(t), ""]
    figs = [("Error breakdown per run", plot_errors(res, out / "plots" / "errors.png")),
            ("AP_occ by distance per class", plot_ap_by_distance(res, out / "plots" / "ap_by_distance.png",
                                                                 protocol))]
    for r in res.names:
        figs.append((f"Precision-recall per bin, {r}",
                     plot_pr_per_bin(res, r, out / "plots" / f"pr_bins_{_safe(r)}.png", protocol)))
    g = protocol.grid
    for rank, bev in enumerate(worst_bevs, 1):
        title = (f"Worst sample {rank} of {res.names[0]}: {bev.token}; GT (left), predictions of "
                 f"{bev.source} with score >= {bev.min_score:g} AND-ed with mask_camera (right)")
        figs.append((f"Worst sample {rank}: {bev.token}", plots.plot_bev_instances(
            bev.shape, (g.range_min, g.range_max), bev.gt, bev.pred, out / "plots" / f"bev_worst_{rank}.png",
            title, bev.camera_columns, protocol=protocol, pred_label=bev.source)))
    for caption, path in figs:
        lines += [f"### {caption}", "", f"![{caption}]({os.path.relpath(path, out)})", ""]
    return lines


def worst_tokens(run_dir) -> list[str]:
    """The worst samples recorded by `guide-bench score` for a run (empty without the analysis)."""
    r = results_mod.load(run_dir).runs[0]
    return list((r.analysis or {}).get("worst_samples", {}).get("samples", []))
