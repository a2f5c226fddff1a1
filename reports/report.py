"""A whole report: every table (markdown + CSV + JSON) and plot of one or more runs.

Layout of the output directory::

    report.md              all tables and plots, the file to open
    tables/<name>.md|.csv  one table each (CSV: raw values, fractions not x100)
    tables.json            every table's raw values
    plots/*.png            PR curves per run, per-class AP, crowding, bird's-eye view, the Occ3D
                           confusion matrix per run scored with --occ3d
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write
from guide_bench.core.protocol import Protocol
from guide_bench.formats import run_dir
from reports import analysis, plots, tables
from reports.frames import gt_store_labels, gt_store_sha256
from reports.tables import Run

log = logging.getLogger(__name__)


@dataclass
class BEVSample:
    """What the bird's-eye plot shows: one sample's GT and predicted instance voxels."""

    token: str
    shape: tuple[int, int, int]
    gt: list[tuple[str, np.ndarray]]
    pred: list[tuple[str, float, np.ndarray]]
    camera_columns: np.ndarray | None = None
    min_score: float = 0.0
    source: str = "prediction"  # whose predictions: the run's name, or the file's


def bev_sample_from(store, predictions, protocol: Protocol, token: str | None = None,
                    min_score: float = 0.3, source: str = "prediction") -> BEVSample:
    """Pick a sample (default: the one with the most GT instances) from a GT store and a
    mapping token -> {"labels", "scores", "voxels"} (or an object with ``get(token)``
    returning a prediction with labels, scores, vox_offsets, vox_index); ``source`` names whose
    predictions they are (the plots' titles say it)."""
    p = protocol
    names = p.detection_classes
    if token is None:
        s = int(np.argmax(store.n_instances_per_sample()))
    else:
        hits = np.flatnonzero(store.sample_token == token)
        if not len(hits):
            raise UserError(f"sample {token!r} is not in the GT store")
        s = int(hits[0])
    token = str(store.sample_token[s])
    sl = store.instances(s)
    gt = [(names[store.inst_label[n]], store.voxels(n)) for n in range(sl.start, sl.stop)]
    pred = []
    entry = predictions.get(token)
    if entry is not None:
        if isinstance(entry, dict):
            items = zip(entry["labels"], entry["scores"], entry["voxels"])
        else:
            off = entry.vox_offsets
            items = ((entry.labels[i], entry.scores[i], entry.vox_index[off[i]:off[i + 1]])
                     for i in range(len(entry.labels)))
        pred = [(names[int(lab)], float(sc), np.asarray(v, dtype=np.int64)) for lab, sc, v in items
                if sc >= min_score]
    shape = tuple(store.grid_shape)
    camera = store.camera_mask(s)
    # what the metric sees: predicted voxels AND-ed with mask_camera (docs/protocol.md section 3)
    pred = [(c, sc, v[camera[v]]) for c, sc, v in pred]
    cam = camera.reshape(shape).any(axis=2)
    return BEVSample(token, shape, gt, pred, cam, min_score, source)


def _write_text(path: Path, text: str) -> None:
    with atomic_write(path, "w") as f:
        f.write(text)


def gt_store_of(run: Run) -> str | None:
    """The sha256 of the GT store a run was scored on (None in summaries that lack it)."""
    return gt_store_sha256(run.summary)


def check_gt_stores(runs: list[Run], mixed_gt: bool = False) -> list[Run]:
    """Runs scored on different GT stores are not comparable: refuse them, or with
    ``mixed_gt`` mark every row with its store's hash."""
    labels = gt_store_labels([(r.name, r.summary) for r in runs], mixed_gt,
                             "report them separately, or pass --mixed-gt to mark each row with its GT store")
    return [Run(n, r.summary) for r, n in zip(runs, labels)]


def write_report(run_dirs, out_dir, protocol: Protocol, paper_rows: bool = False,
                 bev: BEVSample | None = None, worst_bevs=(), mixed_gt: bool = False,
                 worst_k: int = 3) -> Path:
    """Write the report of ``run_dirs`` into ``out_dir``; returns the path of report.md.

    Runs scored on different GT stores are refused unless ``mixed_gt`` (rows then marked). Runs
    scored with the analysis (metrics_analysis.json) get the error-analysis section
    (reports/analysis.py); ``worst_bevs`` are bird's-eye views of the first run's worst samples;
    ``worst_k``: the "Worst samples" section's figures per run (0: none).
    """
    p = protocol
    out = Path(out_dir)
    runs = check_gt_stores(tables.load_runs(run_dirs), mixed_gt)
    all_tables = tables.all_tables(runs, p, paper=paper_rows)
    for t in all_tables:
        _write_text(out / "tables" / f"{t.name}.md", tables.to_markdown(t))
        _write_text(out / "tables" / f"{t.name}.csv", tables.to_csv(t))
    raw = json.dumps([tables.to_dict(t) for t in all_tables], indent=1, allow_nan=False)
    _write_text(out / "tables.json", raw + "\n")
    figures = _plots(runs, run_dirs, out / "plots", bev, p)
    md = _markdown(runs, all_tables, figures, out)
    section = analysis.write_section(run_dirs, [r.name for r in runs], out, p, worst_bevs, mixed_gt)
    if section:
        md = md.rstrip("\n") + "\n\n" + "\n".join(section)
    worst = _worst_sample_section(runs, run_dirs, out, worst_k)
    if worst:
        md = md.rstrip("\n") + "\n\n" + "\n".join(worst)
    path = out / "report.md"
    _write_text(path, md)
    log.info("report of %d run(s) written to %s", len(runs), path)
    return path


def _worst_sample_section(runs: list[Run], run_dirs, out: Path, k: int) -> list[str]:
    """report.md lines of "Worst samples": per run with the analysis, the `guide-bench show`
    figure of each of its ``k`` worst samples (plots/worst/), drawn from the GT store and the
    predictions its summary records; a run whose files are not there gets a line saying so."""
    from reports import show

    lines = []
    for run, d in zip(runs, run_dirs):
        tokens = analysis.worst_tokens(d)[:k]
        if not tokens:
            continue
        lines += [f"### {run.name}", ""]
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in run.name)
        try:
            views = list(show.iter_samples(d, run.summary, tokens))
        except (FileNotFoundError, ValueError) as e:  # files moved, Gaussians, semantic grids
            log.warning("%s: no worst-sample figures: %s", run.name, e)
            lines += [f"No figures: {e}.", ""]
            continue
        for rank, (token, (view, _, _, row)) in enumerate(zip(tokens, views), 1):
            fig, n, _ = show.figure(view, run.name, row)
            path = plots.save_figure(fig, out / "plots" / "worst" / f"{safe}_{rank}_{token}.png", crop=False)
            caption = (f"{run.name}, worst sample {rank}: {token} ({n['tp']} TP, {n['fp']} FP, "
                       f"{n['fn']} missed)")
            lines += [f"![{caption}]({os.path.relpath(path, out)})", ""]
    if not lines:
        return []
    return ["## Worst samples", "", f"The {k} samples of each run that lose the most (the analysis' worst "
            "samples), by outcome from above and from the side (`guide-bench show`).", "", *lines]


