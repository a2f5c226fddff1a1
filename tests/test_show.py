"""``guide-bench show`` / ``results.load(run).show()``: one sample's voxels by outcome, matched
as the metric matches, read back through the figure's artists."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from matplotlib.colors import to_rgba

from guide_bench import results
from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.predictions import SamplePrediction, read_predictions
from reports import plots
from reports import show as S
from tests.metrics_helpers import SHAPE, V, block, make_store
from tests.test_results_api import runs  # noqa: F401 (scored runs a and b with per_sample.csv)

P = load_protocol()
CAR, PED = P.detection_classes.index("car"), P.detection_classes.index("pedestrian")


def _preds(entries):
    """{token: [(label, score, voxels)]} as the flat SamplePrediction the reader gives."""
    out = {}
    for token, plist in entries.items():
        vox = [np.asarray(v, np.int64) for _, _, v in plist]
        out[token] = SamplePrediction(np.array([lab for lab, _, _ in plist], np.int64),
                                      np.array([s for _, s, _ in plist], np.float64),
                                      np.cumsum([0, *map(len, vox)]).astype(np.int64),
                                      np.concatenate(vox) if vox else np.zeros(0, np.int64))
    return out


def hand_view():
    """One TP (a car predicted with 2 voxels too many: IoU 8 / 10), one FP (a car where there is
    none) and one miss (a pedestrian nobody predicted)."""
    car = block(100, 102, 120, 122, 4, 6)            # 2 x 2 columns, 2 high: 8 voxels
    ped = block(80, 81, 90, 91, 4, 8)                # 1 column, 4 voxels
    extra = block(102, 103, 120, 121, 4, 6)          # 1 more column, 2 voxels
    fp = block(130, 131, 70, 73, 4, 5)               # 3 columns, 1 voxel each
    store = make_store([{"gts": [(CAR, car), (PED, ped)], "cam": np.ones(V, bool)}])
    preds = _preds({"tok0000": [(CAR, 0.9, np.union1d(car, extra)), (CAR, 0.5, fp)]})
    return S.sample_view(store, preds, P, 0, 0.1), car, ped, extra, fp


def _columns(vox):
    return set((np.unique(np.asarray(vox) // SHAPE[2])).tolist())


def test_hand_built_sample_colours_each_outcome():
    view, car, ped, extra, fp = hand_view()
    assert view.match.gt_of_pred == [0, -1] and view.match.pred_of_gt == [0, -1]
    assert view.match.iou[0] == 8 / 10
    n = S.counts(view)
    assert (n["tp"], n["fp"], n["fn"]) == (1, 1, 1)
    assert (n["TP_voxels"], n["FP_voxels"], n["missed_voxels"]) == (8, 2 + 3, 4)
    fig, ax = plots.plt.subplots()
    S.draw_bev(ax, view, "hand")
    img = next(im for im in ax.images if im.get_gid() == "outcomes").get_array()
    flat = img.reshape(-1, 4)
    expected = (("TP", _columns(car)), ("FP", _columns(extra) | _columns(fp)), ("missed", _columns(ped)))
    for outcome, cols in expected:
        want = np.array(to_rgba(S.OUTCOME_COLOURS[outcome]))
        got = {int(c) for c in np.flatnonzero(np.all(np.isclose(flat, want), axis=1))}
        assert got == cols, outcome
    assert int((flat[:, 3] > 0).sum()) == 4 + 1 + 3 + 1  # nothing else is coloured
    labels = {t.get_gid(): t.get_text() for t in ax.texts if t.get_gid()}
    assert labels == {"gt:0 pred:0": "car 0.90 IoU 0.80", "gt:1": "pedestrian missed",
                      "pred:1": "car 0.50 FP (IoU 0.00)"}
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend[:3] == ["true positive voxels (8)", "false positive voxels (5)", "missed GT voxels (4)"]
    assert {c.get_gid() for c in ax.collections} == {"gt-outline:0", "gt-outline:1"}
    assert any(p.get_gid() == "ring:10" for p in ax.patches)
    plots.plt.close(fig)


def test_false_positive_labels_the_20_highest_scores_from_0_3_up():
    car = block(100, 102, 120, 122, 4, 6)
    store = make_store([{"gts": [(CAR, car)], "cam": np.ones(V, bool)}])
    scores = [0.1, 0.29, *np.linspace(0.3, 0.9, 25)]   # 27 FPs: 2 below 0.3, 25 from 0.3 up
    fps = [(CAR, float(sc), block(20 + 3 * i, 21 + 3 * i, 40, 41, 4, 5)) for i, sc in enumerate(scores)]
    view = S.sample_view(store, _preds({"tok0000": [(CAR, 0.95, car), *fps]}), P, 0, 0.1)
    fig, ax = plots.plt.subplots()
    S.draw_bev(ax, view)
    gids = {t.get_gid() for t in ax.texts if t.get_gid()}
    top = {f"pred:{k}" for k in range(1 + 2 + 5, 1 + 27)}  # the last 20 of the rising scores
    assert gids == {"gt:0 pred:0", "unlabelled-fp"} | top
    note = next(t for t in ax.texts if t.get_gid() == "unlabelled-fp").get_text()
    assert note.startswith(f"{27 - 20} more false positives drawn")
    assert S.counts(view)["fp"] == 27  # all counted and drawn
    plots.plt.close(fig)


def test_the_side_view_shows_a_floating_prediction_above_its_gt():
    """A car predicted 2 voxels too high (z 6..8 over GT z 4..6, IoU 0 so an FP) beside the hand
    sample: in the side view its cells sit above the GT's outline, in the FP colour."""
    view, car, ped, extra, fp = hand_view()
    fig, side = plots.plt.subplots()
    S.draw_profile(side, view)
    img = next(im for im in side.images if im.get_gid() == "profile").get_array()
    nz = SHAPE[2]
    assert img.shape == (SHAPE[0], nz, 4)

    def cells(outcome):
        want = np.array(to_rgba(S.OUTCOME_COLOURS[outcome]))
        return {(int(x), int(z)) for x, z in zip(*np.nonzero(np.all(np.isclose(img, want), axis=2)))}

    # (x, z) of each block: x rows and z slices it spans (any y)
    assert cells("TP") == {(x, z) for x in (100, 101) for z in (4, 5)}
    assert cells("FP") == {(102, z) for z in (4, 5)} | {(130, 4)}
    assert cells("missed") == {(80, z) for z in range(4, 8)}
    assert {c.get_gid() for c in side.collections} == {"gt-profile-outline:0", "gt-profile-outline:1"}
    # the car's outline runs at its z range: from z0 + 4 voxels to z0 + 6 voxels, metres
    z0, v = P.grid.range_min[2], P.grid.voxel_size
    segs = next(c for c in side.collections if c.get_gid() == "gt-profile-outline:0").get_segments()
    zs = {round(float(z), 6) for seg in segs for z in np.asarray(seg)[:, 0]}
    assert zs == {round(z0 + 4 * v, 6), round(z0 + 5 * v, 6), round(z0 + 6 * v, 6)}
    plots.plt.close(fig)

    store = make_store([{"gts": [(CAR, car)], "cam": np.ones(V, bool)}])
    high = block(100, 102, 120, 122, 6, 8)
    floating = S.sample_view(store, _preds({"tok0000": [(CAR, 0.9, high)]}), P, 0, 0.1)
    prof = S.outcome_profile(floating)
    fp_k, miss_k = S.OUTCOMES.index("FP"), S.OUTCOMES.index("missed")
    assert {tuple(c) for c in np.argwhere(prof == fp_k)} == {(x, z) for x in (100, 101) for z in (6, 7)}
    assert {tuple(c) for c in np.argwhere(prof == miss_k)} == {(x, z) for x in (100, 101) for z in (4, 5)}


