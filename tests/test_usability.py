"""What a new user hit (issue 12): clear one-line errors, refused silent acceptances."""

from __future__ import annotations

import re

import pytest

from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.predictions import PredictionWriter
from tests.metrics_helpers import random_case, write_case

P = load_protocol()


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("usability")
    store, preds = random_case(21, n_samples=12)
    write_case(d, store, preds)
    return d, store, preds


def _err(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


# ------------------------------------------------------------------------------------ compare


def test_compare_metric_is_checked_before_scoring(tmp_path, capsys):
    from guide_bench.commands.compare import metric_keys

    keys = ", ".join(metric_keys(P))
    for bad in ("occupancy.foo", "detection.NDS"):
        # the prediction files do not even exist: the key is refused first
        assert main(["compare", "no-a.pkl", "no-b.pkl", "--gt", str(tmp_path), "--metric", bad]) == 1
        assert _err(capsys) == [f"guide-bench compare: error: --metric {bad!r} is not a key the paired "
                                f"bootstrap compares; valid: {keys}"]


def test_compare_metric_keys_are_the_bootstrapped_keys(case):
    from guide_bench.commands.compare import metric_keys
    from guide_bench.formats.predictions import read_predictions
    from metrics import accumulate
    from metrics.bootstrap import bootstrap

    d, store, _ = case
    stats = accumulate(store, read_predictions(d / "preds.pkl", P), P)
    assert sorted(metric_keys(P)) == sorted(bootstrap(stats, P, 2)["ci95"])


def test_compare_help_lists_the_keys_and_explains_every_option(capsys):
    from guide_bench.commands.compare import metric_keys

    with pytest.raises(SystemExit):
        main(["compare", "--help"])
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    for key in metric_keys(P):
        assert key in out or key.startswith("occupancy.AP."), key
    assert "occupancy.AP.CLASS.IOU" in out
    options = out.split("options:")[1]
    for opt in ("--allow-missing", "--seed", "--no-progress", "--protocol", "--n"):
        m = re.search(rf"{opt}(?: [A-Z_]+)? (\S+)", options)
        assert m and not m.group(1).startswith("-"), f"{opt} has no help text"


# ------------------------------------------------------------------------------------ cli


def test_verbose_after_the_subcommand(case, tmp_path, capsys):
    d, _, _ = case
    missing = tmp_path / "missing.pkl"
    args = ["score", str(missing), "--gt", str(d / "gt"), "--out", str(tmp_path / "o")]
    assert main(args) == 1
    assert len(_err(capsys)) == 1
    for argv in (["-v", *args], [*args, "-v"], [*args, "--verbose"]):
        with pytest.raises(FileNotFoundError):  # -v: the traceback, wherever -v stands
            main(argv)


# ------------------------------------------------------------------------------------ build-gt


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from guide_bench import synth

    root = tmp_path_factory.mktemp("tiny")
    synth.generate(root, P, "tiny", seed=0)
    return root


def test_build_gt_missing_or_empty_occ3d_dir_is_one_line_and_writes_nothing(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    base = ["build-gt", "--nusc", str(tiny), "--version", "v1.0-trainval", "--out", str(out), "--no-progress"]
    missing = tmp_path / "missing-dir"
    assert main([*base, "--occ3d", str(missing)]) == 1
    assert _err(capsys) == [f"guide-bench build-gt: error: --occ3d {missing}: directory does not exist"]
    assert not out.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main([*base, "--occ3d", str(empty)]) == 1
    assert _err(capsys) == [f"guide-bench build-gt: error: --occ3d {empty}: holds no labels of the 12 "
                            "samples of split 'val' (expected <scene>/<token>/labels.npz)"]
    assert not out.exists()


# ------------------------------------------------------------------------------------ score inputs


def test_unknown_top_level_key_infos_and_splat_are_refused(case, tmp_path, capsys):
    import pickle

    from guide_bench.core.safe_pickle import safe_load

    d, _, _ = case
    score = ["score", "--gt", str(d / "gt"), "--out", str(tmp_path / "o"), "--no-progress"]
    data = safe_load(d / "preds.pkl")
    extra = tmp_path / "extra.pkl"
    extra.write_bytes(pickle.dumps({**data, "resluts": {}}, protocol=4))
    assert main([*score, str(extra)]) == 1
    assert _err(capsys) == [f"guide-bench score: error: {extra}: unknown top-level key(s) ['resluts']; "
                            "a guide-bench prediction file holds only 'meta' and 'results'"]
    infos = tmp_path / "infos.pkl"
    infos.write_bytes(pickle.dumps({"infos": []}))
    assert main([*score, str(d / "preds.pkl"), "--infos", str(infos)]) == 1
    assert _err(capsys) == [f"guide-bench score: error: {d / 'preds.pkl'}: a guide-bench prediction file "
                            "(keyed by sample token) takes no infos; --infos is for the released GUIDE "
                            "dump only"]
    assert main([*score, str(d / "preds.pkl"), "--splat", "exact"]) == 1
    assert _err(capsys) == [f"guide-bench score: error: --splat exact: {d / 'preds.pkl'} holds voxel "
                            "predictions, not Gaussians; drop --splat"]
    assert not (tmp_path / "o").exists()


def test_score_out_of_another_run_is_refused_and_never_mixes_files(case, tmp_path, capsys):
    import json

    d, _, preds = case
    other = tmp_path / "other.pkl"
    with PredictionWriter(other, P) as w:
        for token, plist in preds.items():
            w.add(token, [x[0] for x in plist[:1]], [x[1] for x in plist[:1]], [x[2] for x in plist[:1]])
    out = tmp_path / "run"
    score = ["score", "--gt", str(d / "gt"), "--out", str(out), "--no-progress"]
    assert main([*score, str(d / "preds.pkl")]) == 0
    # stale files of an earlier --nusc scoring of this run, and a file of the user's own
    (out / "results_nusc_detection.json").write_text("{}")
    (out / "nusc_tracking").mkdir()
    (out / "nusc_tracking" / "metrics_summary.json").write_text("{}")
    (out / "notes.txt").write_text("mine")
    assert main([*score, str(d / "preds.pkl")]) == 0  # the same run again: allowed
    assert not (out / "results_nusc_detection.json").exists() and not (out / "nusc_tracking").exists()
    assert (out / "notes.txt").read_text() == "mine"
    capsys.readouterr()
    assert main([*score, str(other)]) == 1
    assert _err(capsys) == [f"guide-bench score: error: --out {out} holds the scores of another run (other "
                            "predictions); choose another --out, or --overwrite to replace them"]
    s = json.loads((out / "metrics_summary.json").read_text())
    assert s["inputs"]["predictions"]["path"] == str((d / "preds.pkl").resolve())  # untouched
    assert main([*score, str(other), "--overwrite"]) == 0
    s = json.loads((out / "metrics_summary.json").read_text())
    assert s["inputs"]["predictions"]["path"] == str(other.resolve())


# ------------------------------------------------------------------------------------ report


def _summary(n_samples=15, gt_sha="a" * 64):
    from tests.test_reports import summary

    s = summary(0)
    s["tracking"]["IDS"] = 109.0  # the devkit reports counts as floats
    s["n_samples"] = n_samples
    s["inputs"] = {"gt_store": {"path": "/x/gt_store_val.npz", "sha256": gt_sha}}
    return s


def test_csv_writes_counts_as_integers():
    import csv
    import io

    from reports import tables
    from reports.tables import Run

    runs = [Run("a", _summary())]
    main_rows = list(csv.DictReader(io.StringIO(tables.to_csv(tables.main_table(runs, P)))))
    assert main_rows[0]["tracking.IDS"] == "109"
    crowd = next(t for t in tables.all_tables(runs, P) if "crowding" in t.name)
    crowd_rows = list(csv.DictReader(io.StringIO(tables.to_csv(crowd))))
    assert crowd_rows[0]["occupancy.crowding.low.n_samples"] == "10"
    assert crowd_rows[0]["occupancy.crowding.low.mAP_0.1"] == "0.3"  # fractions stay exact


def test_report_refuses_runs_on_different_gt_stores_or_marks_them(tmp_path, capsys):
    import json

    for name, n, sha in (("val", 160, "a" * 64), ("train", 40, "b" * 64)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics_summary.json").write_text(json.dumps(_summary(n, sha)))
    runs = [str(tmp_path / "val"), str(tmp_path / "train")]
    out = tmp_path / "rep"
    assert main(["report", *runs, "--out", str(out)]) == 1
    assert _err(capsys) == ["guide-bench report: error: the runs were scored on different GT stores: "
                            "val (GT store aaaaaaaa, 160 samples), train (GT store bbbbbbbb, 40 samples); "
                            "report them separately, or pass --mixed-gt to mark each row with its GT store"]
    assert not out.exists()
    assert main(["report", *runs, "--out", str(out), "--mixed-gt"]) == 0
    md = (out / "tables" / "main.md").read_text()
    assert "| val [GT aaaaaaaa] |" in md and "| train [GT bbbbbbbb] |" in md
    assert "GT store sha256 aaaaaaaaaaaa" in (out / "report.md").read_text()


def test_bootstrap_per_class_ap_at_identity_weights_is_the_point_estimate(case):
    import numpy as np

    from guide_bench.formats.predictions import read_predictions
    from metrics import accumulate, compute
    from metrics.bootstrap import Prepared

    d, store, _ = case
    stats = accumulate(store, read_predictions(d / "preds.pkl", P), P)
    ap = compute(stats, P).summary()["AP"]
    vals = Prepared(stats, P).values(np.ones(stats.n_samples, np.int64))
    for c in P.detection_classes:
        for t in P.occupancy_map.iou_thresholds:
            want, got = ap[c][f"{t:g}"], vals[f"occupancy.AP.{c}.{t:g}"]
            assert (want is None and np.isnan(got)) or got == pytest.approx(want, abs=1e-12), (c, t)


def test_error_bars_come_from_the_bootstrap_intervals():
    from matplotlib.container import ErrorbarContainer

    from reports import plots
    from reports.tables import Run

    s = _summary()
    s["bootstrap"]["ci95"] = {"occupancy.AP.car.0.1": [0.1, 0.5]}
    run, bare = Run("a", s), Run("b", _summary())
    bare.summary["bootstrap"] = None
    assert plots.ci_errors(run, "occupancy.AP.car.0.1") == [0.1, 0.5]
    assert plots.ci_errors(bare, "occupancy.AP.car.0.1") is None
    fig, ax = plots.plt.subplots()
    plots.grouped_bars(ax, ["car", "bus"], {"a": [0.3, 0.2], "b": [0.1, None]}, "AP",
                        {"a": [plots.ci_errors(run, "occupancy.AP.car.0.1"), None], "b": [None, None]})
    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    assert len(bars) == 1
    (line,) = bars[0].lines[2]  # the vertical whisker
    ys = line.get_segments()[0][:, 1]
    assert sorted(ys.tolist()) == pytest.approx([10.0, 50.0])  # x100, from lo to hi
    plots.plt.close(fig)


def test_report_overlays_the_pr_curves_of_several_runs(tmp_path):
    import json

    from tests.test_reports import details

    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics_summary.json").write_text(json.dumps(_summary()))
        (tmp_path / name / "metrics_details.json").write_text(json.dumps(details()))
    assert main(["report", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "r")]) == 0
    md = (tmp_path / "r" / "report.md").read_text()
    for t in ("0.1", "0.2", "0.3"):
        assert (tmp_path / "r" / "plots" / f"pr_runs_iou{t}.png").read_bytes()[:4] == b"\x89PNG"
        assert f"plots/pr_runs_iou{t}.png" in md


# ------------------------------------------------------------------------------------ API


def test_accumulate_takes_sample_tokens_or_positions(case):
    import numpy as np

    from guide_bench.formats.predictions import read_predictions
    from metrics import accumulate, compute

    d, store, _ = case
    preds = read_predictions(d / "preds.pkl", P)
    pos = [5, 0, 7]
    tokens = [str(store.sample_token[i]) for i in pos]
    a, b = accumulate(store, preds, P, samples=pos), accumulate(store, preds, P, samples=tokens)
    assert np.array_equal(a.sample_index, b.sample_index) and np.array_equal(a.pred_tp, b.pred_tp)
    assert compute(a, P).summary()["mAP_occ"] == compute(b, P).summary()["mAP_occ"]
    with pytest.raises(ValueError, match=r"^samples: 1 token\(s\) not in the GT store, e.g. 'nope'$"):
        accumulate(store, preds, P, samples=[tokens[0], "nope"])
    with pytest.raises(ValueError, match="not a mix"):
        accumulate(store, preds, P, samples=[0, tokens[1]])


def test_results_json_order_is_timestamp_then_stable_score():
    """docs/detection.md: samples in the order given (timestamp), boxes by descending score,
    ties kept in the prediction file's order (the devkit breaks ties by JSON position)."""
    import numpy as np

    from metrics.nusc_results import SampleInfo, build_results

    pose = (np.zeros(3), np.array([1.0, 0, 0, 0]))
    samples = [SampleInfo("early", "sc", 1_000_000, *pose), SampleInfo("late", "sc", 1_500_000, *pose)]
    boxes = np.zeros((4, 9))
    boxes[:, 0] = [1, 2, 3, 4]  # x tells the boxes apart
    boxes[:, 3:6] = 1.0
    det = {"boxes": boxes, "labels": np.zeros(4, int), "scores": np.array([0.5, 0.9, 0.5, 0.5])}
    res = build_results({"late": det, "early": det}, samples, "detection", P)["results"]
    assert list(res) == ["early", "late"]
    assert [r["translation"][0] for r in res["early"]] == [2, 1, 3, 4]