def _plots(runs: list[Run], run_dirs, plot_dir: Path, bev: BEVSample | None, p: Protocol) -> list:
    figures, details_by_run, confusions = [], {}, []
    for run, d in zip(runs, run_dirs):
        details_path = _details_path(d)
        if details_path is None:
            log.info("%s: no metrics_details.json, no PR curves", run.name)
            continue
        details = run_dir.read(details_path.parent, run_dir.DETAILS)
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in run.name)
        if details.get("occupancy"):  # a semantic-only run has no instance curves
            details_by_run[run.name] = details
            figures.append((f"Precision-recall curves, {run.name}",
                            plots.plot_pr_curves(details, run.name, plot_dir / f"pr_{safe}.png", p)))
        if details.get("semantic") and run.summary.get("semantic"):
            confusions.append((f"Occ3D confusion matrix, {run.name}", _confusion_plot(
                run, details["semantic"], plot_dir / f"confusion_{safe}.png")))
    if len(details_by_run) > 1:  # the runs overlaid, one figure per IoU threshold
        for t in (f"{t:g}" for t in p.occupancy_map.iou_thresholds):
            figures.append((f"Precision-recall at IoU > {t}, runs overlaid",
                            plots.plot_pr_runs(details_by_run, t, plot_dir / f"pr_runs_iou{t}.png", p)))
    figures.append(("Per-class AP across runs",
                    plots.plot_per_class_ap(runs, plot_dir / "per_class_ap.png", p)))
    figures.append((f"mAP @ IoU {p.crowding.iou_threshold:g} by crowding level",
                    plots.plot_crowding(runs, plot_dir / "crowding.png", p)))
    if bev is not None:
        g = p.grid
        title = (f"Sample {bev.token}: GT instances (left); predictions of {bev.source} with score >= "
                 f"{bev.min_score:g}, AND-ed with mask_camera (right)")
        figures.append((f"Bird's-eye view of sample {bev.token}, predictions of {bev.source}",
                        plots.plot_bev_instances(bev.shape, (g.range_min, g.range_max), bev.gt, bev.pred,
                                                 plot_dir / "bev_sample.png", title, bev.camera_columns,
                                                 protocol=p, pred_label=bev.source)))
    return figures + confusions


def _confusion_plot(run: Run, detail: dict, path: Path) -> Path:
    sem = run.summary["semantic"]
    proto = sem["protocol"]
    title = (f"Occ3D confusion, {run.name}: each GT row's voxels by predicted class (%), mask "
             f"{proto['mask']}, {sem['n_samples']} samples; mIoU {100 * (sem['mIoU'] or float('nan')):.2f} "
             f"over {proto['miou_divisor']} classes (free excluded)")
    return plots.plot_confusion(detail["confusion"], detail["classes"], path, title)


def _details_path(run_dir) -> Path | None:
    d = Path(run_dir)
    d = d if d.is_dir() else d.parent
    path = d / "metrics_details.json"
    return path if path.exists() else None


def _markdown(runs, all_tables, figures, out: Path) -> str:
    lines = ["# guide-bench report", ""]
    for run in runs:
        s = run.summary
        proto = s.get("protocol") or {}
        pname = proto.get("name", proto) if isinstance(proto, dict) else proto
        gt = gt_store_of(run)
        model = ((s.get("inputs") or {}).get("predictions") or {}).get("model") or {}
        random = isinstance(model, dict) and model.get("weights") == "random weights"
        weights = ", **predictions of a model with random weights**" if random else ""
        sem = s.get("semantic") or {}
        kind = ("" if not sem else f", Occ3D mask {sem['protocol']['mask']}"
                + (", semantic only (no instance numbers)" if s.get("occupancy") is None else ""))
        lines.append(f"- **{run.name}**: {s.get('n_samples')} samples, protocol {pname}, "
                     f"voxel {s.get('voxel_size')} m, guide-bench {s.get('toolkit_version')}{weights}"
                     + (f", GT store sha256 {gt[:12]}" if gt else "") + kind)
    lines.append("")
    for t in all_tables:
        lines += [tables.to_markdown(t), ""]
    lines += ["## Plots", ""]
    for caption, path in figures:
        lines += [f"### {caption}", "", f"![{caption}]({os.path.relpath(path, out)})", ""]
    return "\n".join(lines)