def test_the_figure_has_both_panels_one_legend_and_a_title_naming_everything():
    view, *_ = hand_view()
    fig, n, _ = S.figure(view, "myrun")
    bev, side = fig.axes
    assert side.get_shared_y_axes().joined(bev, side)  # the same x (forward) axis
    assert bev.get_legend() is None and side.get_legend() is None and len(fig.legends) == 1
    title = fig._suptitle.get_text()
    assert title.startswith("myrun: sample tok0000 (#0, ") and "1 TP, 1 FP, 1 missed of 2 GT" in title
    assert "scene" in title or view.scene in title
    plots.plt.close(fig)


def test_a_tie_and_a_strict_threshold_match_as_the_metric():
    car = block(100, 102, 120, 122, 4, 6)
    half = car[:4]                                   # IoU 4 / 8 = 0.5 exactly
    store = make_store([{"gts": [(CAR, car)], "cam": np.ones(V, bool)}])
    preds = _preds({"tok0000": [(CAR, 0.5, half), (CAR, 0.5, car)]})  # a score tie
    view = S.sample_view(store, preds, P, 0, 0.5)
    # later_first: the second instance ranks first, takes the GT with IoU 1; strict: 0.5 is no TP
    assert P.occupancy_map.tie_order == "later_first" and P.occupancy_map.tp_iou_strictly_greater
    assert view.match.gt_of_pred == [-1, 0]
    alone = S.sample_view(store, _preds({"tok0000": [(CAR, 0.5, half)]}), P, 0, 0.5)
    assert alone.match.gt_of_pred == [-1] and alone.match.iou == [0.5]


