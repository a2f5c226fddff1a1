"""score -> metrics_analysis.json / per_sample.csv -> guide_bench.results frames -> report section."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pandas as pd
import pytest

from guide_bench import results
from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import write_gt_store
from guide_bench.formats.predictions import PredictionWriter
from tests.metrics_helpers import SHAPE, random_case

P = load_protocol()


def _boxes_from_voxels(store):
    """Axis-aligned boxes around each GT's voxels (metres), so distances and visibility vary."""
    boxes = np.zeros((len(store.inst_label), 7))
    for n in range(len(store.inst_label)):
        v = store.voxels(n)
        if not len(v):
            boxes[n] = [0, 0, 0, 0.1, 0.1, 0.1, 0]
            continue
        xyz = np.stack(np.unravel_index(v, SHAPE), 1)
        origin = np.asarray(P.grid.range_min)
        lo, hi = origin + xyz.min(0) * 0.4, origin + (xyz.max(0) + 1) * 0.4
        c, size = (lo + hi) / 2, hi - lo - 0.01
        boxes[n] = [c[0], c[1], c[2], size[0], size[1], size[2], 0.0]
    return dataclasses.replace(store, inst_box=boxes)


def _write_preds(path, preds):
    with PredictionWriter(path, P) as w:
        for token, plist in preds.items():
            w.add(token, [x[0] for x in plist], [x[1] for x in plist], [x[2] for x in plist])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("analysis")
    store, preds = random_case(7, n_samples=10)
    store = _boxes_from_voxels(store)
    write_gt_store(d / "gt" / "gt_store_test.npz", store)
    _write_preds(d / "a.pkl", preds)
    half = {t: [(lab, s, v[: len(v) // 2]) for lab, s, v in pl] for t, pl in preds.items()}
    _write_preds(d / "b.pkl", half)
    for name in ("a", "b"):
        assert main(["score", str(d / f"{name}.pkl"), "--gt", str(d / "gt"), "--out", str(d / "runs" / name),
                     "--no-progress"]) == 0
    assert main(["score", str(d / "a.pkl"), "--gt", str(d / "gt"), "--out", str(d / "runs" / "plain"),
                 "--no-progress", "--no-analysis"]) == 0
    return d, store


def test_analysis_leaves_the_summary_and_details_unchanged(runs):
    d, _ = runs
    for f in ("metrics_summary.json", "metrics_details.json"):
        a, b = (json.loads((d / "runs" / r / f).read_text()) for r in ("a", "plain"))
        a.pop("eval_time_s", None), b.pop("eval_time_s", None)
        assert a == b
    assert not (d / "runs" / "plain" / "metrics_analysis.json").exists()


def test_one_walk_on_threads_equals_separate_passes(runs, tmp_path):
    # score's walk feeds occupancy and analysis from one read per sample, on 2 threads in chunks;
    # the separate single-threaded passes must give the same files byte for byte
    from guide_bench.formats.gt_store import read_gt_store
    from guide_bench.formats.predictions import read_predictions
    from metrics import accumulate
    from metrics.analysis import accumulate_analysis
    from metrics.analysis_output import build_analysis, write_analysis

    d, _ = runs
    store = read_gt_store(d / "gt" / "gt_store_test.npz")
    preds = read_predictions(d / "a.pkl", P)
    stats = accumulate(store, preds, P)
    analysis = accumulate_analysis(store, preds, P)
    write_analysis(tmp_path, *build_analysis(stats, analysis, P, store.sample_token))
    for f in ("metrics_analysis.json", "per_sample.csv"):
        assert (tmp_path / f).read_bytes() == (d / "runs" / "a" / f).read_bytes()


def test_an_error_in_a_walk_thread_reaches_the_caller():
    from guide_bench.core.walk import walk

    class Acc:
        def update(self, sample):
            if sample == 7:
                raise ValueError(f"bad sample {sample}")

        def merge(self, other):
            return self

    with pytest.raises(ValueError, match="bad sample 7"):
        walk(20, lambda i: i, [Acc], threads=2, progress=False)


def test_the_walk_reads_each_sample_once_and_merges_chunks_in_order():
    from guide_bench.core.walk import walk

    reads = []

    class Seen:
        def __init__(self):
            self.items = []

        def update(self, sample):
            self.items.append(sample)

        def merge(self, other):
            out = Seen()
            out.items = self.items + other.items
            return out

    a, b = walk(50, lambda i: reads.append(i) or i, [Seen, Seen], threads=2, progress=False)
    assert sorted(reads) == list(range(50))  # one read per sample, however many families
    assert a.items == b.items == list(range(50))  # chunks merged in sample order


def test_frames_agree_with_the_summary(runs):
    d, store = runs
    r = results.load([d / "runs" / "a", d / "runs" / "b"])
    assert r.names == ["a", "b"]
    pc = r.per_class()
    s = json.loads((d / "runs" / "a" / "metrics_summary.json").read_text())["occupancy"]
    car = pc[(pc.run == "a") & (pc["class"] == "car") & (pc.threshold == 0.2)].iloc[0]
    assert car.AP == s["AP"]["car"]["0.2"] and car.tp + car.fp == car.n_pred
    pt = r.per_threshold()
    assert pt[(pt.run == "a") & (pt.class_set == "10")]["mAP_occ"].iloc[0] == s["mAP_occ"]["10"]
    summ = r.summary()
    assert summ.set_index("run").loc["a", "occupancy.mAP_occ.10"] == s["mAP_occ"]["10"]
    ps = r.per_sample()
    assert len(ps) == 2 * store.n_samples * 3 and set(ps.run) == {"a", "b"}
    assert (ps.tp + ps.fn == ps.n_gt).all() and (ps.tp + ps.fp == ps.n_pred).all()
    e = r.errors()
    assert set(e.type) >= {"classification", "localisation", "both", "duplicate", "background", "missed"}
    row = e[(e.run == "a") & (e.class_set == "10") & (e.type == "missed")].iloc[0]
    assert row["count@0.1"] == ps[(ps.run == "a") & (ps.threshold == 0.1)].fn.sum()
    fp = e[(e.run == "a") & (e.class_set == "10") & (e.type == "false_positives")].iloc[0]
    assert fp["count@0.3"] == ps[(ps.run == "a") & (ps.threshold == 0.3)].fp.sum()  # all 10 classes in set 10
    epc = r.errors(per_class=True)
    sub = epc[(epc.run == "a") & (epc["class"] == "car") & (epc.threshold == 0.1)
              & (epc.type == "background")]
    assert sub.iloc[0].AP == s["AP"]["car"]["0.1"]
    b = r.bins("distance")
    assert list(b["bin"].cat.categories) == ["0-10 m", "10-20 m", "20-30 m", "30-40 m", ">=40 m"]
    assert b.groupby("run").npos.sum().tolist() == [len(store.inst_label)] * 2 or \
        b.groupby("run").npos.sum().max() <= len(store.inst_label)
    cr = r.bins("crowding")
    lvl = cr[(cr.run == "a")].set_index("bin")
    for level, v in s["crowding"].items():
        got = lvl.loc[level, "mAP@0.1"]
        assert (v["mAP_0.1"] is None and math.isnan(got)) or got == v["mAP_0.1"]
    cls = r.bins("class", per_class=True)
    x = cls[(cls.run == "a") & (cls.bin == "car") & (cls["class"] == "car") & (cls.threshold == 0.3)]
    assert x.iloc[0].AP == s["AP"]["car"]["0.3"]
    pr = r.bin_pr("size")
    assert set(pr.columns) == {"run", "bin", "threshold", "recall", "precision"} and len(pr)
    w = r.worst_samples()
    assert list(w[w.run == "a"]["rank"]) == [1, 2, 3, 4, 5]
    err = (w.fp + w.fn)[w.run == "a"].tolist()
    assert err == sorted(err, reverse=True)
    assert r.detection().empty and r.tracking().empty  # scored without --nusc
    with pytest.raises(ValueError, match="known properties"):
        r.bins("colour")
    with pytest.raises(FileNotFoundError, match="no-analysis"):
        results.load(d / "runs" / "plain").errors()


def test_report_has_the_analysis_section(runs, capsys):
    d, _ = runs
    out = d / "rep"
    assert main(["report", str(d / "runs" / "a"), str(d / "runs" / "b"), "--out", str(out),
                 "--gt", str(d / "gt"), "--predictions", str(d / "a.pkl")]) == 0
    md = (out / "report.md").read_text()
    assert "## Why AP is lost" in md
    for png in ("errors.png", "ap_by_distance.png", "pr_bins_a.png", "pr_bins_b.png", "bev_worst_1.png",
                "bev_worst_5.png"):
        assert (out / "plots" / png).read_bytes()[:4] == b"\x89PNG" and f"plots/{png}" in md
    for name in ("errors", "bins_distance", "bins_size", "bins_visibility", "bins_crowding", "worst_samples"):
        assert (out / "tables" / f"{name}.md").exists()
        csv = pd.read_csv(out / "tables" / f"{name}.csv")
        assert set(csv.run) <= {"a", "b"} and len(csv)
    e = pd.read_csv(out / "tables" / "errors.csv", float_precision="round_trip")
    frame = results.load(d / "runs" / "a").errors()
    frame = frame[frame.class_set == "10"]
    got = e[e.run == "a"].set_index("type")["dmAP_occ"]
    assert np.allclose(got.loc[frame.type].to_numpy(), frame.dmAP_occ.to_numpy(), equal_nan=True, rtol=0,
                       atol=0)


def numeric_leaves(node, prefix=""):
    """(dotted path, value) of every number and null in a JSON tree, list items by index."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from numeric_leaves(v, f"{prefix}.{k}" if prefix else k)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from numeric_leaves(v, f"{prefix}.{i}")
    elif node is None or isinstance(node, (int, float)) and not isinstance(node, bool):
        yield prefix, node


# the protocol's configuration and the Occ3D blocks' choices: not numbers of the run, no columns
CONFIGURATION = ("protocol.", "semantic.protocol.", "panoptic.protocol.")


def assert_every_number_reaches_the_frame(run_dir):
    """Every number of the run's metrics_summary.json outside the protocol's configuration is a
    column of results.load(run).summary() with the same value; intervals as _lo/_hi; and the GT
    store's hash is there."""
    s = json.loads((run_dir / "metrics_summary.json").read_text())
    row = results.load(run_dir).summary().iloc[0]
    n = 0
    for path, v in numeric_leaves(s):
        if path.startswith(CONFIGURATION) or (v is None and "." not in path):  # a block not computed
            continue
        if path.startswith("bootstrap.ci95."):
            if v is None:  # no interval (every replicate NaN): no column, asserted below
                continue
            key, i = path[len("bootstrap.ci95."):].rsplit(".", 1)
            path = f"{key}_{('lo', 'hi')[int(i)]}"
        assert path in row.index, path
        assert row[path] == v or (v is None and math.isnan(row[path])), path
        n += 1
    assert row["gt_store_sha256"] == s["inputs"]["gt_store"]["sha256"]
    assert row["predictions_sha256"] == s["inputs"]["predictions"]["sha256"]
    return n


def test_every_number_of_the_summary_reaches_the_frame(runs, tmp_path):
    d, _ = runs
    assert assert_every_number_reaches_the_frame(d / "runs" / "a") > 60
    # with a bootstrap and a ray block as score --bootstrap --ray writes them
    s = json.loads((d / "runs" / "a" / "metrics_summary.json").read_text())
    s["bootstrap"] = {"n": 20, "seed": 3, "unit": "scene", "n_scenes": 4,
                      "ci95": {"occupancy.mAP_occ.10": [0.125, 0.5], "occupancy.miou.general": None}}
    s["ray"] = {"n_samples": 10, "n_origins": 31, "n_rays_cast": 1000, "n_rays_kept": 900,
                "thresholds_m": [1, 2, 4], "RayIoU": 0.25, "RayIoU@1": 0.125, "RayIoU@2": 0.25,
                "RayIoU@4": 0.375, "RayIoU_per_class": {"car": {"1": 0.5, "2": None, "4": 0.75}},
                "ray_counts": {"car": {"gt": 7, "pred": 9, "tp": {"1": 3, "2": 4, "4": 5}}},
                "RayPQ": 0.0625, "RayPQ@1": 0.03125, "RayPQ@2": 0.0625, "RayPQ@4": 0.09375,
                "RayPQ_per_class": {"car": {"1": {"PQ": 0.5, "SQ": 0.625, "RQ": 0.8, "TP": 2, "FP": 1,
                                                  "FN": 0}}},
                "predictions": "painted instances over free space"}
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics_summary.json").write_text(json.dumps(s))
    assert assert_every_number_reaches_the_frame(tmp_path / "r") > 90
    row = results.load(tmp_path / "r").summary().iloc[0]
    assert (row["ray.RayIoU"], row["ray.RayPQ@4"]) == (0.25, 0.09375)
    assert math.isnan(row["ray.RayIoU_per_class.car.2"])  # null -> NaN
    assert (row["occupancy.mAP_occ.10_lo"], row["occupancy.mAP_occ.10_hi"]) == (0.125, 0.5)
    assert "occupancy.miou.general_lo" not in row.index  # no interval: no column


def test_load_names_the_missing_path(tmp_path):
    missing = tmp_path / "missing" / "dir"
    with pytest.raises(FileNotFoundError, match=f"^run directory {missing} does not exist$"):
        results.load(tmp_path / "missing" / "dir")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty/metrics_summary.json does not exist"):
        results.load(tmp_path / "empty")


def test_load_refuses_runs_on_different_gt_stores_or_marks_them(runs, tmp_path):
    d, _ = runs
    s = json.loads((d / "runs" / "a" / "metrics_summary.json").read_text())
    other = dict(s, inputs=dict(s["inputs"], gt_store={"path": "x", "sha256": "f" * 64}))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "metrics_summary.json").write_text(json.dumps(other))
    mine = s["inputs"]["gt_store"]["sha256"][:8]
    with pytest.raises(ValueError, match=f"different GT stores: a \\(GT store {mine}, 10 samples\\), "
                                         "other \\(GT store ffffffff, 10 samples\\)"):
        results.load([d / "runs" / "a", tmp_path / "other"])
    with pytest.raises(ValueError, match="different GT stores"):
        results.load(d / "runs" / "a") + results.load(tmp_path / "other")
    r = results.load([d / "runs" / "a", tmp_path / "other"], mixed_gt=True)
    assert r.names == [f"a [GT {mine}]", "other [GT ffffffff]"]
    assert list(r.summary().gt_store_sha256) == [s["inputs"]["gt_store"]["sha256"], "f" * 64]
    assert (r + results.load(d / "runs" / "b")).names == [f"a [GT {mine}]", "other [GT ffffffff]",
                                                          f"b [GT {mine}]"]
    # the same store: nothing marked
    assert results.load([d / "runs" / "a", d / "runs" / "b"]).names == ["a", "b"]
