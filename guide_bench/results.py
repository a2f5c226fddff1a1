"""Scored runs as pandas DataFrames (docs/api.md).

``load(run_dir)`` (or a list of run directories) reads what `guide-bench score` wrote
(metrics_summary.json, metrics_details.json, metrics_analysis.json, per_sample.csv) and gives
tidy frames, every one with a ``run`` column first, so several runs compare in one frame::

    from guide_bench import results
    r = results.load(["runs/a", "runs/b"])
    r.per_class().pivot_table(index="class", columns="run", values="AP")

Values are raw fractions, as in the files (NaN where a number is undefined). Only the
standard library, numpy and pandas are used: reading results never needs the GT or a model.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from guide_bench.core.errors import UserError
from guide_bench.formats import run_dir
from guide_bench.formats.run_dir import ANALYSIS, DETAILS, PER_SAMPLE, SUMMARY  # noqa: F401 (the run dir's names)
from reports.frames import gt_store_labels, gt_store_sha256, ring_label, summary_frame  # noqa: F401 (public too)


@dataclass(frozen=True)
class RunFiles:
    name: str
    path: Path
    summary: dict
    details: dict | None
    analysis: dict | None


def _run_dir(path) -> Path:
    """The run directory ``path`` names: the directory itself, or the one holding a file of it."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"run directory {p} does not exist")
    d = p if p.is_dir() else p.parent
    if not (d / SUMMARY).exists():
        raise FileNotFoundError(f"{d / SUMMARY} does not exist (run `guide-bench score` first)")
    return d


def load(run_dirs, names=None, mixed_gt: bool = False) -> Results:
    """Results of one run directory, or of several (a list); runs are named by their directory
    (the full path where two names clash) unless ``names`` are given.

    Runs scored on different GT stores do not compare: they are refused (ValueError) unless
    ``mixed_gt``, which appends ``[GT <hash>]`` to every run's name so no frame mixes them silently.
    """
    dirs = [run_dirs] if isinstance(run_dirs, (str, os.PathLike)) else list(run_dirs)
    dirs = [_run_dir(d) for d in dirs]
    if names is None:
        base = [d.name for d in dirs]
        names = [str(d) if base.count(n) > 1 else n for d, n in zip(dirs, base)]
    if len(names) != len(dirs):
        raise UserError(f"{len(names)} names for {len(dirs)} runs")
    runs = []
    for name, d in zip(names, dirs):  # schemas and versions checked by the run directory's reader
        runs.append(RunFiles(str(name), d, run_dir.read(d, SUMMARY), run_dir.read(d, DETAILS, required=False),
                             run_dir.read(d, ANALYSIS, required=False)))
    return Results(runs, mixed_gt)


def _num(x) -> float:
    return float("nan") if x is None else float(x)


def _frame(rows: list[dict], columns: list[str]) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=columns)


