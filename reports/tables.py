"""Tables in the GUIDE paper's layout, built from metrics_summary.json files.

A :class:`Table` holds raw values (fractions as stored in the summaries, counts as counts);
only the renderers (:func:`to_markdown`, :func:`to_csv`) format them, x100 for fractions.
Runs are rows; the paper's reference rows (reports/paper.py) can be added and are always
marked as reported, not computed. Bootstrap 95% intervals are shown where the summary has
them (``bootstrap.ci95`` keyed by the column's dotted path).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import Protocol
from metrics import schema
from metrics.schema import READABLE_VERSIONS, SUMMARY_SCHEMA
from reports.frames import ring_label, summary_frame
from reports.paper import PAPER_ROWS, PAPER_SETTING

REPORTED_MARK = "†"


@dataclass(frozen=True)
class Column:
    path: tuple[str, ...]  # keys into the summary, e.g. ("occupancy", "mAP_occ", "10")
    header: str
    kind: str = "pct"  # "pct": a fraction shown x100; "count": an integer; "float": as is

    @property
    def key(self) -> str:
        return schema.key(self.path)


@dataclass
class Row:
    label: str
    values: dict[str, float | None]  # column key -> raw value (None: not available)
    ci: dict[str, tuple[float, float]] = field(default_factory=dict)
    reported: bool = False  # a figure reported in the paper, not computed here


@dataclass
class Table:
    name: str  # file stem
    title: str
    columns: list[Column]
    rows: list[Row]
    notes: list[str] = field(default_factory=list)

    def value(self, row_label: str, column_key: str):
        for r in self.rows:
            if r.label == row_label:
                return r.values.get(column_key)
        raise KeyError(row_label)


@dataclass(frozen=True)
class Run:
    name: str
    summary: dict


# ----------------------------------------------------------------------------- loading


def load_summary(path: str | os.PathLike) -> dict:
    """Read a metrics_summary.json (or the run directory holding it) and check its schema."""
    path = Path(path)
    if path.is_dir():
        path = path / "metrics_summary.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist (run `guide-bench score` first)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or data.get("schema") != SUMMARY_SCHEMA:
        raise UserError(f"{path}: not a guide-bench metrics summary (schema {data.get('schema')!r})"
                         if isinstance(data, dict) else f"{path}: not a guide-bench metrics summary")
    if data.get("schema_version") not in READABLE_VERSIONS:
        raise UserError(f"{path}: metrics summary schema_version {data.get('schema_version')!r}; "
                         f"this guide-bench reads {list(READABLE_VERSIONS)}")
    if "occupancy" not in data or not isinstance(data["occupancy"], (dict, type(None))):
        raise UserError(f"{path}: field 'occupancy' missing or not an object")
    if data["occupancy"] is None and not isinstance(data.get("semantic"), dict):
        raise UserError(f"{path}: neither instance occupancy numbers (field 'occupancy' is null) nor "
                        "Occ3D semantic ones (field 'semantic')")
    return data


def load_runs(run_dirs) -> list[Run]:
    """Runs named by their directory; a clash of names falls back to the full path."""
    paths = [Path(d) for d in run_dirs]
    names = [p.name if p.is_dir() else p.parent.name for p in paths]
    dup = {n for n in names if names.count(n) > 1}
    return [Run(str(p) if n in dup else n, load_summary(p)) for p, n in zip(paths, names)]


def lookup(summary: dict, path: tuple[str, ...]):
    """A raw value from nested dicts; None where any level is missing or null."""
    node = summary
    for k in path:
        if not isinstance(node, dict) or node.get(k) is None:
            return None
        node = node[k]
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        return None
    return float(node)


# ----------------------------------------------------------------------------- tables


def _cell_value(frame_row, key: str):
    """A raw number of the summary frame; None where missing or NaN."""
    v = frame_row.get(key)
    return None if v is None or pd.isna(v) else float(v)


def _rows(runs: list[Run], columns: list[Column], paper: bool) -> list[Row]:
    rows = []
    frame = summary_frame([(run.name, run.summary) for run in runs])  # guide_bench.results' frame
    for run, (_, fr) in zip(runs, frame.iterrows()):
        rows.append(Row(
            run.name,
            {c.key: _cell_value(fr, c.key) for c in columns},
            {c.key: (float(fr[f"{c.key}_lo"]), float(fr[f"{c.key}_hi"])) for c in columns
             if _cell_value(fr, f"{c.key}_lo") is not None and _cell_value(fr, f"{c.key}_hi") is not None},
        ))
    if paper:
        for method, figures in PAPER_ROWS.items():
            values = {c.key: figures.get(c.key) for c in columns}
            if any(v is not None for v in values.values()):
                rows.append(Row(method, values, reported=True))
    return rows


def _notes(rows: list[Row], runs: list[Run], columns: list[Column]) -> list[str]:
    notes = []
    sections = {c.path[0] for c in columns}
    if any(r.reported for r in rows):
        notes.append(f"{REPORTED_MARK} reported in the paper ({PAPER_SETTING}), not computed by guide-bench.")
    if any(r.ci for r in rows):
        boots = [run.summary["bootstrap"] for run in runs if run.summary.get("bootstrap")]
        n = {str(b.get("n")) for b in boots}
        unit = {str(b.get("unit", "sample")) for b in boots}
        notes.append(f"[lo, hi]: bootstrap 95% interval, resampling {'/'.join(sorted(unit))}s "
                     f"({', '.join(sorted(n))} resamples).")
    for run in runs:
        if run.summary.get("occupancy") is None and "occupancy" in sections:
            notes.append(f"{run.name}: a semantic-only run (semantic grids scored with --occ3d): no instance "
                         "occupancy numbers, shown as –; its Occ3D numbers are in the semantic table.")
        missing = (run.summary.get("occupancy") or {}).get("classes_without_gt") or []
        if missing and "occupancy" in sections:
            notes.append(f"{run.name}: no GT for {', '.join(missing)} in the evaluated split; AP_occ is "
                         "NaN there and left out of the mAP_occ means.")
        det = run.summary.get("detection") or {}
        if det.get("classes_without_gt") and "detection" in sections:
            notes.append(f"{run.name}: detection classes without GT: {', '.join(det['classes_without_gt'])} "
                         "(the devkit gives them AP 0 and still averages mAP over all 10 classes).")
    return notes


def _table(name, title, columns, runs, paper, extra_notes=()) -> Table:
    rows = _rows(runs, columns, paper)
    return Table(name, title, columns, rows, [*extra_notes, *_notes(rows, runs, columns)])


def main_table(runs, p: Protocol, paper=False) -> Table:
    n = len(p.miou.classes)
    cols = [
        Column(("detection", "mAP"), "mAP"),
        Column(("detection", "NDS"), "NDS"),
        Column(("tracking", "AMOTA"), "AMOTA"),
        Column(("tracking", "IDS"), "IDS", "count"),
        Column(schema.miou_path(schema.miou_name(n)), f"mIoU^{n}"),
        Column(schema.map_occ_path("8"), "mAP_occ^8"),
        Column(schema.map_occ_path("10"), "mAP_occ^10"),
    ]
    if any(r.summary.get("ray") for r in runs):  # scored with --ray
        cols += [Column(("ray", "RayIoU"), "RayIoU"), Column(("ray", "RayPQ"), "RayPQ")]
    return _table("main", "Main results (Table 1 layout)", cols, runs, paper)


def ray_table(runs) -> Table:
    """SparseOcc's ray metrics (score --ray): RayIoU and RayPQ, mean and per distance threshold."""
    cols = [Column(("ray", f"{m}{t}"), f"{m}{t}")
            for m in ("RayIoU", "RayPQ") for t in ("", "@1", "@2", "@4")]
    return _table("ray", "RayIoU / RayPQ (SparseOcc's ray metrics, docs/ray_metrics.md)", cols, runs, False,
                  ["Rays cast from up to 8 lidar origins of the scene's keyframes; no camera mask; "
                   "thresholds on the depth error in metres. RayPQ needs instance GT (sparseocc build-gt)."])


