"""Pins the demo end to end on the tiny preset: every stage, its golden headline numbers and
main table row, the report, and resuming."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.demo import MODEL_RUNS, has_model
from guide_bench.formats.gt_store import read_gt_store
from metrics.schema import SUMMARY_SCHEMA

P = load_protocol()

# Golden numbers of `guide-bench demo --preset tiny` (seed 0), as raw fractions. A change of
# any of them means the synthetic data, the GT, the baseline or a metric changed: if on
# purpose, update them here with a line in the changelog below.
# Changelog:
# - 2026-12-16 (refactor, issue 10): pinned; values unchanged by the package layout move,
#   the config checks, the bootstrap through compute and the module splits.
# - 2026-12-16 (camera images, issue 13): the synthetic labels' hollowing keeps voxels that hold
#   a visible surface (synth-3), so GT and baseline change: mAP_occ^10 0.1569 -> 0.1453,
#   mIoU_10 0.1890 -> 0.1844, NDS 0.6694 -> 0.6740, AMOTA 0.7071 -> 0.7772.
GOLDEN = {
    "occupancy.mAP_occ.10": 0.14526740928612783,
    "occupancy.mAP_occ.8": 0.15806208008289538,
    "occupancy.mAP_occ.general": 0.09408872609905766,
    "occupancy.mAP.10.0.1": 0.20385512720689522,
    "occupancy.mAP.10.0.2": 0.13624685850537827,
    "occupancy.mAP.10.0.3": 0.09570024214610999,
    "occupancy.miou.mIoU_10": 0.1843626472896181,
    "occupancy.miou.general": 0.1590544871794872,
    "occupancy.crowding.low.mAP_0.1": 0.5791887125220461,
    "occupancy.crowding.medium.mAP_0.1": 0.1882729531759618,
    "occupancy.crowding.high.mAP_0.1": 0.23381821392776642,
    "detection.mAP": 0.6292717825252011,
    "detection.NDS": 0.6739926262029585,
    "tracking.AMOTA": 0.7772402597402597,
    "tracking.IDS": 3.0,
}
GOLDEN_CI95 = {
    "occupancy.mAP_occ.10": [0.14526740928612783, 0.17316740819459409],
    "occupancy.mAP_occ.8": [0.14299570417850313, 0.22837940073341564],
    "occupancy.miou.mIoU_10": [0.16807461629843368, 0.1905661166315244],
}
# - 2026-12-22 (Occ3D semantic metrics, issue 27): every score reads the Occ3D tree; the numbers
#   above unchanged; the semantic numbers of the degraded-gt run (its instances painted over free
#   space) and of the new degraded-gt-semantic run pinned in GOLDEN_SEMANTIC.
GOLDEN_SEMANTIC = {
    "degraded-gt:semantic.mIoU": 0.10844861605271654,
    "degraded-gt:semantic.geometry.IoU": 0.0633356790992259,
    "degraded-gt:semantic.fscore.F": 0.21299442230848178,
    "degraded-gt-semantic:semantic.mIoU": 0.4548025760855317,
    "degraded-gt-semantic:semantic.geometry.IoU": 0.7084459918268577,
    "degraded-gt-semantic:semantic.fscore.F": 0.9304839634282308,
}
GOLDEN_MAIN_ROW = ("| degraded-gt | 62.93 | 67.40 | 77.72 | 3 | 18.44 [16.81, 19.06] "
                   "| 15.81 [14.30, 22.84] | 14.53 [14.53, 17.32] |")

# synth, build-gt, baseline, score, the semantic baseline and its score, report; with the model:
# predict + score for three rows
N_STAGES = 7 + 5 * has_model()  # predict (Gaussians + boxes), 2 scores; predict + score untrained


def at(summary: dict, key: str):
    """A dotted summary key ("occupancy.mAP.10.0.1": keys may hold dots; "run:" prefixes dropped)."""
    node, key = summary, key.split(":", 1)[-1]
    while key:
        k = next(k for k in sorted(node, key=len, reverse=True) if key == k or key.startswith(k + "."))
        node, key = node[k], key[len(k) + 1:]
    return node


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--preset", "tiny", "--out", str(out), "--no-progress"]) == 0
    return out


def test_demo_writes_the_whole_chain(demo, capsys):
    run = demo / "runs" / "degraded-gt"
    s = json.loads((run / "metrics_summary.json").read_text())
    assert s["schema"] == SUMMARY_SCHEMA and s["n_samples"] == 12
    # the baseline is neither perfect nor useless on any headline number
    for value in (s["occupancy"]["mAP_occ"]["10"], s["occupancy"]["miou"]["mIoU_10"], s["detection"]["mAP"],
                  s["detection"]["NDS"], s["tracking"]["AMOTA"]):
        assert 0.02 < value < 0.98
    assert s["tracking"]["IDS"] > 0  # the baseline switches identities now and then
    assert s["inputs"]["nusc"]["split"] == "val"
    for name in ("results_nusc_detection.json", "results_nusc_tracking.json", "metrics_details.json"):
        assert (run / name).exists()
    rep = demo / "report"
    md = (rep / "report.md").read_text()
    assert "| degraded-gt |" in md and "GUIDE †" in md
    for png in ("bev_sample.png", "crowding.png", "per_class_ap.png", "pr_degraded-gt.png"):
        assert (rep / "plots" / png).read_bytes()[:4] == b"\x89PNG"
    main_csv = (rep / "tables" / "main.csv").read_text().splitlines()
    row = dict(zip(main_csv[0].split(","), main_csv[1].split(",")))
    assert float(row["detection.NDS"]) == s["detection"]["NDS"]  # raw values in CSV


def test_demo_golden_numbers(demo):
    s = json.loads((demo / "runs" / "degraded-gt" / "metrics_summary.json").read_text())

    got = {k: at(s, k) for k in GOLDEN}
    assert got == pytest.approx(GOLDEN, rel=1e-9, abs=1e-12)
    ci = s["bootstrap"]["ci95"]
    for k, want in GOLDEN_CI95.items():
        assert ci[k] == pytest.approx(want, rel=1e-9, abs=1e-12), k
    main_md = (demo / "report" / "tables" / "main.md").read_text()
    assert GOLDEN_MAIN_ROW in main_md.splitlines()


def test_demo_baseline_is_deterministic_and_boxes_match_the_gt(demo):
    from guide_bench.baseline import degraded_gt_predictions

    store = read_gt_store(demo / "gt")
    a, b = degraded_gt_predictions(store, P, seed=0), degraded_gt_predictions(store, P, seed=0)
    assert all(np.array_equal(a[t]["detections"]["boxes"], b[t]["detections"]["boxes"]) for t in a)
    with open(demo / "runs" / "degraded-gt" / "predictions.pkl", "rb") as f:  # our own file
        written = pickle.load(f)["results"]
    t = next(iter(a))
    np.testing.assert_allclose(written[t]["detections"]["boxes"], a[t]["detections"]["boxes"])
    other = degraded_gt_predictions(store, P, seed=1)
    assert any(not np.array_equal(a[t]["scores"], other[t]["scores"]) for t in a)


def test_demo_rerun_skips_finished_stages(demo, capsys):
    assert main(["demo", "--preset", "tiny", "--out", str(demo), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert out.count("done before, skipped") == N_STAGES
    assert "report: " in out and "| degraded-gt |" in out


def test_demo_report_shows_bootstrap_intervals(demo):
    s = json.loads((demo / "runs" / "degraded-gt" / "metrics_summary.json").read_text())
    lo, hi = s["bootstrap"]["ci95"]["occupancy.mAP_occ.10"]
    assert lo <= s["occupancy"]["mAP_occ"]["10"] <= hi
    assert f"[{100 * lo:.2f}, {100 * hi:.2f}]" in (demo / "report" / "tables" / "main.md").read_text()


def test_demo_redoes_stages_after_a_missing_output(demo, capsys):
    (demo / "runs" / "degraded-gt" / "predictions.pkl").unlink()
    assert main(["demo", "--preset", "tiny", "--out", str(demo), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert out.count("done before, skipped") == 2  # synth and build-gt; every later stage reruns
    assert f"[{N_STAGES}/{N_STAGES}] report    done in" in out


def test_demo_scores_every_run_on_the_occ3d_labels(demo):
    """Every run has Occ3D numbers: the instance runs painted over free space, the semantic
    baseline from its grids alone; the report has the semantic table and a confusion plot per run."""
    runs = demo / "runs"
    inst = json.loads((runs / "degraded-gt" / "metrics_summary.json").read_text())
    sem = json.loads((runs / "degraded-gt-semantic" / "metrics_summary.json").read_text())
    assert sem["occupancy"] is None and sem["n_samples"] == inst["n_samples"] == 12
    assert inst["semantic"]["protocol"]["mask"] == sem["semantic"]["protocol"]["mask"] == "camera"
    # both paint the same degraded-gt instances: over free space, or over the GT's thinned stuff
    # classes (object GT voxels cleared), so every object class has the same TP, FP and FN
    objects = list(P.detection_classes)  # the Occ3D names of classes 1..10
    for c in objects:
        assert inst["semantic"]["IoU_per_class"][c] == sem["semantic"]["IoU_per_class"][c], c
    stuff = [c for c in P.occ3d_classes[:-1] if c not in objects]
    assert all(inst["semantic"]["IoU_per_class"][c] == 0 for c in stuff)  # never predicted
    assert all(0.5 < sem["semantic"]["IoU_per_class"][c] < 1 for c in stuff)  # 15% thinned
    assert sem["semantic"]["mIoU"] > inst["semantic"]["mIoU"] > 0
    got = {k: at(s, k) for s, run in ((inst, "degraded-gt"), (sem, "degraded-gt-semantic"))
           for k in GOLDEN_SEMANTIC if k.startswith(run + ":")}
    assert got == pytest.approx(GOLDEN_SEMANTIC, rel=1e-9, abs=1e-12)
    rep = demo / "report"
    md = (rep / "report.md").read_text()
    table = (rep / "tables" / "semantic.md").read_text()
    assert "mIoU over 17 classes (free excluded), mask camera" in table
    assert "| degraded-gt |" in table and "| degraded-gt-semantic |" in table
    models = [r for pair in MODEL_RUNS for r in pair if r] if has_model() else []
    names = ["degraded-gt", "degraded-gt-semantic", *models]
    for name in names:
        assert (rep / "plots" / f"confusion_{name}.png").read_bytes()[:4] == b"\x89PNG"
        assert f"plots/confusion_{name}.png" in md
    main_md = (rep / "tables" / "main.md").read_text()
    assert "| degraded-gt-semantic |" + " – |" * 7 in main_md  # no instance numbers: missing


@pytest.mark.skipif(not has_model(), reason="needs torch and the shipped checkpoint")
def test_demo_scores_the_shipped_model_next_to_the_baseline(demo):
    md = (demo / "report" / "tables" / "main.md").read_text()
    for row in ("| degraded-gt |", "| guide-tiny-synth |", "| guide-tiny-synth-boxes |",
                "| guide-untrained |"):
        assert row in md
    trained = json.loads((demo / "runs" / "guide-tiny-synth" / "metrics_summary.json").read_text())
    assert trained["inputs"]["predictions"]["model"]["weights"] == "checkpoint"
    boxes = json.loads((demo / "runs" / "guide-tiny-synth-boxes" / "metrics_summary.json").read_text())
    assert boxes["inputs"]["predictions"]["model"]["voxels_from"] == "boxes"
    untrained = json.loads((demo / "runs" / "guide-untrained" / "metrics_summary.json").read_text())
    assert untrained["inputs"]["predictions"]["model"]["weights"] == "random weights"


def test_docs_list_the_demo_stages_it_runs():
    """docs/report.md's stage table names every stage `demo` runs, in order (12 with the model)."""
    import re
    from pathlib import Path

    from guide_bench.demo import stage_names

    root = Path(__file__).resolve().parent.parent
    demo_doc = (root / "docs" / "report.md").read_text().split("# The demo", 1)[1]
    rows = re.findall(r"^\| (\d+) ([\w:-]+) \|", demo_doc, flags=re.M)
    assert [int(k) for k, _ in rows] == list(range(1, len(rows) + 1))
    assert [name for _, name in rows] == stage_names(True) and len(rows) == 12
    assert len(stage_names(False)) == 7 and "stage 7 of 7" in demo_doc
    # the extras install from the clone (the package is not on an index); predict and train's
    # messages are another change's
    others = {"predict.py", "train.py"}
    for path in [root / "README.md", *(root / "docs").glob("*.md"), *(root / "guide_bench").rglob("*.py")]:
        assert path.name in others or "pip install 'guide-bench[" not in path.read_text(), path
