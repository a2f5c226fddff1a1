"""``guide-bench compare`` of scored run directories: occupancy_stats.npz, the GT check, the
paired bootstrap of every headline number, comparison.json / .md and the printed signs."""

from __future__ import annotations

import json
import math
import zipfile

import numpy as np
import pytest

from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.predictions import read_predictions
from metrics import accumulate, compute
from metrics.bootstrap import paired_bootstrap_all
from metrics.data_classes import _ARRAY_FIELDS
from metrics.stats_file import FILENAME, read_occupancy_stats, write_occupancy_stats
from reports.comparison import signed_pct
from tests.metrics_helpers import random_case, write_case, write_preds

P = load_protocol()


def score_with_stats(d, preds_name, out):
    """score (which writes occupancy_stats.npz beside the summary); the statistics it holds."""
    assert main(["score", str(d / preds_name), "--gt", str(d / "gt"), "--out", str(out), "--no-progress",
                 "--no-analysis", "--allow-missing"]) == 0
    return accumulate(read_gt_store(d / "gt"), read_predictions(d / preds_name, P), P)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    d = tmp_path_factory.mktemp("compare")
    store, preds = random_case(21, n_samples=12)
    write_case(d, store, preds)
    worse = {t: [(lbl, s, v[: len(v) // 3]) for lbl, s, v in plist] for t, plist in preds.items()}
    write_preds(d / "worse.pkl", dict(list(worse.items())[:-1]))  # one sample left out
    stats = {name: score_with_stats(d, f"{name}.pkl", d / "runs" / name) for name in ("preds", "worse")}
    return d, store, stats


def test_stats_file_round_trips_exactly(case, tmp_path):
    d, store, stats = case
    back, meta = read_occupancy_stats(d / "runs" / "preds" / FILENAME)
    st = stats["preds"]
    for name in _ARRAY_FIELDS:
        a, b = getattr(st, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert (back.class_names, back.thresholds, back.miou_classes) == (st.class_names, st.thresholds,
                                                                      st.miou_classes)
    assert meta["sample_tokens"] == store.sample_token.tolist()
    assert compute(back, P).summary() == compute(st, P).summary()
    # deterministic bytes
    write_occupancy_stats(tmp_path / "x.npz", st, store.sample_token, meta["inputs"])
    assert (tmp_path / "x.npz").read_bytes() == (d / "runs" / "preds" / FILENAME).read_bytes()


def test_stats_file_rejects_other_files(case, tmp_path):
    d, store, stats = case
    (tmp_path / "t.npz").write_text("not a zip")
    with pytest.raises(ValueError, match="t.npz: corrupt occupancy statistics"):
        read_occupancy_stats(tmp_path / "t.npz")
    with pytest.raises(ValueError, match="not a guide-bench occupancy statistics file"):
        read_occupancy_stats(d / "gt" / "gt_store_test.npz")
    # one field with a wrong shape: named
    src = d / "runs" / "preds" / FILENAME
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(tmp_path / "bad.npz", "w") as zout:
        for item in zin.namelist():
            if item == "pred_tp.npy":
                import io

                buf = io.BytesIO()
                np.save(buf, np.zeros((3, 3), bool))
                zout.writestr(item, buf.getvalue())
            else:
                zout.writestr(item, zin.read(item))
    with pytest.raises(ValueError, match=r"bad.npz: field pred_tp is bool\(3, 3\), expected"):
        read_occupancy_stats(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="re-weighted"):
        write_occupancy_stats(tmp_path / "w.npz", stats["preds"].reweighted(np.ones(12, np.int64)),
                              store.sample_token)


def test_compare_run_directories_equals_compare_of_the_prediction_files(case, tmp_path, capsys):
    d, _, stats = case
    runs = [str(d / "runs" / "preds"), str(d / "runs" / "worse")]
    assert main(["compare", *runs, "--n", "30", "--no-progress", "--out", str(tmp_path / "c")]) == 0
    from_runs = capsys.readouterr().out.splitlines()
    assert main(["compare", str(d / "preds.pkl"), str(d / "worse.pkl"), "--gt", str(d / "gt"), "--n", "30",
                 "--no-progress", "--allow-missing", "--out", str(tmp_path / "f")]) == 0
    from_files = capsys.readouterr().out.splitlines()
    assert from_runs[:2] == from_files[:2]
    assert from_runs[0].startswith("occupancy.mAP_occ.10: A 7.54  B 2.52  A-B +5.02 (95% CI [+4.11, +10.11]")
    assert from_runs[1].startswith("A beats B")
    comp = json.loads((tmp_path / "c" / "comparison.json").read_text())
    want = paired_bootstrap_all(stats["preds"], stats["worse"], P, 30, 0)
    assert comp["key"] == "occupancy.mAP_occ.10" and set(comp["results"]) == set(want)
    for k in ("occupancy.mAP_occ.10", "occupancy.miou.mIoU_10", "occupancy.AP.car.0.1"):
        got, w = comp["results"][k], want[k]
        assert got["diff"] == w["a"] - w["b"] and got["ci95"] == w["ci95"]
        assert got["p_a_not_better"] == w["p_a_not_better"]
    assert comp["a"]["kind"] == "run" and comp["b"]["name"] == "worse"
    assert comp["bootstrap"] == {"n": 30, "seed": 0, "unit": "scene", "n_scenes": 3}
    md = (tmp_path / "c" / "comparison.md").read_text()
    r = comp["results"]["occupancy.mAP_occ.10"]
    lo, hi = r["ci95"]
    assert (f"| **occupancy.mAP_occ.10** | {100 * r['a']:.2f} | {100 * r['b']:.2f} | "
            f"{100 * r['diff']:+.2f} | [{100 * lo:+.2f}, {100 * hi:+.2f}] | {r['p_a_not_better']:.3f} | "
            "A beats B |") in md
    assert "| occupancy.crowding.low.mAP_0.1 |" in md and ".AP.car" not in md


def test_compare_refuses_runs_on_other_gt_or_stale_stats(case, tmp_path, capsys):
    import shutil

    d, _, _ = case
    other = tmp_path / "other"
    shutil.copytree(d / "runs" / "worse", other)
    s = json.loads((other / "metrics_summary.json").read_text())
    s["inputs"]["gt_store"]["sha256"] = "e" * 64
    (other / "metrics_summary.json").write_text(json.dumps(s))
    out = tmp_path / "c"
    assert main(["compare", str(d / "runs" / "preds"), str(other), "--n", "5", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "the files are of two scorings" in err  # the stats file records the real GT's hash
    stats, meta = read_occupancy_stats(other / FILENAME)
    write_occupancy_stats(other / FILENAME, stats, read_gt_store(d / "gt").sample_token,
                          dict(meta["inputs"], gt_store_sha256="e" * 64))
    assert main(["compare", str(d / "runs" / "preds"), str(other), "--n", "5", "--out", str(out)]) == 1
    assert "were scored on different GT stores" in capsys.readouterr().err
    (other / FILENAME).unlink()
    assert main(["compare", str(d / "runs" / "preds"), str(other), "--n", "5", "--out", str(out)]) == 1
    assert f"{other / FILENAME} does not exist: score the run again" in capsys.readouterr().err
    assert not out.exists()
    # a prediction file needs --gt; a bad --n is refused by the parser
    assert main(["compare", str(d / "preds.pkl"), str(d / "runs" / "preds"), "--out", str(out)]) == 1
    assert "--gt is needed" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["compare", str(d / "runs" / "preds"), str(d / "runs" / "worse"), "--n", "1"])
    assert "argument --n: must be an integer >= 2, got 1" in capsys.readouterr().err


def test_signed_differences_show_the_sign_of_small_bounds():
    assert signed_pct(0.0068) == "+0.68"
    assert signed_pct(-0.0068) == "-0.68"
    assert signed_pct(0.00001) == "+0.001"  # x100 = 0.001: two decimals would print +0.00
    assert signed_pct(-0.0000004) == "-0.00004"
    assert signed_pct(0.0) == "0.00"  # an exact zero has no sign
    assert signed_pct(float("nan")) == "n/a" and signed_pct(None) == "n/a"
    assert signed_pct(1e-12).startswith("+0.0000")  # at most 6 decimals, the sign still shown
    assert not math.isnan(float(signed_pct(1e-12)))


def test_score_writes_the_occupancy_stats(case, tmp_path):
    d, _, stats = case
    assert main(["score", str(d / "preds.pkl"), "--gt", str(d / "gt"), "--out", str(tmp_path / "r"),
                 "--no-progress", "--no-analysis"]) == 0
    back, meta = read_occupancy_stats(tmp_path / "r" / FILENAME)
    assert np.array_equal(back.pred_score, stats["preds"].pred_score)
    s = json.loads((tmp_path / "r" / "metrics_summary.json").read_text())
    assert meta["inputs"] == {"gt_store_sha256": s["inputs"]["gt_store"]["sha256"],
                              "predictions_sha256": s["inputs"]["predictions"]["sha256"]}