def _ray_rings(run: Run) -> list[dict] | None:
    return (run.summary.get("ray") or {}).get("RayIoU_per_distance_bin")


def ray_distance_table(runs) -> Table:
    """RayIoU and kept rays per BEV distance ring of the GT hits (the rings of the first run that
    has them); a row per run with ray rings."""
    ringed = [r for r in runs if _ray_rings(r)]
    rings = [ring_label(*b["range_m"]) for b in _ray_rings(ringed[0])]
    cols = [Column(("ray", "RayIoU_per_distance_bin", str(i), key), f"{head} {lab}", kind)
            for key, head, kind in (("RayIoU", "RayIoU", "pct"), ("n_rays", "rays", "count"))
            for i, lab in enumerate(rings)]
    notes = [f"{r.name}: its ray block has no distance rings (scored by an older guide-bench)."
             for r in runs if r.summary.get("ray") and r not in ringed]
    for r in ringed:
        own = [ring_label(*b["range_m"]) for b in _ray_rings(r)]
        if own != rings:
            notes.append(f"{r.name}: scored with other rings ({', '.join(own)}); its columns are its rings "
                         "in order, not the headers'.")
    return Table("ray_distance", "RayIoU by BEV distance of the GT hit voxel's centre (guide-bench's rings, "
                 "not SparseOcc's)", cols, _rows(ringed, cols, False),
                 ["A ray counts in the ring of the GT voxel it hits; the rings partition the kept rays, and "
                  "each ring's RayIoU is the whole's formula on its rays.", *notes])