def test_drawn_counts_equal_the_runs_per_sample_results(runs):  # noqa: F811
    d, store = runs
    preds = read_predictions(d / "a.pkl", P)
    ps = pd.read_csv(d / "runs" / "a" / "per_sample.csv", dtype={"sample": str})
    for t in P.occupancy_map.iou_thresholds:
        for s in range(store.n_samples):
            n = S.counts(S.sample_view(store, preds, P, s, t))
            row = ps[(ps["sample"] == store.sample_token[s]) & ((ps["threshold"] - t).abs() < 1e-9)].iloc[0]
            assert (n["tp"], n["fp"], n["fn"]) == (row.tp, row.fp, row.fn), (s, t)


def test_results_show_draws_into_an_axis_and_names_run_and_sample(runs):  # noqa: F811
    d, store = runs
    r = results.load(d / "runs" / "a")
    fig, ax = plots.plt.subplots()
    token = str(store.sample_token[3])
    assert r.show(token, ax=ax) is ax
    assert ax.get_title().startswith(f"a: sample {token} (") and "IoU > 0.1" in ax.get_title()
    sl = store.instances(3)
    gt_ids = {f"gt:{i}" for i in range(sl.stop - sl.start) if len(store.voxels(sl.start + i))}
    entry = read_predictions(d / "a.pkl", P).get(token)
    camera = store.camera_mask(3)
    off = entry.vox_offsets
    seen = [k for k in range(len(entry.labels)) if camera[entry.vox_index[off[k]:off[k + 1]]].any()]
    matched = set(S.sample_view(store, read_predictions(d / "a.pkl", P), P, 3, 0.1).match.pred_of_gt) - {-1}
    fps = sorted((k for k in seen if k not in matched and entry.scores[k] >= 0.3),
                 key=lambda k: (-entry.scores[k], k))[:20]
    pred_ids = {f"pred:{k}" for k in matched | set(fps)}
    labelled = {part for t in ax.texts if t.get_gid() for part in t.get_gid().split()}
    # every GT and matched prediction labelled (a pair once), the FPs from score 0.3 up, at most 20
    assert labelled - {"unlabelled-fp"} == gt_ids | pred_ids
    assert r.show(3).get_title() == ax.get_title()  # a position works as well as the token
    plots.plt.close("all")
    with pytest.raises(ValueError, match="show\\(\\) draws one run"):
        results.load([d / "runs" / "a", d / "runs" / "b"]).show(token)


