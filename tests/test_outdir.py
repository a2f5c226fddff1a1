"""guide_bench.core.outdir: one run per output directory, no litter, old or new results."""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from guide_bench.core.outdir import (
    COMMIT_NAME,
    LOCK_NAME,
    OutDirInUse,
    own_out_dir,
    own_out_file,
    private_temp_dir,
    stage_and_replace,
)
from tests.outdir_helpers import REPO, held, start_holder


def _holder(out: Path) -> subprocess.Popen:
    return start_holder(out, "score")


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_second_process_refused_with_one_line(tmp_path):
    out = tmp_path / "out"
    holder = _holder(out)
    try:
        with pytest.raises(OutDirInUse) as e, own_out_dir(out, "build-gt"):
            pass
        msg = str(e.value)
        assert msg == (f"{out} is in use by `guide-bench score` (pid {holder.pid}, since "
                       f"{json.loads((out / LOCK_NAME).read_text())['since']}); "
                       "wait for it or choose another --out")
        assert "\n" not in msg
    finally:
        holder.stdin.close()
        holder.wait(10)
    assert not (out / LOCK_NAME).exists()  # released at exit
    with own_out_dir(out, "build-gt"):  # free again
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()


RACER = textwrap.dedent("""
    import sys, time
    from guide_bench.core.outdir import OutDirInUse, own_out_dir
    start = float(sys.argv[2])
    while time.time() < start:
        pass
    try:
        with own_out_dir(sys.argv[1], "score"):
            time.sleep(1.0)
        print("owned")
    except OutDirInUse as e:
        print("refused", e)
""")


def test_racing_processes_one_refused(tmp_path):
    """Two processes start at the same moment: exactly one owns OUT, the other is refused."""
    import time

    out = tmp_path / "out"
    start = str(time.time() + 1.5)
    procs = [subprocess.Popen([sys.executable, "-c", RACER, str(out), start], cwd=REPO, text=True,
                              stdout=subprocess.PIPE) for _ in range(2)]
    lines = sorted(p.communicate(timeout=30)[0].strip() for p in procs)
    assert lines[0] == "owned"
    assert lines[1].startswith(f"refused {out} is in use by `guide-bench score` (pid ")
    assert lines[1].endswith("wait for it or choose another --out")


def test_lock_of_killed_process_taken_over(tmp_path, caplog):
    out = tmp_path / "out"
    holder = _holder(out)
    holder.kill()
    holder.wait(10)
    assert json.loads((out / LOCK_NAME).read_text())["pid"] == holder.pid  # left behind
    with caplog.at_level(logging.INFO, "guide_bench.core.outdir"), own_out_dir(out, "score"):
        assert json.loads((out / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert f"pid {holder.pid}" in caplog.text and "no longer running" in caplog.text


@pytest.mark.parametrize("content", ["{not json", "", "[1, 2]"])
def test_stale_or_unparsable_lock_file_taken_over(tmp_path, content):
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK_NAME).write_text(content)
    with own_out_dir(out, "score"):
        assert json.loads((out / LOCK_NAME).read_text())["command"] == "score"


def test_stale_lock_of_dead_pid_record(tmp_path, caplog):
    out = tmp_path / "out"
    out.mkdir()
    pid = _dead_pid()
    (out / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": socket.gethostname(),
                                             "command": "score", "since": "2026-01-01T00:00:00"}))
    with caplog.at_level(logging.INFO, "guide_bench.core.outdir"), own_out_dir(out, "build-gt"):
        pass
    assert f"pid {pid}" in caplog.text
    assert not (out / LOCK_NAME).exists()


def test_released_on_exception_and_interrupt(tmp_path):
    out = tmp_path / "out"
    for exc in (ValueError("bad"), KeyboardInterrupt()):
        with pytest.raises(type(exc)), own_out_dir(out, "score"):
            raise exc
        assert not (out / LOCK_NAME).exists()


def test_reentrant_in_one_process(tmp_path):
    out = tmp_path / "out"
    with own_out_dir(out, "demo"), own_out_dir(out / "." , "score"):
        assert (out / LOCK_NAME).exists()
    assert not (out / LOCK_NAME).exists()


def test_stale_temps_removed_on_acquisition(tmp_path, caplog):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".tmp-score-123-abcd").mkdir()
    (out / ".tmp-score-123-abcd" / "results_nusc_detection.json").write_text("{}")
    (out / ".staging-77").mkdir()
    (out / ".gt_store_val.npz.k3j2.tmp").write_bytes(b"x" * 1000)
    keep = ["gt_store_val.npz", ".hidden", "notes.tmp", "scene-0001"]
    for name in keep[:3]:
        (out / name).write_text("keep")
    (out / "scene-0001").mkdir()
    with caplog.at_level(logging.INFO, "guide_bench.core.outdir"), own_out_dir(out, "build-gt"):
        assert sorted(p.name for p in out.iterdir()) == sorted([*keep, LOCK_NAME])
    assert "removed 3 temporary file(s)" in caplog.text
    assert ".gt_store_val.npz.k3j2.tmp" in caplog.text


def test_atomic_temps_below_out_removed_but_not_in_another_runs_dir(tmp_path):
    out = tmp_path / "out"
    (out / "scene-1" / "tok").mkdir(parents=True)
    (out / "scene-1" / "tok" / ".labels.npz.x1y2.tmp").write_text("half")
    (out / "scene-1" / "tok" / "labels.npz").write_text("keep")
    with held(out / "gt", "build-gt"):
        (out / "gt" / "s").mkdir(parents=True)
        (out / "gt" / "s" / ".labels.npz.live.tmp").write_text("a live run's")
        with own_out_dir(out, "demo"):
            assert not (out / "scene-1" / "tok" / ".labels.npz.x1y2.tmp").exists()
            assert (out / "scene-1" / "tok" / "labels.npz").exists()
            assert (out / "gt" / "s" / ".labels.npz.live.tmp").exists()


