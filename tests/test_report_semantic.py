"""`guide-bench report` with Occ3D semantic runs: the semantic tables (markdown caption with the
mask and the divisor, CSV raw values equal to guide_bench.results' frames), the confusion-matrix
figure read back through its artists, and a semantic-only run among instance runs (shown as
missing in the occupancy tables, never a crash)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from matplotlib.image import AxesImage

from guide_bench import results
from guide_bench.cli import main
from reports import plots, tables
from tests.plot_helpers import figures  # noqa: F401 (the fixture)
from tests.semantic_helpers import P, make_semantic_runs

NAMES = list(P.occ3d_classes)


@pytest.fixture(scope="module")
def sem_runs(tmp_path_factory):
    return make_semantic_runs(tmp_path_factory.mktemp("sem_report")) / "runs"


def _report(sem_runs, out, names):
    assert main(["report", *(str(sem_runs / n) for n in names), "--out", str(out)]) == 0
    return (out / "report.md").read_text()


def test_report_with_a_semantic_only_run_among_instance_runs(sem_runs, tmp_path):
    out = tmp_path / "rep"
    md = _report(sem_runs, out, ["inst", "sem", "plain"])
    lines = (out / "tables" / "main.md").read_text().splitlines()
    main_rows = {line.split(" | ")[0][2:]: line for line in lines
                 if line.startswith("| ") and not line.startswith("| run")}
    assert main_rows["sem"] == "| sem |" + " – |" * 7  # missing, not a crash
    assert "sem: a semantic-only run (semantic grids scored with --occ3d)" in md
    main_csv = pd.read_csv(out / "tables" / "main.csv").set_index("run")
    assert main_csv.loc["sem"].drop("reported_in_paper").isna().all()
    for png in ("confusion_inst.png", "confusion_sem.png", "pr_inst.png", "pr_plain.png"):
        assert (out / "plots" / png).read_bytes()[:4] == b"\x89PNG" and f"plots/{png}" in md
    assert not (out / "plots" / "pr_sem.png").exists()
    assert not (out / "plots" / "confusion_plain.png").exists()
    assert "- **sem**: 12 samples" in md and "Occ3D mask camera, semantic only (no instance numbers)" in md
    assert "## Why AP is lost" in md  # the instance runs' analysis section is still there


def test_semantic_table_caption_and_raw_values(sem_runs, tmp_path):
    out = tmp_path / "rep"
    _report(sem_runs, out, ["inst", "sem", "plain"])
    text = (out / "tables" / "semantic.md").read_text()
    title = "### Occ3D semantic occupancy: mIoU over 17 classes (free excluded), mask camera\n"
    assert text.startswith(title)
    head = text.splitlines()[2]
    assert head == "| " + " | ".join(["run", "mIoU", "geometry IoU", "F-score", *NAMES[:-1]]) + " |"
    assert "plain: not scored with --occ3d" in text
    csv = pd.read_csv(out / "tables" / "semantic.csv", float_precision="round_trip").set_index("run")
    r = results.load([sem_runs / "inst", sem_runs / "sem"])
    frame = r.semantic().set_index("run")
    per_class = r.semantic(per_class=True)
    for run in ("inst", "sem"):
        assert csv.loc[run, "semantic.mIoU"] == frame.loc[run, "mIoU"]
        assert csv.loc[run, "semantic.geometry.IoU"] == frame.loc[run, "geometry_IoU"]
        assert csv.loc[run, "semantic.fscore.F"] == frame.loc[run, "F"]
        want = per_class[per_class.run == run].set_index("class").IoU
        got = csv.loc[run, [f"semantic.IoU_per_class.{c}" for c in want.index]].to_numpy(float)
        assert np.array_equal(got, want.to_numpy())
        cell = f"{100 * frame.loc[run, 'mIoU']:.2f}"
        assert f"| {run} | {cell} |" in text  # markdown x100
    assert csv.loc["plain"].drop("reported_in_paper").isna().all()
    # the rings' table is semantic_bins()
    rings = pd.read_csv(out / "tables" / "semantic_distance.csv", float_precision="round_trip")
    rings = rings.set_index("run")
    b = r.semantic_bins()
    sem_b = b[b.run == "sem"].reset_index(drop=True)
    for i, row in sem_b.iterrows():
        assert rings.loc["sem", f"semantic.per_distance_bin.{i}.mIoU"] == row.mIoU
        assert rings.loc["sem", f"semantic.per_distance_bin.{i}.geometry.IoU"] == row.geometry_IoU
    head = (out / "tables" / "semantic_distance.md").read_text().splitlines()[2]
    assert "mIoU 0-20 m" in head and "geometry IoU >=40 m" in head


def test_masks_that_differ_are_said_in_the_caption(sem_runs, tmp_path):
    out = tmp_path / "rep"
    md = _report(sem_runs, out, ["sem", "sem-lidar"])
    assert "### Occ3D semantic occupancy: mIoU over 17 classes (free excluded), masks differ" in md
    assert "different masks (sem: camera, sem-lidar: lidar): their numbers do not compare" in md
    assert "analysis" not in md.lower().split("## plots")[1]  # semantic-only: no error-analysis section
    assert not list((out / "plots").glob("pr_*.png"))


def test_confusion_figure_artists(sem_runs, tmp_path, figures):  # noqa: F811
    _report(sem_runs, tmp_path / "rep", ["sem", "inst"])
    fig = figures["confusion_sem.png"]
    ax = fig.axes[0]
    details = json.loads((sem_runs / "sem" / "metrics_details.json").read_text())
    cm = np.array(details["semantic"]["confusion"])
    image = next(a for a in ax.get_children() if isinstance(a, AxesImage))
    shown = np.ma.filled(image.get_array().astype(float), np.nan)
    np.testing.assert_allclose(shown, cm / cm.sum(1, keepdims=True), rtol=0, atol=1e-15)  # rows of GT
    assert np.allclose(np.nansum(shown, 1), 1)
    assert [t.get_text() for t in ax.get_xticklabels()] == NAMES
    assert [t.get_text() for t in ax.get_yticklabels()] == [f"{c} ({n:,})" for c, n in zip(NAMES, cm.sum(1))]
    assert "sem" in ax.get_title() and "mask camera" in ax.get_title() and "17 classes" in ax.get_title()
    cells = {(round(t.get_position()[1]), round(t.get_position()[0])): t.get_text() for t in ax.texts}
    for (i, j), text in cells.items():
        assert text == plots.share_text(cm[i, j] / cm[i].sum())
    assert len(cells) == np.count_nonzero(cm)  # every non-zero cell labelled, no zero cell
    assert "confusion_inst.png" in figures


def test_confusion_plot_of_a_hand_built_matrix(tmp_path, figures):  # noqa: F811
    # rows: GT a (10 voxels: 7 a, 2 b, 1 free), b (none), free (1000: 1 a, 999 free)
    cm = np.array([[7, 2, 1], [0, 0, 0], [1, 0, 999]])
    assert [plots.share_text(v) for v in (1.0, 0.996, 0.994, 0.004, 0.0)] == ["100", ">99", "99", "<1", ""]
    plots.plot_confusion(cm, ["a", "b", "free"], tmp_path / "c.png", "t")
    ax = figures["c.png"].axes[0]
    image = next(a for a in ax.get_children() if isinstance(a, AxesImage))
    arr = image.get_array()
    assert arr.mask[1].all() and not arr.mask[[0, 2]].any()  # no GT for b: a grey row
    np.testing.assert_allclose(arr[0], [7 / 10, 2 / 10, 1 / 10])
    np.testing.assert_allclose(arr[2], [1 / 1000, 0, 999 / 1000])
    texts = sorted((round(t.get_position()[1]), round(t.get_position()[0]), t.get_text()) for t in ax.texts)
    assert texts == [(0, 0, "70"), (0, 1, "20"), (0, 2, "10"), (2, 0, "<1"), (2, 2, ">99")]
    assert [t.get_text() for t in ax.get_yticklabels()] == ["a (10)", "b (no GT)", "free (1,000)"]


def test_a_summary_without_any_numbers_is_refused(sem_runs, tmp_path):
    s = json.loads((sem_runs / "sem" / "metrics_summary.json").read_text())
    s.pop("semantic")
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics_summary.json").write_text(json.dumps(s))
    with pytest.raises(ValueError, match=r"r/metrics_summary.json: neither instance occupancy numbers "
                                         r"\(field 'occupancy' is null\) nor Occ3D semantic ones"):
        tables.load_summary(tmp_path / "r")


def test_an_undefined_class_is_missing_and_said(sem_runs):
    s = json.loads((sem_runs / "sem" / "metrics_summary.json").read_text())
    s["semantic"]["IoU_per_class"]["trailer"] = None
    s["semantic"]["nan_classes"] = ["trailer"]
    t = tables.semantic_table([tables.Run("x", s)], P)
    assert t.value("x", "semantic.IoU_per_class.trailer") is None
    md = tables.to_markdown(t)
    row = next(line for line in md.splitlines() if line.startswith("| x |")).split(" | ")
    assert row[1 + 3 + NAMES.index("trailer")] == "–"
    assert "x: no GT and no prediction of trailer anywhere: – and left out of its mIoU." in md


def test_show_refuses_a_semantic_only_run_in_one_line(sem_runs, tmp_path, capsys):
    for sample in ("0", "worst:1"):
        out = str(tmp_path / "x.png")
        assert main(["show", str(sem_runs / "sem"), "--sample", sample, "--out", out]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and ("scored without instance metrics" in err[0]
                                  or "no run has instance occupancy" in err[0])
    assert not (tmp_path / "x.png").exists()


def test_the_rings_table_says_when_a_run_has_other_rings(sem_runs):
    a = json.loads((sem_runs / "sem" / "metrics_summary.json").read_text())
    b = json.loads(json.dumps(a))
    b["semantic"]["per_distance_bin"] = b["semantic"]["per_distance_bin"][:2]
    b["semantic"]["per_distance_bin"][1]["range_m"] = [20.0, None]
    t = tables.semantic_distance_table([tables.Run("a", a), tables.Run("b", b)])
    assert [c.header for c in t.columns][:4] == ["mIoU 0-20 m", "mIoU 20-30 m", "mIoU 30-40 m", "mIoU >=40 m"]
    note = ("b: scored with other rings (0-20 m, >=20 m); its columns are its rings in order, "
            "not the headers'.")
    assert note in t.notes
    assert t.value("b", "semantic.per_distance_bin.2.mIoU") is None  # it has two rings
    fscore = tables.to_markdown(tables.semantic_table([tables.Run("a", a)], P))
    assert "Metric_FScore (voxel centres, 0.6 m, the mean over samples)" in fscore
