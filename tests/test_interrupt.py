"""Ctrl-C: a real SIGINT to a `build-gt --workers 2` subprocess stops it within seconds with one
line and status 130, and the rerun resumes to the same bytes; every command's message."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from guide_bench.cli import main
from guide_bench.core import interrupt
from guide_bench.core.protocol import load_protocol
from tests.build_gt_helpers import tree_bytes

synth = pytest.importorskip("guide_bench.synth")
ROOT = Path(__file__).resolve().parents[1]

# The real CLI in a child process, each sample slowed to 0.4 s so that the SIGINT lands mid-run;
# the fork-started workers inherit the slowed function. SIGINT gets Python's usual handler even
# if the test runner was started with SIGINT ignored (a background job).
CHILD = textwrap.dedent("""
    import signal, sys, time
    signal.signal(signal.SIGINT, signal.default_int_handler)
    import gt_builder.runner as runner
    real = runner.process_sample
    def slow(*a, **k):
        time.sleep(0.4)
        return real(*a, **k)
    runner.process_sample = slow
    from guide_bench.cli import main
    raise SystemExit(main(sys.argv[1:]))
""")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    synth.generate(root, load_protocol(), "tiny", seed=0)
    return root


def build_args(tiny, out, workers):
    return ["build-gt", "--nusc", str(tiny), "--version", "v1.0-trainval", "--occ3d", str(tiny / "gts"),
            "--out", str(out), "--split", "val", "--workers", str(workers), "--no-progress"]


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigint_stops_build_gt_workers_with_one_line_and_resumes_byte_exact(tiny, tmp_path, capsys):
    ref, out = tmp_path / "ref", tmp_path / "out"
    assert main(build_args(tiny, ref, 1)) == 0
    capsys.readouterr()
    env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_NUM_THREADS="1")
    # a session of its own: killpg sends the SIGINT to the main process and both workers, as a
    # terminal's Ctrl-C does
    child = subprocess.Popen([sys.executable, "-c", CHILD, *build_args(tiny, out, 2)], cwd=ROOT,
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(list(out.glob("*/*/labels.npz"))) < 3:
            assert child.poll() is None, child.communicate()
            assert time.monotonic() < deadline, "build-gt wrote no labels in 120 s"
            time.sleep(0.05)
        os.killpg(child.pid, signal.SIGINT)
        t0 = time.monotonic()
        _, err = child.communicate(timeout=20)
        stop_s = time.monotonic() - t0
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    assert child.returncode == 130
    assert stop_s < 10
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    n = int(lines[0].split("interrupted after ")[1].split(" ")[0])
    assert lines[0] == f"guide-bench build-gt: interrupted after {n} of 12 samples; rerun to resume"
    assert 0 <= n < 12
    deadline = time.monotonic() + 5
    while _group_alive(child.pid) and time.monotonic() < deadline:  # the workers are gone too
        time.sleep(0.05)
    assert not _group_alive(child.pid)
    assert not (out / "gt_store_val.npz").exists()
    # the rerun resumes and ends with exactly the bytes of an uninterrupted run (a worker
    # terminated mid-write leaves only a temp file, never a half labels.npz; the rerun removes it)
    assert main(build_args(tiny, out, 2)) == 0
    assert "skipped" in capsys.readouterr().out
    assert not list(out.rglob("*.tmp"))
    assert tree_bytes(out) == tree_bytes(ref)


def _raise_on_call(k: int, real):
    """A wrapper of ``real`` whose k-th call on the main thread raises KeyboardInterrupt (a Ctrl-C
    at that point: Python delivers SIGINT to the main thread only; score's analysis thread also
    reads samples, and its calls neither count nor raise)."""
    import threading

    calls = []

    def f(*a, **kw):
        if threading.current_thread() is threading.main_thread():
            calls.append(1)
            if len(calls) == k:
                raise KeyboardInterrupt
        return real(*a, **kw)
    return f


def test_synth_interrupt_message(tmp_path, monkeypatch, capsys):
    from guide_bench.synth import dataset

    monkeypatch.setattr(dataset, "scene_job_resumable", _raise_on_call(2, dataset.scene_job_resumable))
    assert main(["synth", "--out", str(tmp_path / "d"), "--preset", "tiny"]) == 130
    assert capsys.readouterr().err.splitlines()[-1] == \
        "guide-bench synth: interrupted after 1 of 2 scenes; rerun to resume"


def test_score_interrupt_message(tiny, tmp_path, monkeypatch, capsys):
    import metrics.occupancy as occ
    from guide_bench.baseline import write_baseline
    from guide_bench.formats.gt_store import read_gt_store

    gt = tmp_path / "gt"
    assert main(build_args(tiny, gt, 1)) == 0
    write_baseline(read_gt_store(gt), tmp_path / "p.pkl", load_protocol(), seed=0)
    capsys.readouterr()
    monkeypatch.setattr(occ, "checked_prediction", _sigint_on_call(5, occ.checked_prediction))
    assert main(["score", str(tmp_path / "p.pkl"), "--gt", str(gt), "--out", str(tmp_path / "run"),
                 "--no-progress"]) == 130
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and re.fullmatch(r"guide-bench score: interrupted after [2-9] of 12 samples; "
                                          r"nothing written", err[0]), err
    assert not (tmp_path / "run" / "metrics_summary.json").exists()  # the lock's folder may stay


def _sigint_on_call(k: int, real):
    """A wrapper of ``real`` whose k-th call, on whichever thread, sends this process a real
    SIGINT (Ctrl-C) and waits for the main thread to take it: score walks samples on threads."""
    import threading

    calls, lock = [], threading.Lock()

    def f(*a, **kw):
        with lock:
            calls.append(1)
            n = len(calls)
        if n == k:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)
        return real(*a, **kw)

    return f


def test_ceiling_and_demo_interrupt_messages(tiny, tmp_path, monkeypatch, capsys):
    from guide_bench.core import geometry

    gt = tmp_path / "gt"
    assert main(build_args(tiny, gt, 1)) == 0
    capsys.readouterr()
    # ceiling --repr box calls box_voxels once per sample
    monkeypatch.setattr(geometry, "box_voxels", _raise_on_call(3, geometry.box_voxels))
    assert main(["ceiling", "--gt", str(gt), "--repr", "box", "--out", str(tmp_path / "c"),
                 "--no-progress"]) == 130
    assert capsys.readouterr().err.splitlines() == \
        ["guide-bench ceiling: interrupted after 2 of 12 samples; rerun to resume"]
    # the demo: an interrupt between the counted loops names the stage
    import guide_bench.baseline as baseline

    monkeypatch.setattr(baseline, "write_baseline", _raise_on_call(1, baseline.write_baseline))
    from guide_bench import demo

    # 7 (the semantic baseline and its score among them) + predict (Gaussians and boxes in one
    # pass) + 2 scores, + predict and score untrained
    stages = 12 if demo.has_model() else 7
    assert main(["demo", "--preset", "tiny", "--out", str(tmp_path / "demo"), "--no-progress"]) == 130
    assert capsys.readouterr().err.splitlines()[-1] == \
        f"guide-bench demo: interrupted after 2 of {stages} stages; rerun to resume"


def test_progress_counts_finished_items_and_forgets_finished_loops():
    interrupt.reset()
    assert interrupt.message() == "interrupted"
    seen = []
    with pytest.raises(KeyboardInterrupt):
        for i in interrupt.Progress(range(10), disable=True, resumable=True):
            for _ in interrupt.Progress(range(3), unit="resamples", disable=True):
                pass  # finished: forgotten
            if i == 4:
                raise KeyboardInterrupt  # items 0..3 finished, 4 not
            seen.append(i)
    assert seen == [0, 1, 2, 3]
    assert interrupt.message() == "interrupted after 4 of 10 samples; rerun to resume"
    interrupt.reset()
    with interrupt.Counter(5, "stages") as c:
        c.advance(2)
    assert interrupt.message() == "interrupted"  # left normally: forgotten