class Results:
    """One or more scored runs; every method returns a new DataFrame."""

    def __init__(self, runs: list[RunFiles], mixed_gt: bool = False):
        runs = list(runs)
        labels = gt_store_labels([(r.name, r.summary) for r in runs], mixed_gt)
        self.runs = [r if r.name == n else dataclasses.replace(r, name=n) for r, n in zip(runs, labels)]
        self.mixed_gt = mixed_gt

    def __add__(self, other: Results) -> Results:
        """Both runs' lists (refused if their GT stores differ, unless either allows mixed GT)."""
        return Results(self.runs + other.runs, self.mixed_gt or other.mixed_gt)

    @property
    def names(self) -> list[str]:
        return [r.name for r in self.runs]

    def _with(self, block: str, what: str) -> list[RunFiles]:
        """The runs whose summary has ``block`` (the others are left out of the frame); a
        UserError (a ValueError) in one line when none has it."""
        have = [r for r in self.runs if r.summary.get(block)]
        if not have:
            numbers, how = {
                "occupancy": ("instance occupancy", "a semantic-only run is scored without --gt GT_STORE"),
                "semantic": ("Occ3D semantic", "score with --occ3d DIR, the Occ3D gts tree"),
                "ray": ("RayIoU", "score with --ray")}[block]
            raise UserError(f"{what}: no run has {numbers} numbers ({', '.join(self.names)}; {how})")
        return have

    def _need(self, run: RunFiles, what: str, attr: str):
        data = getattr(run, attr)
        if data is None:
            file = {"details": DETAILS, "analysis": ANALYSIS}[attr]
            how = " without --no-analysis" if attr == "analysis" else ""
            raise FileNotFoundError(f"{run.path / file} does not exist: {what} needs it "
                                    f"(rerun `guide-bench score`{how})")
        return data

    # ------------------------------------------------------------------ headline numbers

    def summary(self) -> pd.DataFrame:
        """One row per run: every number of metrics_summary.json (its occupancy, detection,
        tracking, ray and semantic blocks, eval time, bootstrap settings; not the protocol's
        configuration) as a column named by its dotted path (``occupancy.mAP_occ.10``,
        ``ray.RayIoU``, ``semantic.mIoU``), plus ``<key>_lo`` / ``<key>_hi`` where the run has
        bootstrap intervals, and the ``protocol``, ``gt_store_sha256``, ``predictions_sha256`` and
        ``semantic_mask`` of the run. A semantic-only run has NaN in the occupancy columns."""
        return summary_frame([(r.name, r.summary) for r in self.runs])

    def per_class(self) -> pd.DataFrame:
        """run, class, threshold, AP, npos, n_pred, tp, fp (counts need metrics_details.json)."""
        rows = []
        for r in self._with("occupancy", "per_class()"):
            det = ((r.details or {}).get("occupancy") or {}).get("per_class") or {}
            for c, per_t in r.summary["occupancy"]["AP"].items():
                for t, ap in per_t.items():
                    d = (det.get(c) or {}).get(t) or {}
                    rows.append({"run": r.name, "class": c, "threshold": float(t), "AP": _num(ap),
                                 **{k: d.get(k) for k in ("npos", "n_pred", "tp", "fp")}})
        return _frame(rows, ["run", "class", "threshold", "AP", "npos", "n_pred", "tp", "fp"])

    def per_threshold(self) -> pd.DataFrame:
        """run, class_set, threshold, mAP; and per class set the mAP_occ (mean over thresholds)."""
        rows = []
        for r in self._with("occupancy", "per_threshold()"):
            occ = r.summary["occupancy"]
            for s, per_t in occ["mAP"].items():
                for t, v in per_t.items():
                    rows.append({"run": r.name, "class_set": s, "threshold": float(t), "mAP": _num(v),
                                 "mAP_occ": _num(occ["mAP_occ"][s])})
        return _frame(rows, ["run", "class_set", "threshold", "mAP", "mAP_occ"])

    # ------------------------------------------------------------------ Occ3D semantic (score --occ3d)

    def semantic(self, per_class: bool = False) -> pd.DataFrame:
        """The Occ3D semantic numbers of the runs scored with --occ3d (docs/occ3d_metrics.md).

        Default: run, mask, n_samples, mIoU (the mean over ``miou_divisor`` = 17 classes, free
        excluded), miou_divisor, IoU_free, geometry_IoU, precision, recall (occupied = not free),
        F, accuracy, completeness (the F-score). ``per_class``: run, class (the Occ3D name of the
        label id), class_id, IoU, one row per averaged class in id order (free is not a row)."""
        rows = []
        for r in self._with("semantic", "semantic()"):
            sem = r.summary["semantic"]
            proto = sem["protocol"]
            if per_class:
                rows += [{"run": r.name, "class": c, "class_id": proto["classes"].index(c), "IoU": _num(v)}
                         for c, v in sem["IoU_per_class"].items()]
                continue
            geo, fs = sem["geometry"], sem["fscore"]
            rows.append({"run": r.name, "mask": proto["mask"], "n_samples": sem["n_samples"],
                         "mIoU": _num(sem["mIoU"]), "miou_divisor": proto["miou_divisor"],
                         "IoU_free": _num(sem["IoU_free"]), "geometry_IoU": _num(geo["IoU"]),
                         "precision": _num(geo["precision"]), "recall": _num(geo["recall"]),
                         **{k: _num(fs[k]) for k in SEMANTIC_FSCORE}})
        cols = (["run", "class", "class_id", "IoU"] if per_class else
                ["run", "mask", "n_samples", "mIoU", "miou_divisor", "IoU_free", "geometry_IoU", "precision",
                 "recall", *SEMANTIC_FSCORE])
        return _frame(rows, cols)

    def semantic_bins(self, per_class: bool = False) -> pd.DataFrame:
        """The Occ3D numbers per BEV distance ring of the voxel centres (runs scored with --occ3d).

        Default: run, range (ordered labels ``0-20 m`` ... ``>=40 m``), range_lo, range_hi (m;
        inf for the last ring), n_voxels, mIoU, geometry_IoU, precision, recall. ``per_class``:
        run, range, class, IoU."""
        rows = []
        for r in self._with("semantic", "semantic_bins()"):
            for b in r.summary["semantic"]["per_distance_bin"]:
                ring = _ring(b)
                if per_class:
                    rows += [{"run": r.name, "range": ring["range"], "class": c, "IoU": _num(v)}
                             for c, v in b["IoU_per_class"].items()]
                    continue
                geo = b["geometry"]
                rows.append({"run": r.name, **ring, "n_voxels": b["n_voxels"],
                             "mIoU": _num(b["mIoU"]), "geometry_IoU": _num(geo["IoU"]),
                             "precision": _num(geo["precision"]), "recall": _num(geo["recall"])})
        cols = (["run", "range", "class", "IoU"] if per_class else
                ["run", "range", "range_lo", "range_hi", "n_voxels", "mIoU", "geometry_IoU", "precision",
                 "recall"])
        return _ordered_rings(_frame(rows, cols))

    def semantic_per_sample(self) -> pd.DataFrame:
        """run, sample, F, accuracy, completeness, mIoU_sample (the mean of the sample's own class
        IoUs; the split's mIoU is a ratio of sums, not their mean), geometry_IoU, n_voxels (the
        scored voxels), from metrics_details.json, in the order scored."""
        frames = []
        for r in self._with("semantic", "semantic_per_sample()"):
            ps = pd.DataFrame(self._semantic_details(r, "semantic_per_sample()")["per_sample"])
            ps = ps.rename(columns={"token": "sample"})
            ps.insert(0, "run", r.name)
            frames.append(ps[SEMANTIC_PER_SAMPLE])
        return pd.concat(frames, ignore_index=True)

    def semantic_confusion(self, run: str | None = None) -> pd.DataFrame:
        """The Occ3D confusion matrix of one run (``run``: its name; default the only run scored
        with --occ3d): voxel counts, rows the GT class, columns the predicted class, both by
        Occ3D name in label-id order, free last (metrics_details.json)."""
        have = self._with("semantic", "semantic_confusion()")
        if run is None and len(have) > 1:
            raise UserError(f"semantic_confusion(): {len(have)} runs have Occ3D numbers "
                             f"({', '.join(r.name for r in have)}); name one with run=")
        pick = have[0] if run is None else next((r for r in have if r.name == run), None)
        if pick is None:
            raise UserError(f"semantic_confusion(run={run!r}): runs with Occ3D numbers are "
                             f"{[r.name for r in have]}")
        d = self._semantic_details(pick, "semantic_confusion()")
        names = pd.Index(d["classes"])
        return pd.DataFrame(d["confusion"], index=names.rename("gt"), columns=names.rename("pred"))

    def _semantic_details(self, run: RunFiles, what: str) -> dict:
        d = self._need(run, what, "details").get("semantic")
        if not d:
            raise UserError(f"{run.path / DETAILS}: no 'semantic' block though the summary has one "
                             "(rerun `guide-bench score`)")
        return d

    # ------------------------------------------------------------------ SparseOcc's ray metrics (score --ray)

    def ray_bins(self) -> pd.DataFrame:
        """RayIoU per BEV distance ring of the rays' GT hit voxel centres (runs scored with --ray;
        docs/ray_metrics.md): run, range (ordered labels as in semantic_bins()), range_lo,
        range_hi, n_rays (the kept rays of the ring), RayIoU and RayIoU@<t> per depth threshold.
        Runs whose ray block has no rings (scored by an older guide-bench) are left out."""
        have = [r for r in self._with("ray", "ray_bins()") if "RayIoU_per_distance_bin" in r.summary["ray"]]
        if not have:
            raise UserError(f"ray_bins(): no run has RayIoU per distance ring ({', '.join(self.names)}; "
                             "scored by an older guide-bench: score with --ray again)")
        rows = [{"run": r.name, **_ring(b), "n_rays": b["n_rays"],
                 **{k: _num(v) for k, v in b.items() if k.startswith("RayIoU")}}
                for r in have for b in r.summary["ray"]["RayIoU_per_distance_bin"]]
        thresholds = dict.fromkeys(k for row in rows for k in row if k.startswith("RayIoU@"))
        return _ordered_rings(_frame(rows, ["run", "range", "range_lo", "range_hi", "n_rays", "RayIoU",
                                            *thresholds]))

    # ------------------------------------------------------------------ analysis

    def per_sample(self) -> pd.DataFrame:
        """run, sample, threshold, n_gt, crowding_level, n_pred, tp, fp, fn, mIoU voxel counts,
        miou_contribution, and the error types (per_sample.csv)."""
        frames = []
        for r in self._with("occupancy", "per_sample()"):
            path = r.path / PER_SAMPLE
            if not path.exists():
                raise FileNotFoundError(f"{path} does not exist "
                                        "(rerun `guide-bench score` without --no-analysis)")
            df = pd.read_csv(path, dtype={"sample": str, "crowding_level": str}, float_precision="round_trip")
            df.insert(0, "run", r.name)
            frames.append(df)
        return pd.concat(frames, ignore_index=True)

    def errors(self, per_class: bool = False) -> pd.DataFrame:
        """Error breakdown. Default: run, class_set, type, count@t (summed over the set's
        classes), dmAP@t (mAP_t gain of the type's oracle) and dmAP_occ (mAP_occ gain).
        ``per_class``: run, class, threshold, type, count, AP, AP_fixed, dAP."""
        rows = []
        for r in self._with("occupancy", "errors()"):
            e = self._need(r, "errors()", "analysis")["errors"]
            sets = r.summary["protocol"]["occupancy_map"]["class_sets"]
            ths = list(e["counts"])
            if per_class:
                for t in ths:
                    for c, counts in e["counts"][t].items():
                        for typ in e["oracles"]:
                            ap, fixed = _num(e["AP"][c][t]), _num(e["AP_fixed"][typ][c][t])
                            rows.append({"run": r.name, "class": c, "threshold": float(t), "type": typ,
                                         "count": _count(counts, typ),
                                         "AP": ap, "AP_fixed": fixed, "dAP": fixed - ap})
                continue
            for s, names in sets.items():
                for typ in e["oracles"]:
                    row = {"run": r.name, "class_set": s, "type": typ}
                    for t in ths:
                        row[f"count@{t}"] = sum(_count(e["counts"][t][c], typ) for c in names)
                    for t in ths:
                        row[f"dmAP@{t}"] = _num(e["dmAP"][typ][s][t])
                    row["dmAP_occ"] = _num(e["dmAP_occ"][typ][s])
                    rows.append(row)
        return pd.DataFrame(rows)

    def bins(self, by: str = "distance", class_set: str = "10", per_class: bool = False) -> pd.DataFrame:
        """Breakdown by a GT property (distance, size, visibility, class, crowding).

        Default: run, bin, npos, n_pred, mAP@t per threshold and mAP_occ over ``class_set``.
        ``per_class``: run, bin, class, threshold, AP, npos, n_pred, tp."""
        rows = []
        for r in self._with("occupancy", "bins()"):
            b = self._need(r, "bins()", "analysis")["breakdowns"]
            if by not in b:
                raise UserError(f"bins(by={by!r}): known properties are {sorted(b)}")
            for lab in b[by]["labels"]:
                d = b[by]["bins"][lab]
                if per_class:
                    for c, per_t in d["per_class"].items():
                        for t, v in per_t.items():
                            rows.append({"run": r.name, "bin": lab, "class": c, "threshold": float(t),
                                         "AP": _num(v["AP"]), "npos": v["npos"], "n_pred": v["n_pred"],
                                         "tp": v["tp"]})
                    continue
                row = {"run": r.name, "bin": lab, "npos": d["npos"], "n_pred": d["n_pred"]}
                row.update({f"mAP@{t}": _num(v) for t, v in d["mAP"][class_set].items()})
                row["mAP_occ"] = _num(d["mAP_occ"][class_set])
                rows.append(row)
        df = pd.DataFrame(rows)
        if len(df):
            df["bin"] = pd.Categorical(df["bin"], categories=_bin_order(self.runs, by), ordered=True)
        return df

    def bin_pr(self, by: str = "distance", class_set: str = "10") -> pd.DataFrame:
        """run, bin, threshold, recall, precision: the class-mean interpolated PR curve per bin."""
        rows = []
        for r in self._with("occupancy", "bin_pr()"):
            b = self._need(r, "bin_pr()", "analysis")["breakdowns"][by]
            for lab in b["labels"]:
                for t, curve in b["bins"][lab]["mean_precision"][class_set].items():
                    rows += [{"run": r.name, "bin": lab, "threshold": float(t), "recall": rc,
                              "precision": _num(p)} for rc, p in zip(b["recall"], curve)]
        return pd.DataFrame(rows, columns=["run", "bin", "threshold", "recall", "precision"])

    def worst_samples(self) -> pd.DataFrame:
        """The per-sample rows (at the crowding threshold) of each run's worst samples, worst first."""
        runs = self._with("occupancy", "worst_samples()")
        ps = self.per_sample()
        frames = []
        for r in runs:
            w = self._need(r, "worst_samples()", "analysis")["worst_samples"]
            sub = ps[(ps["run"] == r.name) & (ps["threshold"].sub(w["threshold"]).abs() < 1e-9)]
            sub = sub.set_index("sample").loc[w["samples"]].reset_index()
            sub.insert(1, "rank", range(1, len(sub) + 1))
            frames.append(sub[["run", "rank", *[c for c in sub.columns if c not in ("run", "rank")]]])
        return pd.concat(frames, ignore_index=True)

    # ------------------------------------------------------------------ pictures

    def show(self, sample, ax=None, gt=None, predictions=None, threshold=None):
        """Draw the bird's-eye panel of one sample of a one-run Results into ``ax`` (a new
        figure when None) and return the axis: voxels by outcome (TP, FP, missed GT) at IoU >
        ``threshold`` (default the protocol's crowding threshold), GT outlines, labels, rings.
        ``sample``: a token or a position in the GT store; ``gt`` / ``predictions`` default to
        the files the run was scored on (docs/api.md; reports/show.py)."""
        from reports import show as show_mod

        if len(self.runs) != 1:
            raise UserError(f"show() draws one run; this Results holds {len(self.runs)} (index it: "
                             "results.load(run).show(...))")
        run = self._with("occupancy", "show()")[0]
        view, _, _ = show_mod.load_view(run.path, run.summary, sample, gt, predictions, threshold)
        if ax is None:
            import matplotlib.pyplot as plt

            _, ax = plt.subplots(figsize=(8, 7))
        show_mod.draw_bev(ax, view, f"{run.name}: sample {view.token} ({view.scene}) at IoU > "
                                    f"{view.match.threshold:g}")
        return ax

    # ------------------------------------------------------------------ devkit

    def detection(self, per_class: bool = False) -> pd.DataFrame:
        """nuScenes detection: run, mAP, NDS, mATE..mAAE; ``per_class``: run, class, AP and TP errors."""
        return self._devkit("detection", per_class)

    def tracking(self, per_class: bool = False) -> pd.DataFrame:
        """nuScenes tracking: run, AMOTA, AMOTP, ...; ``per_class``: run, class and its metrics."""
        return self._devkit("tracking", per_class)

    def _devkit(self, block: str, per_class: bool) -> pd.DataFrame:
        rows = []
        for r in self.runs:
            d = r.summary.get(block)
            if not d:
                continue
            if not per_class:
                rows.append({"run": r.name, **{k: _num(v) for k, v in d.items()
                                               if isinstance(v, (int, float)) or v is None}})
                continue
            if block == "detection":
                for c, ap in d["per_class_AP"].items():
                    errs = (d.get("per_class_tp_errors") or {}).get(c) or {}
                    rows.append({"run": r.name, "class": c, "AP": _num(ap),
                                 **{k: _num(v) for k, v in errs.items()}})
            else:
                for c, m in d["per_class"].items():
                    rows.append({"run": r.name, "class": c, **{k: _num(v) for k, v in m.items()}})
        return pd.DataFrame(rows)