def test_show_command_writes_the_figures_and_refuses_other_files(runs, tmp_path, capsys):  # noqa: F811
    d, store = runs
    assert main(["show", str(d / "runs" / "a"), "--sample", "worst:2", "--out", str(tmp_path / "w")]) == 0
    pngs = sorted((tmp_path / "w").glob("*.png"))
    assert len(pngs) == 2 and all(p.read_bytes()[:4] == b"\x89PNG" for p in pngs)
    worst = json.loads((d / "runs" / "a" / "metrics_analysis.json").read_text())["worst_samples"]["samples"]
    assert [p.name for p in pngs] == [f"worst_{i}_{t}.png" for i, t in enumerate(worst[:2], 1)]
    assert "TP" in capsys.readouterr().out
    assert main(["show", str(d / "runs" / "a"), "--sample", "nope", "--out", str(tmp_path / "x.png")]) == 1
    assert "--sample 'nope': not a sample token" in capsys.readouterr().err
    # b's predictions drawn as a's run: where their counts differ, refused
    a, b = (pd.read_csv(d / "runs" / r / "per_sample.csv", dtype={"sample": str}).query("threshold == 0.3")
            for r in ("a", "b"))
    differ = a["sample"][(a[["tp", "fp", "fn"]].to_numpy() != b[["tp", "fp", "fn"]].to_numpy()).any(1)]
    assert main(["show", str(d / "runs" / "a"), "--sample", differ.iloc[0], "--predictions", str(d / "b.pkl"),
                 "--iou", "0.3", "--out", str(tmp_path / "x.png")]) == 1
    assert "changed since the run was scored" in capsys.readouterr().err
    assert read_gt_store(d / "gt").n_samples == store.n_samples


def test_a_gt_directory_with_two_splits_gives_the_runs_store(runs, tmp_path):  # noqa: F811
    import shutil

    from guide_bench.formats.gt_store import write_gt_store

    d, store = runs
    gt = tmp_path / "gt"
    gt.mkdir()
    shutil.copy(d / "gt" / "gt_store_test.npz", gt / "gt_store_test.npz")
    write_gt_store(gt / "gt_store_train.npz", store)  # another split beside it
    summary = json.loads((d / "runs" / "a" / "metrics_summary.json").read_text())
    assert S.store_of_run(gt, summary) == gt / "gt_store_test.npz"
    assert main(["report", str(d / "runs" / "a"), "--out", str(tmp_path / "rep"), "--gt", str(gt),
                 "--predictions", str(d / "a.pkl")]) == 0
    assert main(["show", str(d / "runs" / "a"), "--sample", "0", "--gt", str(gt),
                 "--out", str(tmp_path / "s.png")]) == 0


def hand_semantics():
    """Occ3D grids of one sample: ground correct / wrong class / missed in three columns, a car
    correct with a voxel floating above it, a pedestrian on free space, an ignore-label GT voxel
    and a column outside the camera mask (neither scored)."""
    from guide_bench.formats.occ3d import Occ3DLabels
    from metrics.occ3d_semantic import semantic_config

    cfg = semantic_config(P, "camera")
    c = {n: P.occ3d_classes.index(n) for n in ("driveable_surface", "sidewalk", "car", "pedestrian")}
    F = cfg.free
    gt = np.full(SHAPE, F, np.uint8)
    pred = np.full(SHAPE, F, np.uint8)
    gt[50:53, 50, 2] = c["driveable_surface"]
    pred[50, 50, 2], pred[51, 50, 2] = c["driveable_surface"], c["sidewalk"]   # (52, 50, 2) missed
    gt[60, 60, 3:6] = pred[60, 60, 3:6] = c["car"]
    pred[60, 60, 8] = c["car"]                                                 # floating: false occupied
    pred[70, 70, 3] = c["pedestrian"]                                          # on free GT
    gt[80, 80, 3], pred[80, 80, 3] = 255, c["car"]                             # GT ignore: not scored
    gt[90, 90, 3] = pred[90, 90, 3] = c["car"]
    cam = np.ones(SHAPE, np.uint8)
    cam[90, 90, :] = 0                                                         # not seen: not scored
    labels = Occ3DLabels(gt, np.ones(SHAPE, np.uint8), cam)
    return S.semantic_view("tok0000", labels, pred, cfg), labels, pred, cfg, c