def general_obstacles_table(runs, p: Protocol, paper=False) -> Table:
    cols = [Column(schema.miou_class_path(c), f"{c} mIoU") for c in p.miou.general_classes]
    cols += [Column(schema.miou_path(schema.GENERAL_MIOU), "mean mIoU"),
             Column(schema.map_occ_path("general"), "mAP_occ")]
    return _table("general_obstacles", "General obstacles (Table 2 layout)", cols, runs, paper)


def thresholds_table(runs, p: Protocol, class_set: str, paper=False) -> Table:
    ths = p.occupancy_map.iou_thresholds
    cols = [Column(schema.map_path(class_set, t), f"IoU {t}") for t in ths]
    cols.append(Column(schema.map_occ_path(class_set), "mAP_occ"))
    n = len(p.class_set(class_set))
    title = f"mAP_occ per IoU threshold, {class_set} class set ({n} classes)"
    return _table(f"thresholds_{class_set}", title, cols, runs, paper)


def crowding_table(runs, p: Protocol, paper=False) -> Table:
    levels = ("low", "medium", "high")
    t = p.crowding.iou_threshold
    cols = [Column(schema.crowding_path(lv, schema.crowding_map_name(t)), f"{lv.capitalize()} mAP@{t:g}")
            for lv in levels]
    cols += [Column(schema.crowding_path(lv, "n_samples"), f"{lv.capitalize()} n", "count")
             for lv in levels]
    lo, hi = p.crowding.low_max, p.crowding.high_min
    note = (f"Crowding level of a sample = its number n of evaluation GT instances: low n <= {lo}, "
            f"medium {lo} < n < {hi}, high n >= {hi}.")
    return _table("crowding", f"mAP @ IoU {t:g} by crowding level", cols, runs, paper, [note])


def per_class_occ_tables(runs, p: Protocol) -> list[Table]:
    """AP_occ per class: one table per IoU threshold, classes as columns."""
    out = []
    for t in p.occupancy_map.iou_thresholds:
        cols = [Column(schema.ap_path(c, t), c) for c in p.detection_classes]
        out.append(_table(f"per_class_ap_occ_{t}", f"Per-class AP_occ at IoU {t}", cols, runs, False))
    return out


def per_class_miou_table(runs, p: Protocol) -> Table:
    cols = [Column(schema.miou_class_path(c), c) for c in p.miou.classes]
    return _table("per_class_miou", "Per-class IoU (semantic occupancy, foreground)", cols, runs, False)


def _semantic_runs(runs) -> list[Run]:
    return [r for r in runs if r.summary.get("semantic")]


def _semantic_setting(runs) -> tuple[str, list[str]]:
    """The caption's mask and divisor ("mIoU over 17 classes (free excluded), mask camera") and
    the notes on the runs without Occ3D numbers and on masks that differ."""
    sem = _semantic_runs(runs)
    masks = {r.name: r.summary["semantic"]["protocol"]["mask"] for r in sem}
    divisors = sorted({r.summary["semantic"]["protocol"]["miou_divisor"] for r in sem})
    notes = [f"{r.name}: not scored with --occ3d (no Occ3D numbers)." for r in runs if r not in sem]
    if len(set(masks.values())) == 1:
        mask = f"mask {next(iter(masks.values()))}"
    else:
        mask = "masks differ"
        notes.append("The runs were scored with different masks (" + ", ".join(f"{n}: {m}" for n, m in
                     masks.items()) + "): their numbers do not compare.")
    n = "/".join(str(d) for d in divisors)
    return f"mIoU over {n} classes (free excluded), {mask}", notes


