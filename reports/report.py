"""A whole report: every table (markdown + CSV + JSON) and plot of one or more runs.

Layout of the output directory::

    report.md              all tables and plots, the file to open
    tables/<name>.md|.csv  one table each (CSV: raw values, fractions not x100)
    tables.json            every table's raw values
    plots/*.png            PR curves per run, per-class AP, crowding, bird's-eye view
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guide_bench.fileio import atomic_write
from guide_bench.protocol import Protocol, load_protocol
from reports import plots, tables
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


def bev_sample_from(store, predictions, token: str | None = None, min_score: float = 0.3,
                    protocol: Protocol | None = None) -> BEVSample:
    """Pick a sample (default: the one with the most GT instances) from a GT store and a
    mapping token -> {"labels", "scores", "voxels"} (or an object with ``get(token)``
    returning a prediction with labels, scores, vox_offsets, vox_index)."""
    p = protocol or load_protocol()
    names = p.detection_classes
    if token is None:
        s = int(np.argmax(store.n_instances_per_sample()))
    else:
        hits = np.flatnonzero(store.sample_token == token)
        if not len(hits):
            raise ValueError(f"sample {token!r} is not in the GT store")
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
    # what the metric sees: predicted voxels AND-ed with mask_camera (PROTOCOL.md section 3)
    pred = [(c, sc, v[camera[v]]) for c, sc, v in pred]
    cam = camera.reshape(shape).any(axis=2)
    return BEVSample(token, shape, gt, pred, cam, min_score)


def _write_text(path: Path, text: str) -> None:
    with atomic_write(path, "w") as f:
        f.write(text)


def write_report(run_dirs, out_dir, paper_rows: bool = False, bev: BEVSample | None = None,
                 protocol: Protocol | None = None) -> Path:
    """Write the report of ``run_dirs`` into ``out_dir``; returns the path of report.md."""
    p = protocol or load_protocol()
    out = Path(out_dir)
    runs = tables.load_runs(run_dirs)
    all_tables = tables.all_tables(runs, paper=paper_rows, protocol=p)
    for t in all_tables:
        _write_text(out / "tables" / f"{t.name}.md", tables.to_markdown(t))
        _write_text(out / "tables" / f"{t.name}.csv", tables.to_csv(t))
    raw = json.dumps([tables.to_dict(t) for t in all_tables], indent=1, allow_nan=False)
    _write_text(out / "tables.json", raw + "\n")
    figures = _plots(runs, run_dirs, out / "plots", bev, p)
    md = _markdown(runs, all_tables, figures, out)
    path = out / "report.md"
    _write_text(path, md)
    log.info("report of %d run(s) written to %s", len(runs), path)
    return path


def _plots(runs: list[Run], run_dirs, plot_dir: Path, bev: BEVSample | None, p: Protocol) -> list:
    figures = []
    for run, d in zip(runs, run_dirs):
        details_path = _details_path(d)
        if details_path is None:
            log.info("%s: no metrics_details.json, no PR curves", run.name)
            continue
        details = json.loads(details_path.read_text())
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in run.name)
        figures.append((f"Precision-recall curves, {run.name}",
                        plots.plot_pr_curves(details, run.name, plot_dir / f"pr_{safe}.png", p)))
    figures.append(("Per-class AP across runs",
                    plots.plot_per_class_ap(runs, plot_dir / "per_class_ap.png", p)))
    figures.append(("mAP_occ by crowding level", plots.plot_crowding(runs, plot_dir / "crowding.png", p)))
    if bev is not None:
        g = p.grid
        title = (f"Sample {bev.token}: GT instances (left), predictions with score >= "
                 f"{bev.min_score:g} AND-ed with mask_camera (right); shaded: outside the camera view")
        figures.append((f"Bird's-eye view of sample {bev.token}", plots.plot_bev_instances(
            bev.shape, (g.range_min, g.range_max), bev.gt, bev.pred, plot_dir / "bev_sample.png", title,
            bev.camera_columns)))
    return figures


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
        model = ((s.get("inputs") or {}).get("predictions") or {}).get("model") or {}
        random = isinstance(model, dict) and model.get("weights") == "random weights"
        weights = ", **predictions of a model with random weights**" if random else ""
        lines.append(f"- **{run.name}**: {s.get('n_samples')} samples, protocol {pname}, "
                     f"voxel {s.get('voxel_size')} m, guide-bench {s.get('toolkit_version')}{weights}")
    lines.append("")
    for t in all_tables:
        lines += [tables.to_markdown(t), ""]
    lines += ["## Plots", ""]
    for caption, path in figures:
        lines += [f"### {caption}", "", f"![{caption}]({os.path.relpath(path, out)})", ""]
    return "\n".join(lines)