def test_hand_built_semantics_count_and_colour_each_outcome():
    from metrics.occ3d_semantic import SemanticStats

    sv, labels, pred, cfg, c = hand_semantics()
    n = S.semantic_numbers(sv)
    assert n["voxels"] == {"correct": 1 + 3, "wrong class": 1, "missed": 1, "false occupied": 2}
    assert n["n_voxels"] == SHAPE[0] * SHAPE[1] * SHAPE[2] - SHAPE[2] - 1
    # present: driveable_surface 1 / 3, sidewalk 0 / 1, car 3 / 4, pedestrian 0 / 1
    assert n["mIoU_sample"] == pytest.approx((1 / 3 + 0 + 3 / 4 + 0) / 4, abs=1e-12)
    assert n["geometry_IoU"] == pytest.approx((4 + 1) / (4 + 1 + 1 + 2), abs=1e-12)
    assert n["per_class"]["driveable_surface"] == {"correct": 1, "wrong class": 1, "missed": 1,
                                                   "false occupied": 0}
    assert n["per_class"]["car"] == {"correct": 3, "wrong class": 0, "missed": 0, "false occupied": 1}
    assert n["confusions"] == [("driveable_surface", "sidewalk", 1)]
    # the metric's own per-sample numbers of the same grids
    stats = SemanticStats(cfg)
    stats.update(labels.semantics, pred, labels.mask_camera.astype(bool), "tok0000")
    ps = stats.per_sample()
    assert ps["n_voxels"] == [n["n_voxels"]]
    assert ps["mIoU_sample"][0] == pytest.approx(n["mIoU_sample"], abs=1e-12)
    assert ps["geometry_IoU"][0] == pytest.approx(n["geometry_IoU"], abs=1e-12)

    fig, ax = plots.plt.subplots()
    S.draw_semantic(ax, sv)
    img = next(im for im in ax.images if im.get_gid() == "semantic-outcomes").get_array()
    expected = {"correct": {(50, 50)}, "wrong class": {(51, 50)}, "missed": {(52, 50)},
                "false occupied": {(60, 60), (70, 70)}}  # (60, 60): its top voxel floats
    for outcome, cells in expected.items():
        want = np.array(to_rgba(S.SEM_COLOURS[outcome]))
        got = {(int(x), int(y)) for x, y in zip(*np.nonzero(np.all(np.isclose(img, want), axis=2)))}
        assert got == cells, outcome
    assert int((img[..., 3] > 0).sum()) == 5
    box = next(t for t in ax.texts if t.get_gid() == "semantic-classes").get_text()
    assert "driveable_surface: 1 / 1 / 1 / 0" in box and "car: 3 / 0 / 0 / 1" in box and "sidewalk: 0" in box
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [
        "semantic: correct (4)", "semantic: wrong class (1)", "semantic: missed (1)",
        "semantic: false occupied (2)"]
    plots.plt.close(fig)


@pytest.fixture(scope="module")
def semantic_run(tmp_path_factory):
    """The tiny synthetic dataset, its GT store and Occ3D tree, two of every three visible GT
    instances predicted as themselves, scored with --occ3d."""
    from guide_bench.formats.predictions import PredictionWriter

    d = tmp_path_factory.mktemp("show_semantic")
    assert main(["synth", "--out", str(d / "data"), "--preset", "tiny"]) == 0
    assert main(["build-gt", "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--occ3d",
                 str(d / "data" / "gts"), "--out", str(d / "gt"), "--workers", "1", "--no-progress"]) == 0
    store = read_gt_store(d / "gt" / "gt_store_val.npz")
    with PredictionWriter(d / "inst.pkl", P) as w:
        for s in range(store.n_samples):
            sl = store.instances(s)
            keep = [i for i in range(sl.start, sl.stop) if len(store.voxels(i)) and i % 3]
            w.add(str(store.sample_token[s]), store.inst_label[keep], 1.0 - 0.01 * np.arange(len(keep)),
                  [store.voxels(i) for i in keep])
    assert main(["score", str(d / "inst.pkl"), "--gt", str(d / "gt"), "--occ3d", str(d / "data" / "gts"),
                 "--out", str(d / "run"), "--no-progress"]) == 0
    return d, store