def test_out_file_lock_and_its_temps(tmp_path):
    preds = tmp_path / "preds.pkl"
    (tmp_path / ".preds.pkl.ab12cd.tmp").write_text("half")
    (tmp_path / ".other.pkl.ab12cd.tmp").write_text("another file's")
    with held(preds, "predict", "file") as holder:
        with pytest.raises(OutDirInUse, match=rf"^{preds} is in use by `guide-bench predict` "
                                              rf"\(pid {holder.pid}, since .*\); wait for it"), \
                own_out_file(preds, "predict"):
            pass
    assert not (tmp_path / ".preds.pkl.ab12cd.tmp").exists()  # the holder removed it
    assert (tmp_path / ".other.pkl.ab12cd.tmp").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.pkl.ab12cd.tmp"]


def test_private_temp_dir_removed_also_on_error(tmp_path):
    out = tmp_path / "out"
    with own_out_dir(out, "score"):
        with private_temp_dir(out) as tmp:
            assert tmp.parent == out and tmp.name.startswith(f".tmp-score-{os.getpid()}-")
            (tmp / "part.json").write_text("{}")
        assert not tmp.exists()
        with pytest.raises(KeyboardInterrupt), private_temp_dir(out) as tmp2:
            raise KeyboardInterrupt
        assert not tmp2.exists()


def test_private_temp_dir_needs_the_lock(tmp_path):
    with pytest.raises(RuntimeError, match="own_out_dir"), private_temp_dir(tmp_path):
        pass


def _results(out: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in out.iterdir() if not p.name.startswith(".")}


def test_replace_at_end_with_a_family_of_everything_keeps_the_control_files(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.json").write_text("old")
    with own_out_dir(out, "report"):
        with stage_and_replace(out, ["*", "**/*"]) as stage:
            (stage / "new.json").write_text("new")
        assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME, "new.json"]


def test_replace_at_end(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results_a.json").write_text("old a")
    (out / "results_b.json").write_text("old b")
    (out / "other.txt").write_text("not of the family")
    with own_out_dir(out, "score"):
        with stage_and_replace(out, ["results_*.json"]) as stage:
            (stage / "results_a.json").write_text("new a")
            (stage / "results_c.json").write_text("new c")
            assert _results(out)["results_b.json"] == "old b"  # nothing removed before the end
        assert _results(out) == {"results_a.json": "new a", "results_c.json": "new c",
                                 "other.txt": "not of the family"}
        assert not any(p.name.startswith(".staging-") for p in out.iterdir())
        assert not (out / COMMIT_NAME).exists()


@pytest.mark.parametrize("exc", [ValueError("bad input"), KeyboardInterrupt()])
def test_failed_run_keeps_old_results(tmp_path, exc):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results_a.json").write_text("old a")
    with pytest.raises(type(exc)), own_out_dir(out, "score"):
        with stage_and_replace(out, ["results_*.json"]) as stage:
            (stage / "results_a.json").write_text("half")
            raise exc
    assert sorted(p.name for p in out.iterdir()) == ["results_a.json"]
    assert (out / "results_a.json").read_text() == "old a"


KILLED = textwrap.dedent("""
    import os, signal, sys
    from guide_bench.core import outdir
    out, when = sys.argv[1], sys.argv[2]
    real = os.replace
    n = [0]
    def replace(src, dst):
        if when == "after-commit" and str(dst).endswith("results_b.json"):
            os.kill(os.getpid(), signal.SIGKILL)  # between two renames after the commit point
        real(src, dst)
    outdir.os.replace = replace
    with outdir.own_out_dir(out, "score"):
        with outdir.stage_and_replace(out, ["results_*.json"]) as stage:
            for k in "abc":
                (stage / f"results_{k}.json").write_text("new " + k)
            if when == "before-commit":
                os.kill(os.getpid(), signal.SIGKILL)
""")


@pytest.mark.parametrize("when", ["before-commit", "after-commit"])
def test_kill_during_replace_repaired_by_next_run(tmp_path, when):
    out = tmp_path / "out"
    out.mkdir()
    for k in "abd":
        (out / f"results_{k}.json").write_text("old " + k)
    p = subprocess.run([sys.executable, "-c", KILLED, str(out), when], cwd=REPO)
    assert p.returncode == -9
    left = _results(out)
    if when == "after-commit":
        assert left["results_a.json"] == "new a" and left["results_b.json"] == "old b"  # mixed
        assert (out / COMMIT_NAME).exists()
    with own_out_dir(out, "score"):  # the next run of any command into OUT repairs it
        pass
    want = ({f"results_{k}.json": "new " + k for k in "abc"} if when == "after-commit"
            else {f"results_{k}.json": "old " + k for k in "abd"})
    assert _results(out) == want
    assert sorted(p.name for p in out.iterdir()) == sorted(want)  # no staging dir, no record, no lock


def test_out_created_for_a_run_that_wrote_nothing_is_removed(tmp_path):
    with pytest.raises(ValueError), own_out_dir(tmp_path / "new", "build-gt"):
        raise ValueError("bad input")
    assert not (tmp_path / "new").exists()
    with own_out_dir(tmp_path / "kept", "build-gt"):
        (tmp_path / "kept" / "x").write_text("a result")
    assert (tmp_path / "kept" / "x").exists()
    (tmp_path / "old").mkdir()
    with own_out_dir(tmp_path / "old", "build-gt"):
        pass
    assert (tmp_path / "old").is_dir()  # it was there before the run
