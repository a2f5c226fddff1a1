"""Report tables, renderers, plots and the report command, on hand-made summaries."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import GTStore
from reports import plots, tables
from reports.paper import PAPER_ROWS
from reports.report import bev_sample_from
from reports.tables import Run

P = load_protocol()
THS = [f"{t:g}" for t in P.occupancy_map.iou_thresholds]


def summary(seed=0, boxes=True, bootstrap=True):
    """A metrics_summary.json as score writes it; AP values chosen so means are checkable."""
    rng = np.random.default_rng(seed)
    AP = {c: {t: float(rng.uniform(0.1, 0.6)) for t in THS} for c in P.detection_classes}
    AP["bus"] = {t: None for t in THS}  # a class without GT
    mAP = {cs: {t: float(np.mean([AP[c][t] for c in cl if AP[c][t] is not None])) for t in THS}
           for cs, cl in P.occupancy_map.class_sets.items()}
    occ = {"mAP_occ": {cs: float(np.mean(list(v.values()))) for cs, v in mAP.items()}, "mAP": mAP, "AP": AP,
           "classes_without_gt": ["bus"],
           "miou": {"mIoU_10": 0.2539, "general": 0.3, "per_class": {c: 0.1 + 0.05 * i for i, c in
                                                                      enumerate(P.detection_classes)}},
           "crowding": {"low": {"n_samples": 10, "mAP_0.1": 0.3}, "medium": {"n_samples": 5, "mAP_0.1": 0.28},
                        "high": {"n_samples": 0, "mAP_0.1": None}}}
    s = {"schema": "guide-bench-metrics-summary", "schema_version": 1, "toolkit_version": "0.1.0",
         "protocol": {"name": "guide-occ-v1"}, "inputs": {}, "voxel_size": 0.4, "n_samples": 15,
         "occupancy": occ, "detection": None, "tracking": None, "bootstrap": None}
    if boxes:
        s["detection"] = {"mAP": 0.4, "NDS": 0.5, "mATE": 0.6, "mASE": 0.3, "mAOE": 0.5, "mAVE": 0.9,
                          "mAAE": 0.2, "per_class_AP": {c: 0.3 for c in P.detection_classes},
                          "classes_without_gt": ["bus"]}
        s["tracking"] = {"AMOTA": 0.39, "AMOTP": 1.2, "MOTA": 0.35, "RECALL": 0.5, "IDS": 516,
                         "per_class": {c: {"AMOTA": 0.3} for c in P.detection.tracking_classes}}
    if bootstrap:
        s["bootstrap"] = {"n": 200, "seed": 0, "ci95": {"occupancy.mAP_occ.10": [0.2, 0.3]}}
    return s


def details():
    rec = np.linspace(0, 1, 101)
    per = {c: {t: {"recall": rec.tolist(), "precision": np.clip(1 - rec * (1 + k), 0, 1).tolist(),
                   "AP": 0.5 / (1 + k), "npos": 40} for k, t in enumerate(THS)} for c in P.detection_classes}
    per["bus"] = {t: {"npos": 0, "AP": None, "recall": None, "precision": None} for t in THS}
    return {"schema": "guide-bench-metrics-details", "schema_version": 1, "occupancy": {"per_class": per}}


def test_main_table_values_raw_and_rendered_x100():
    runs = [Run("a", summary(0)), Run("b", summary(1, boxes=False, bootstrap=False))]
    t = tables.main_table(runs, P, paper=True)
    s0 = runs[0].summary
    assert t.value("a", "occupancy.mAP_occ.10") == s0["occupancy"]["mAP_occ"]["10"]  # raw, not x100
    assert t.value("b", "detection.mAP") is None
    md = tables.to_markdown(t)
    a_row = next(line for line in md.splitlines() if line.startswith("| a |"))
    cells = [c.strip() for c in a_row.strip("|").split("|")]
    assert cells[1:5] == ["40.00", "50.00", "39.00", "516"]  # mAP, NDS, AMOTA x100; IDS a count
    lo, hi = 0.2, 0.3
    assert cells[7] == f"{100 * s0['occupancy']['mAP_occ']['10']:.2f} [{100 * lo:.2f}, {100 * hi:.2f}]"
    b_row = next(line for line in md.splitlines() if line.startswith("| b |"))
    assert b_row.count("–") == 4  # no boxes: mAP, NDS, AMOTA, IDS not available
    # the paper's rows are marked and explained
    assert "| GUIDE † | 41.00 | 51.80 | 39.40 | 516 | 25.39 | 21.61 | 22.81 |" in md
    assert "reported in the paper" in md
    assert "no GT for bus" in md


def test_csv_is_raw_with_interval_columns():
    t = tables.main_table([Run("a", summary(0))], P, paper=True)
    rows = list(csv.DictReader(io.StringIO(tables.to_csv(t))))
    assert rows[0]["run"] == "a" and rows[0]["reported_in_paper"] == "0"
    assert float(rows[0]["occupancy.miou.mIoU_10"]) == 0.2539
    assert float(rows[0]["occupancy.mAP_occ.10_lo"]) == 0.2
    guide = next(r for r in rows if r["run"] == "GUIDE")
    assert guide["reported_in_paper"] == "1" and float(guide["tracking.IDS"]) == 516


def test_thresholds_and_paper_appendix_rows():
    runs = [Run("a", summary(0))]
    t = tables.thresholds_table(runs, P, "8", paper=True)
    assert [c.header for c in t.columns] == ["IoU 0.1", "IoU 0.2", "IoU 0.3", "mAP_occ"]
    assert t.value("a", "occupancy.mAP.8.0.2") == runs[0].summary["occupancy"]["mAP"]["8"]["0.2"]
    assert t.value("SparseOcc", "occupancy.mAP.8.0.3") == 0.0740
    # the paper's mAP_occ^8 is the mean of its three thresholds (section 8 is self-consistent)
    g = PAPER_ROWS["GUIDE"]
    mean8 = np.mean([g[f"occupancy.mAP.8.{t}"] for t in THS])
    assert mean8 == pytest.approx(g["occupancy.mAP_occ.8"], abs=5e-5)


def test_every_table_renders_and_runs_are_rows():
    runs = [Run("a", summary(0)), Run("b", summary(1))]
    all_t = tables.all_tables(runs, P, paper=False)
    names = {t.name for t in all_t}
    assert {"main", "general_obstacles", "thresholds_10", "thresholds_8", "thresholds_general", "crowding",
            "per_class_miou", "detection", "tracking"} <= names
    for t in all_t:
        assert [r.label for r in t.rows] == ["a", "b"]
        assert tables.to_markdown(t).count("\n| ") == 3  # header + 2 rows
    crowd = next(t for t in all_t if t.name == "crowding")
    assert crowd.value("a", "occupancy.crowding.high.mAP_0.1") is None
    assert crowd.value("a", "occupancy.crowding.low.n_samples") == 10


def test_load_summary_rejects_other_files(tmp_path):
    (tmp_path / "metrics_summary.json").write_text(json.dumps({"schema": "x"}))
    with pytest.raises(ValueError, match="not a guide-bench metrics summary"):
        tables.load_summary(tmp_path)
    s = summary()
    s["schema_version"] = 9
    (tmp_path / "metrics_summary.json").write_text(json.dumps(s))
    with pytest.raises(ValueError, match="schema_version 9"):
        tables.load_summary(tmp_path)
    with pytest.raises(FileNotFoundError):
        tables.load_summary(tmp_path / "nope")


def _store():
    """One sample with three instances, each a small block of voxels."""
    shape = P.grid.shape
    blocks = []
    for k in range(3):
        ii = np.stack(np.meshgrid(np.arange(100 + 8 * k, 105 + 8 * k), np.arange(90, 93), np.arange(3, 6),
                                  indexing="ij"), -1).reshape(-1, 3)
        blocks.append(np.ravel_multi_index(ii.T, shape).astype(np.int64))
    vox = np.concatenate(blocks)
    S, N = 1, 3
    return GTStore(
        meta={"grid_shape": list(shape)}, sample_token=np.array(["t0"]), scene_name=np.array(["scene-0003"]),
        scene_token=np.array(["sc"]), lidar_token=np.array(["l0"]), timestamp=np.array([0]),
        ego2global_translation=np.zeros((S, 3)), ego2global_rotation=np.array([[1.0, 0, 0, 0]]),
        inst_offsets=np.array([0, N]), inst_label=np.array([0, 0, 8]), inst_id=np.arange(N),
        inst_ann_token=np.array(["a", "b", "c"]), inst_box=np.zeros((N, 7)),
        inst_num_lidar_pts=np.ones(N, int),
        vox_offsets=np.array([0, 45, 90, 135]), vox_index=vox,
        camera_bits=np.packbits(np.ones(P.grid.n_voxels, bool))[None], fg_offsets=np.zeros(2, np.int64),
        fg_index=np.zeros(0, np.int64), fg_class=np.zeros(0, np.uint8))


def test_bev_sample_matches_one_to_one_by_class_and_score(tmp_path):
    store = _store()  # GT 0, 1: car; GT 2: pedestrian
    preds = {"t0": {"labels": [0, 0, 3, 0, 0], "scores": [0.9, 0.8, 0.1, 0.5, 0.4],
                    "voxels": [store.voxels(0), store.voxels(2)[:20], store.voxels(1),
                               store.voxels(1)[:30], store.voxels(0)]}}
    bev = bev_sample_from(store, preds, P, min_score=0.3)
    assert bev.token == "t0" and len(bev.gt) == 3 and len(bev.pred) == 4  # the 0.1 score is not shown
    pred_of_gt, gt_of_pred = plots.match_instances(bev.gt, bev.pred, 0.1)
    # pred 0 (0.9) copies GT 0; pred 1 (0.8) is a car on the pedestrian GT 2: no match across classes;
    # pred 2 (0.5) holds 30 of GT 1's 45 voxels: IoU 2/3; pred 3 (0.4) copies GT 0, already taken
    assert gt_of_pred == [0, -1, 1, -1] and pred_of_gt == [0, 2, -1]
    path = plots.plot_bev_instances(bev.shape, (P.grid.range_min, P.grid.range_max), bev.gt, bev.pred,
                                    tmp_path / "bev.png", "a title " * 40, camera_columns=bev.camera_columns,
                                    protocol=P)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bev_view_is_centred_on_the_ego():
    shape = P.grid.shape
    nz = shape[2]
    # one voxel column at x index 150 (x = 20.2 m), y index 60 (y = -15.8 m)
    vox = [np.array([(150 * shape[1] + 60) * nz])]
    half = plots.view_half_width(shape, (P.grid.range_min, P.grid.range_max), vox)
    assert half == pytest.approx(20.2 + 4.0)  # the larger |coordinate| + margin, both axes
    assert plots.view_half_width(shape, (P.grid.range_min, P.grid.range_max), []) == 40.0


def test_bev_outline_runs_along_the_footprint_voxel_edges():
    shape, grid = (4, 5, 2), ((0.0, 0.0, 0.0), (2.0, 2.5, 1.0))   # 0.5 m voxels
    nx, ny, nz = shape

    def cols(*xy):
        return np.array([(x * ny + y) * nz + z for x, y in xy for z in range(nz)])   # both z voxels

    def edges(vox):
        segs = plots.outline_segments(vox, shape, grid)
        return sorted(tuple(sorted(map(tuple, np.round(s, 9).tolist()))) for s in segs)

    # one column at x index 1, y index 2: the square x in [0.5, 1.0], y in [1.0, 1.5] ((y, x) points)
    assert edges(cols((1, 2))) == sorted([((1.0, 0.5), (1.5, 0.5)), ((1.0, 1.0), (1.5, 1.0)),
                                          ((1.0, 0.5), (1.0, 1.0)), ((1.5, 0.5), (1.5, 1.0))])
    # an L of three columns has a perimeter of 8 voxel edges; the grid's border cells too
    assert len(edges(cols((0, 0), (1, 0), (1, 1)))) == 8
    assert len(edges(cols((3, 4)))) == 4


def test_report_command_writes_everything(tmp_path, capsys):
    for name, seed in (("run_a", 0), ("run_b", 1)):
        d = tmp_path / name
        d.mkdir()
        (d / "metrics_summary.json").write_text(json.dumps(summary(seed)))
    (tmp_path / "run_a" / "metrics_details.json").write_text(json.dumps(details()))
    out = tmp_path / "rep"
    assert main(["report", str(tmp_path / "run_a"), str(tmp_path / "run_b"), "--out", str(out),
                 "--paper-rows"]) == 0
    assert f"report: {out / 'report.md'}" in capsys.readouterr().out
    md = (out / "report.md").read_text()
    for png in ("pr_run_a.png", "per_class_ap.png", "crowding.png"):
        assert (out / "plots" / png).read_bytes()[:4] == b"\x89PNG"
        assert f"plots/{png}" in md
    assert not (out / "plots" / "pr_run_b.png").exists()  # no details, no PR curves
    assert (out / "tables" / "main.csv").exists() and (out / "tables" / "main.md").exists()
    raw = json.loads((out / "tables.json").read_text())
    assert raw[0]["name"] == "main" and raw[0]["rows"][0]["values"]["detection.NDS"] == 0.5
    assert main(["report", str(tmp_path / "missing"), "--out", str(out)]) == 1
