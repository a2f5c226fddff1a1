"""Pins the run directory as score writes it: a refused, failed or interrupted re-score leaves the
previous results byte for byte (and does no work when the refusal needs no sample), a finished one
leaves no file of the earlier run beside its summary, and two runs into one OUT exclude each other."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import metrics.occupancy as occ
from guide_bench.cli import main
from guide_bench.core.errors import UserError
from guide_bench.core.protocol import load_protocol
from guide_bench.formats import run_dir
from tests.metrics_helpers import random_case, write_case

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture()
def scored(tmp_path):
    store, preds = random_case(5, n_samples=12)
    write_case(tmp_path, store, preds)
    out = tmp_path / "run"
    assert main(["score", str(tmp_path / "preds.pkl"), "--gt", str(tmp_path / "gt"), "--out", str(out),
                 "--no-progress"]) == 0
    files = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    want = {run_dir.SUMMARY, run_dir.DETAILS, run_dir.ANALYSIS, run_dir.PER_SAMPLE, run_dir.STATS}
    assert want <= set(files)
    return tmp_path, out, files


def _unchanged(out: Path, files: dict) -> None:
    now = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and not p.name.startswith(".")}
    assert now == files
    assert not [p for p in out.iterdir() if p.name.startswith((".tmp-", ".staging-"))]


def _rescore(d, out, *extra):
    return main(["score", str(d / "preds.pkl"), "--gt", str(d / "gt"), "--out", str(out), "--no-progress",
                 "--overwrite", "--bootstrap", "5", *extra])


def test_a_bad_sample_half_way_keeps_the_old_results(scored, monkeypatch):
    d, out, files = scored
    calls = []
    real = occ.checked_prediction

    def bad_at_seventh(pred, token, *a):
        calls.append(token)
        if len(calls) == 7:
            raise UserError(f"preds.pkl: sample {token}: field labels is broken")
        return real(pred, token, *a)

    monkeypatch.setattr(occ, "checked_prediction", bad_at_seventh)
    assert _rescore(d, out) == 1
    _unchanged(out, files)


def test_an_interrupted_rescore_keeps_the_old_results(scored, monkeypatch):
    d, out, files = scored
    calls = []
    real = occ.checked_prediction

    def interrupt_at_seventh(pred, token, *a):
        calls.append(token)
        if len(calls) == 7:
            raise KeyboardInterrupt
        return real(pred, token, *a)

    monkeypatch.setattr(occ, "checked_prediction", interrupt_at_seventh)
    assert _rescore(d, out, "--no-analysis") == 130
    _unchanged(out, files)


def test_a_refused_protocol_value_does_no_work_and_writes_nothing(scored, monkeypatch, capsys):
    d, out, files = scored
    raw = load_protocol().to_dict()
    raw["occupancy_map"]["tp_iou_strictly_greater"] = False
    proto = d / "protocol.json"
    proto.write_text(json.dumps(raw))
    monkeypatch.setattr(occ, "checked_prediction", lambda *a: pytest.fail("a sample was scored"))
    assert _rescore(d, out, "--protocol", str(proto)) == 1
    assert "strict IoU > t rule only" in capsys.readouterr().err
    _unchanged(out, files)
    fresh = d / "fresh"
    assert main(["score", str(d / "preds.pkl"), "--gt", str(d / "gt"), "--out", str(fresh),
                 "--protocol", str(proto), "--no-progress"]) == 1
    assert not (fresh / run_dir.SUMMARY).exists()


def test_a_ray_typo_is_refused_before_any_sample(scored, monkeypatch, capsys):
    d, out, files = scored
    monkeypatch.setattr(occ, "checked_prediction", lambda *a: pytest.fail("a sample was scored"))
    assert _rescore(d, out, "--ray", "--ray-gt", str(d / "no-such-dir")) == 1
    assert "--ray-gt" in capsys.readouterr().err
    _unchanged(out, files)


def test_a_rescore_without_analysis_removes_the_old_analysis(scored):
    d, out, _ = scored
    assert _rescore(d, out, "--no-analysis") == 0
    names = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    assert run_dir.SUMMARY in names and run_dir.ANALYSIS not in names and run_dir.PER_SAMPLE not in names
    s = json.loads((out / run_dir.SUMMARY).read_text())
    assert s["bootstrap"]["n"] == 5


def test_two_scores_into_one_out_one_is_refused(scored, tmp_path):
    """A second score while the first holds OUT: refused in one line naming the owner."""
    d, out, files = scored
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from guide_bench.core.outdir import own_out_dir\n"
         "with own_out_dir(sys.argv[1], 'score'):\n print('held', flush=True); time.sleep(60)", str(out)],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        r = subprocess.run([sys.executable, "-m", "guide_bench", "score", str(d / "preds.pkl"), "--gt",
                            str(d / "gt"), "--out", str(out), "--no-progress", "--overwrite"],
                           cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True,
                           text=True)
        assert r.returncode == 1
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and "is in use by `guide-bench score`" in err[0]
        assert f"pid {holder.pid}" in err[0]
        _unchanged(out, files)
    finally:
        holder.kill()
        holder.wait()


def test_a_failure_after_the_walk_keeps_the_old_results(scored, monkeypatch):
    """Ctrl-C in a late stage (here while the details are built; the issue saw it in the devkit
    stage): before, the old summary was already deleted."""
    import metrics.summary

    d, out, files = scored

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(metrics.summary, "build_details", interrupted)
    assert _rescore(d, out) == 130
    _unchanged(out, files)


def test_predictions_of_another_dataset_are_refused_before_any_sample(tmp_path, monkeypatch, capsys):
    import dataclasses

    from guide_bench.formats.gt_store import write_gt_store
    from guide_bench.formats.predictions import PredictionWriter

    store, preds = random_case(6, n_samples=4)
    fp = {"version": "v1.0-trainval", "n_samples": 4}
    store = dataclasses.replace(store, meta={**store.meta, "dataset": {**fp, "sha256": "a" * 64}})
    write_gt_store(tmp_path / "gt" / "gt_store_test.npz", store)
    meta = {"dataset": {**fp, "sha256": "b" * 64}}
    with PredictionWriter(tmp_path / "p.pkl", load_protocol(), meta=meta) as w:
        for token, plist in preds.items():
            w.add(token, [x[0] for x in plist], [x[1] for x in plist], [x[2] for x in plist])
    monkeypatch.setattr(occ, "checked_prediction", lambda *a: pytest.fail("a sample was scored"))
    assert main(["score", str(tmp_path / "p.pkl"), "--gt", str(tmp_path / "gt"), "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 1
    assert "made from another dataset" in capsys.readouterr().err
    assert not (tmp_path / "o" / run_dir.SUMMARY).exists()


# score in a child that SIGKILLs itself at a chosen point: in the walk (the 5th sample), inside
# the staged write (half of its 2nd JSON file written), or inside the commit (after the 2nd of
# the renames that replace the old results).
KILL_CHILD = """
import os, signal, sys
point = sys.argv[1]
def die():
    os.kill(os.getpid(), signal.SIGKILL)