def test_a_semantic_run_gets_the_semantic_panel_with_the_runs_numbers(semantic_run, tmp_path, capsys):
    import shutil

    from guide_bench.formats.occ3d import Occ3DTree

    d, store = semantic_run
    summary = json.loads((d / "run" / "metrics_summary.json").read_text())
    ps = json.loads((d / "run" / "metrics_details.json").read_text())["semantic"]["per_sample"]
    token = str(store.sample_token[2])
    view, sem, _, row = S.load_sample(d / "run", summary, token, occ3d=d / "data" / "gts")
    n = S.semantic_numbers(sem)
    i = ps["token"].index(token)
    assert n["n_voxels"] == ps["n_voxels"][i] and n["mIoU_sample"] == pytest.approx(ps["mIoU_sample"][i])
    assert n["geometry_IoU"] == pytest.approx(ps["geometry_IoU"][i])
    fig, counts, sn = S.figure(view, "run", row, sem)
    assert len(fig.axes) == 3 and len(fig.legends) == 1
    assert f"semantics: mIoU {100 * ps['mIoU_sample'][i]:.1f}" in fig._suptitle.get_text()
    plots.plt.close(fig)
    # painted over free space, every predicted voxel is a GT voxel of its class: nothing wrong or floating
    assert n["voxels"]["wrong class"] == 0 and n["voxels"]["correct"] > 0

    # without --occ3d the tree the summary records is used
    assert main(["show", str(d / "run"), "--sample", token, "--out", str(tmp_path / "s.png")]) == 0
    assert f"semantic mIoU {100 * ps['mIoU_sample'][i]:.1f}" in capsys.readouterr().out
    assert main(["show", str(d / "run"), "--sample", token, "--occ3d", str(d / "data" / "gts"),
                 "--out", str(tmp_path / "s.png")]) == 0
    assert f"semantic mIoU {100 * ps['mIoU_sample'][i]:.1f}" in capsys.readouterr().out
    # another tree: the sample's GT changed, refused in one line
    other = tmp_path / "gts"
    shutil.copytree(d / "data" / "gts", other)
    tree = Occ3DTree(other, P)
    path = tree.path(tree.scene_of(token), token)
    lab = tree.get(tree.scene_of(token), token)
    sem_gt = lab.semantics.copy()
    sem_gt[lab.mask_camera.astype(bool) & (sem_gt == 17)] = P.occ3d_classes.index("car")
    np.savez_compressed(path, semantics=sem_gt, mask_lidar=lab.mask_lidar, mask_camera=lab.mask_camera)
    assert main(["show", str(d / "run"), "--sample", token, "--occ3d", str(other),
                 "--out", str(tmp_path / "s.png")]) == 1
    assert "differ from the ones the run was scored on" in capsys.readouterr().err


def test_the_report_has_each_runs_worst_samples_drawn(runs, tmp_path):  # noqa: F811
    import shutil

    d, store = runs
    moved = tmp_path / "moved"
    shutil.copytree(d / "runs" / "b", moved)  # b's summary records a.pkl / b.pkl: hide its predictions
    summary = json.loads((moved / "metrics_summary.json").read_text())
    summary["inputs"]["predictions"]["path"] = str(tmp_path / "nowhere.pkl")
    (moved / "metrics_summary.json").write_text(json.dumps(summary))
    out = tmp_path / "rep"
    assert main(["report", str(d / "runs" / "a"), str(moved), "--out", str(out), "--worst", "2"]) == 0
    md = (out / "report.md").read_text()
    section = md.split("\n## Worst samples\n", 1)[1]
    worst = json.loads((d / "runs" / "a" / "metrics_analysis.json").read_text())["worst_samples"]["samples"]
    for rank, token in enumerate(worst[:2], 1):
        png = out / "plots" / "worst" / f"a_{rank}_{token}.png"
        assert png.read_bytes()[:4] == b"\x89PNG" and f"(plots/worst/a_{rank}_{token}.png)" in section
    assert not (out / "plots" / "worst" / f"a_3_{worst[2]}.png").exists()
    assert "### moved" in section and "No figures:" in section and "nowhere.pkl" in section
    assert main(["report", str(d / "runs" / "a"), "--out", str(tmp_path / "none"), "--worst", "0"]) == 0
    assert "## Worst samples" not in (tmp_path / "none" / "report.md").read_text().splitlines()


def _devkit_corners(box, ego_t, ego_q, rec, intrinsic):
    """(8, 2) pixels of an ego-frame box as the devkit takes an annotation into a camera
    (nuscenes.utils Box: to global, to the camera's ego pose, to the sensor, view_points)."""
    from nuscenes.utils.data_classes import Box
    from nuscenes.utils.geometry_utils import view_points
    from pyquaternion import Quaternion

    x, y, z, length, width, height, yaw = box[:7]
    b = Box([x, y, z], [width, length, height], Quaternion(axis=[0, 0, 1], angle=yaw))
    b.rotate(Quaternion(ego_q))
    b.translate(np.asarray(ego_t))
    b.translate(-rec.ego2global_translation)
    b.rotate(Quaternion(rec.ego2global_rotation).inverse)
    b.translate(-rec.sensor2ego_translation)
    b.rotate(Quaternion(rec.sensor2ego_rotation).inverse)
    return view_points(b.corners(), intrinsic, normalize=True)[:2].T