def semantic_table(runs, p: Protocol) -> Table:
    """Occ3D semantic occupancy (score --occ3d): mIoU, geometry IoU, F-score and the IoU of each
    averaged class under its Occ3D name, with the mask and the mean's divisor in the caption."""
    classes = p.occ3d_classes[:p.occ3d_index("free")]
    cols = [Column(("semantic", "mIoU"), "mIoU"), Column(("semantic", "geometry", "IoU"), "geometry IoU"),
            Column(("semantic", "fscore", "F"), "F-score")]
    cols += [Column(("semantic", "IoU_per_class", c), c) for c in classes]
    setting, notes = _semantic_setting(runs)
    t = {f"{v:g}" for r in _semantic_runs(runs)
         for v in r.summary["semantic"]["protocol"]["fscore_thresholds_m"].values()}
    notes = [f"mIoU: Occ3D's Metric_mIoU, one (GT, prediction) confusion matrix summed over the split, "
             f"IoU = TP / (TP + FP + FN) per class, the mean over the {len(classes)} classes shown (free is "
             "in the matrix, so a class predicted on free GT is a false positive, but it is not averaged); "
             "a class without GT and prediction anywhere is – and left out of the mean. Geometry IoU: "
             "occupied (any class but free) against free on the same voxels. F-score: Metric_FScore "
             f"(voxel centres, {'/'.join(sorted(t))} m, the mean over samples). Classes are named by their "
             "Occ3D label id (docs/occ3d_metrics.md: the challenge kit prints some per-class lines under "
             "other names).",
             *notes]
    for r in _semantic_runs(runs):
        nan = r.summary["semantic"].get("nan_classes") or []
        if nan:
            notes.append(f"{r.name}: no GT and no prediction of {', '.join(nan)} anywhere: – and left out "
                         "of its mIoU.")
    return Table("semantic", f"Occ3D semantic occupancy: {setting}", cols, _rows(runs, cols, False), notes)


def semantic_distance_table(runs) -> Table:
    """mIoU and geometry IoU per BEV distance ring (the rings of the first run with Occ3D numbers)."""
    first = _semantic_runs(runs)[0].summary["semantic"]
    rings = [ring_label(*b["range_m"]) for b in first["per_distance_bin"]]
    cols = [Column(("semantic", "per_distance_bin", str(i), *key), f"{head} {lab}")
            for key, head in ((("mIoU",), "mIoU"), (("geometry", "IoU"), "geometry IoU"))
            for i, lab in enumerate(rings)]
    setting, notes = _semantic_setting(runs)
    for r in _semantic_runs(runs):
        own = [ring_label(*b["range_m"]) for b in r.summary["semantic"]["per_distance_bin"]]
        if own != rings:
            notes.append(f"{r.name}: scored with other rings ({', '.join(own)}); its columns are its rings "
                         "in order, not the headers'.")
    return Table("semantic_distance", f"Occ3D mIoU and geometry IoU by BEV distance of the voxel centre: "
                 f"{setting}", cols, _rows(runs, cols, False),
                 ["Each ring has its own confusion matrix; the rings partition the scored voxels.", *notes])


def detection_table(runs, p: Protocol) -> Table:
    cols = [Column(("detection", k), k, "float" if k.startswith("mA") and k != "mAP" else "pct")
            for k in ("mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE")]
    cols += [Column(("detection", "per_class_AP", c), f"AP {c}") for c in p.detection_classes]
    return _table("detection", f"nuScenes detection ({p.detection.eval_config})", cols, runs, False,
                  ["TP errors (mATE ... mAAE) in metres / radians / m/s / 1-acc, as the devkit reports "
                   "them."])