import metrics.occupancy as occ, metrics.summary as summary, guide_bench.core.outdir as outdir
if point == "walk":
    real, n = occ.checked_prediction, [0]
    def dying(*a):
        n[0] += 1
        if n[0] == 5:
            die()
        return real(*a)
    occ.checked_prediction = dying
elif point == "write":
    real, n = summary.write_json, [0]
    def dying(path, data):
        n[0] += 1
        if n[0] == 2:
            open(path, "w").write('{"half": ')
            die()
        return real(path, data)
    summary.write_json = dying
else:
    real, n = os.replace, [0]
    def dying(a, b):
        real(a, b)
        if ".staging-" in str(a) and ".staging-" not in str(b):  # staged -> OUT: the commit
            n[0] += 1
            if n[0] == 2:
                die()
    outdir.os.replace = dying
from guide_bench.cli import main
raise SystemExit(main(sys.argv[2:]))
"""


def _outputs(out: Path) -> dict:
    """Every file under ``out`` (relative name -> bytes), the summary without its eval time."""
    files = {}
    for p in sorted(out.rglob("*")):
        if p.is_file():
            data = p.read_bytes()
            if p.name == run_dir.SUMMARY:
                s = json.loads(data)
                s.pop("eval_time_s")
                data = json.dumps(s).encode()
            files[p.relative_to(out).as_posix()] = data
    return files


@pytest.mark.parametrize("point", ["walk", "write", "commit"])
def test_score_killed_anywhere_keeps_or_finishes_the_results(scored, point):
    d, out, _ = scored
    before = _outputs(out)
    args = ["score", str(d / "preds.pkl"), "--gt", str(d / "gt"), "--out", str(out), "--no-progress"]
    killed = subprocess.run([sys.executable, "-c", KILL_CHILD, point, *args], cwd=ROOT, capture_output=True,
                            text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert killed.returncode == -9, killed.stderr
    left = _outputs(out)
    if point != "commit":  # killed before the commit point: the old results, whole
        assert {k: v for k, v in left.items() if not k.startswith(".")} == before
    assert main(args) == 0  # the rerun finishes or redoes the replacement, removes every temp
    assert _outputs(out) == before