def _sorted_rows(a):
    a = np.round(np.asarray(a), 6)
    return a[np.lexsort(a.T[::-1])]


def test_box_projection_is_the_devkits_on_random_poses():
    from guide_bench.formats.nuscenes import SensorRecord
    from reports import show_cameras as C

    rng = np.random.default_rng(0)

    def quat():
        q = rng.normal(size=4)
        return q / np.linalg.norm(q)

    k = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    checked = 0
    for _ in range(50):
        rec = SensorRecord("CAM_FRONT", "t", "f.jpg", k, rng.normal(size=3), quat(), rng.normal(size=3) * 50,
                           quat())
        ego_t, ego_q = rng.normal(size=3) * 50, quat()
        box = np.r_[rng.normal(size=3) * 10, rng.uniform(0.5, 5, 3), rng.uniform(-np.pi, np.pi)]
        r, t = C.ego_to_camera(rec, ego_t, ego_q)
        segs = C.box_segments(box, r, t, k)
        uv, depth = C.project(C.box_corners(box), r, t, k)
        if segs is None:
            assert (depth <= C.MIN_DEPTH_M).any()
            continue
        checked += 1
        assert segs.shape == (12, 2, 2)
        want = _devkit_corners(box, ego_t, ego_q, rec, k)
        assert np.allclose(_sorted_rows(uv), _sorted_rows(want), atol=1e-6)
        # the edges run between the corners, all of them
        assert {tuple(np.round(p, 6)) for p in segs.reshape(-1, 2)} == {tuple(np.round(p, 6)) for p in uv}
    assert checked >= 5


def test_show_with_nusc_draws_the_six_cameras_with_the_devkits_boxes(semantic_run, tmp_path):
    from nuscenes import NuScenes
    from nuscenes.utils.geometry_utils import BoxVisibility, view_points

    from reports import show_cameras

    d, store = semantic_run
    summary = json.loads((d / "run" / "metrics_summary.json").read_text())
    view, _, _, row = S.load_sample(d / "run", summary, 2, nusc=d / "data")
    assert [c.channel for c in view.cameras] == list(show_cameras.CAMERAS)
    nusc = NuScenes("v1.0-trainval", str(d / "data"), verbose=False)
    sample = nusc.get("sample", view.token)
    for cam in view.cameras:  # the synthetic images are the size their intrinsics are for
        _, boxes, k = nusc.get_sample_data(sample["data"][cam.channel], box_vis_level=BoxVisibility.ANY)
        want = [_sorted_rows(view_points(b.corners(), np.array(k), normalize=True)[:2].T) for b in boxes]
        got = [_sorted_rows(np.unique(s.reshape(-1, 2), axis=0)) for s in cam.gt_boxes]
        for g in got:  # every GT box drawn is an annotation the devkit projects to the same pixels
            assert any(np.allclose(g, wnt, atol=1e-3) for wnt in want), cam.channel
        assert len(got) <= len(want)
    assert sum(len(c.gt_boxes) for c in view.cameras) > 0
    fig, n, _ = S.figure(view, "run", row)
    cam_axes = [a for a in fig.axes if a.get_title().startswith("CAM_")]
    assert len(cam_axes) == 6
    for a, cam in zip(cam_axes, view.cameras):
        gids = {c.get_gid() for c in a.collections}
        assert ("gt-boxes" in gids) == bool(cam.gt_boxes)
        drawn = sum(len(c.get_offsets()) for c in a.collections if (c.get_gid() or "").startswith("points:"))
        assert drawn == sum(len(p) for p in cam.points.values())
    plots.plt.close(fig)
    assert main(["show", str(d / "run"), "--sample", "2", "--nusc", str(d / "data"),
                 "--out", str(tmp_path / "c.png")]) == 0