SEMANTIC_FSCORE = ("F", "accuracy", "completeness")
SEMANTIC_PER_SAMPLE = ["run", "sample", "F", "accuracy", "completeness", "mIoU_sample", "geometry_IoU",
                       "n_voxels"]


def _ring(b: dict) -> dict:
    """A distance ring's label and edges (m; inf for the last ring's upper edge)."""
    lo, hi = b["range_m"]
    return {"range": ring_label(lo, hi), "range_lo": float(lo),
            "range_hi": float("inf") if hi is None else float(hi)}


def _ordered_rings(df: pd.DataFrame) -> pd.DataFrame:
    order = list(dict.fromkeys(df["range"]))  # every run's rings, in their order
    df["range"] = pd.Categorical(df["range"], categories=order, ordered=True)
    return df


def _count(counts: dict, typ: str) -> int:
    """Errors of a type; "false_positives": all of them but the tp and missed entries."""
    if typ == "false_positives":
        return sum(v for k, v in counts.items() if k not in ("tp", "missed"))
    return counts[typ]


def _bin_order(runs, by) -> list[str]:
    out = []
    for r in runs:
        for lab in (r.analysis or {}).get("breakdowns", {}).get(by, {}).get("labels", []):
            if lab not in out:
                out.append(lab)
    return out