def tracking_table(runs, p: Protocol) -> Table:
    cols = [Column(("tracking", "AMOTA"), "AMOTA"), Column(("tracking", "AMOTP"), "AMOTP (m)", "float"),
            Column(("tracking", "MOTA"), "MOTA"), Column(("tracking", "RECALL"), "Recall"),
            Column(("tracking", "IDS"), "IDS", "count")]
    cols += [Column(("tracking", "per_class", c, "AMOTA"), f"AMOTA {c}")
             for c in p.detection.tracking_classes]
    return _table("tracking", f"nuScenes tracking ({p.detection.tracking_config})", cols, runs, False)


def all_tables(runs: list[Run], protocol: Protocol, paper: bool = False) -> list[Table]:
    p = protocol
    tables = [main_table(runs, p, paper), general_obstacles_table(runs, p, paper)]
    tables += [thresholds_table(runs, p, cs, paper) for cs in p.occupancy_map.class_sets]
    tables += [crowding_table(runs, p, paper), *per_class_occ_tables(runs, p), per_class_miou_table(runs, p)]
    if any(r.summary.get("detection") for r in runs):
        tables.append(detection_table(runs, p))
    if any(r.summary.get("tracking") for r in runs):
        tables.append(tracking_table(runs, p))
    if any(r.summary.get("ray") for r in runs):
        tables.append(ray_table(runs))
    if any(_ray_rings(r) for r in runs):
        tables.append(ray_distance_table(runs))
    if _semantic_runs(runs):
        tables += [semantic_table(runs, p), semantic_distance_table(runs)]
    return tables


# ----------------------------------------------------------------------------- renderers


def format_value(v, kind: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    if kind == "pct":
        return f"{100 * v:.2f}"
    if kind == "count":
        return f"{int(round(v))}"
    return f"{v:.3f}"


def _cell(row: Row, col: Column) -> str:
    text = format_value(row.values.get(col.key), col.kind)
    if col.key in row.ci:
        lo, hi = row.ci[col.key]
        text += f" [{format_value(lo, col.kind)}, {format_value(hi, col.kind)}]"
    return text


def to_markdown(table: Table) -> str:
    head = ["run", *(c.header for c in table.columns)]
    lines = [f"### {table.title}", "", "| " + " | ".join(head) + " |",
             "|" + "|".join(["---"] + ["---:"] * len(table.columns)) + "|"]
    for r in table.rows:
        label = f"{r.label} {REPORTED_MARK}" if r.reported else r.label
        lines.append("| " + " | ".join([label, *(_cell(r, c) for c in table.columns)]) + " |")
    if any(c.kind == "pct" for c in table.columns):
        table_notes = ["Fractions shown x100.", *table.notes]
    else:
        table_notes = list(table.notes)
    for n in table_notes:
        lines += ["", n]
    return "\n".join(lines) + "\n"


def to_csv(table: Table) -> str:
    """Raw values (fractions, not x100), one column per metric plus _lo/_hi for intervals."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    ci_keys = [c.key for c in table.columns if any(c.key in r.ci for r in table.rows)]
    w.writerow(["run", "reported_in_paper", *(c.key for c in table.columns),
                *(f"{k}_{s}" for k in ci_keys for s in ("lo", "hi"))])
    for r in table.rows:
        vals = [_csv_value(r.values.get(c.key), c.kind) for c in table.columns]
        cis = [repr(r.ci[k][i]) if k in r.ci else "" for k in ci_keys for i in (0, 1)]
        w.writerow([r.label, int(r.reported), *vals, *cis])
    return buf.getvalue()


def _csv_value(v, kind: str) -> str:
    """Exact raw value; counts (IDS, sample counts) as integers, not ``109.0``."""
    if v is None:
        return ""
    if kind == "count" and float(v).is_integer():
        return str(int(v))
    return repr(v)


def _finite_or_none(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def to_dict(table: Table) -> dict:
    """Raw values as strict-JSON data (NaN -> None)."""
    return {"name": table.name, "title": table.title,
            "columns": [{"key": c.key, "header": c.header, "kind": c.kind} for c in table.columns],
            "rows": [{"label": r.label, "reported_in_paper": r.reported,
                      "values": {k: _finite_or_none(v) for k, v in r.values.items()},
                      "ci95": {k: list(v) for k, v in r.ci.items()}} for r in table.rows],
            "notes": table.notes}
