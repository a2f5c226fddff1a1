"""Issue 28 at the command level: one run per output, no litter a rerun keeps, workers that die
with their parent, one line for bad input."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from gt_builder.runner import run_build
from guide_bench.cli import main
from guide_bench.core.outdir import LOCK_NAME, OutDirInUse
from tests.build_gt_helpers import P, small_dataset, tree_bytes
from tests.outdir_helpers import REPO, held


def build(samples, out, **kw):
    kw.setdefault("workers", 1)
    return run_build(samples, out, split="val", source="infos", protocol=P, progress=False, **kw)


# ------------------------------------------------------------------------ one run per output


def test_build_gt_refused_while_another_run_owns_out(tmp_path, capsys):
    samples, occ3d, infos = small_dataset(tmp_path / "data")
    out = tmp_path / "gt"
    with held(out, "build-gt") as holder:
        code = main(["build-gt", "--infos", str(infos), "--occ3d", str(occ3d), "--out", str(out),
                     "--no-progress", "--workers", "1"])
        err = capsys.readouterr().err.strip()
        assert code == 1 and "\n" not in err
        assert err.startswith(f"guide-bench build-gt: error: {out} is in use by `guide-bench build-gt` "
                              f"(pid {holder.pid}, since ")
        assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # nothing written
    assert build(samples, out).ok  # free again once the other run ends


def test_synth_refused_while_another_run_owns_out(tmp_path):
    from guide_bench import synth

    with held(tmp_path / "data", "synth"), pytest.raises(OutDirInUse, match="`guide-bench synth`"):
        synth.generate(tmp_path / "data", "tiny")


def test_predict_refused_while_another_run_writes_the_same_file(tmp_path, capsys):
    out = tmp_path / "preds.pkl"
    with held(out, "predict", "file") as holder:
        code = main(["predict", "--nusc", str(tmp_path), "--out", str(out), "--no-progress"])
        err = capsys.readouterr().err.strip()
    assert code == 1 and "\n" not in err
    assert f"{out.absolute()} is in use by `guide-bench predict` (pid {holder.pid}" in err


# ------------------------------------------------------------------------ stale temps


def test_build_gt_rerun_removes_the_temps_of_a_killed_run(tmp_path):
    samples, _, _ = small_dataset(tmp_path / "data")
    out = tmp_path / "gt"
    build(samples, out)
    want = tree_bytes(out)
    (out / ".gt_store_val.npz.k3j2x9.tmp").write_bytes(b"\0" * 4096)  # killed inside the store write
    kept = next(out.rglob("labels.npz"))  # a sample the rerun skips (its file is intact)
    (kept.parent / ".labels.npz.q1w2e3.tmp").write_bytes(b"half")
    again = build(samples, out)
    assert again.skipped == len(samples)
    assert tree_bytes(out) == want


def test_synth_rerun_removes_the_temps_of_a_killed_run(tmp_path):
    from guide_bench import synth

    out = tmp_path / "data"
    (out / "v1.0-trainval").mkdir(parents=True)
    (out / "v1.0-trainval" / ".sample.json.a1b2c3.tmp").write_text("[")
    (out / ".nuscenes_infos_val.pkl.a1b2c3.tmp").write_bytes(b"half")
    synth.generate(out, "tiny", sensor_files=False)
    assert not [p for p in out.rglob("*.tmp")]


def test_predict_rerun_removes_the_temps_of_a_killed_run(tmp_path, capsys):
    out = tmp_path / "preds.pkl"
    parts = tmp_path / "preds.pkl.parts"
    parts.mkdir()
    (parts / "scene-a.pkl").write_bytes(b"a finished part, kept for the resume")
    (parts / ".scene-b.pkl.x8y9z0.tmp").write_bytes(b"half")
    (tmp_path / ".preds.pkl.x8y9z0.tmp").write_bytes(b"half")
    # refused after the lock is taken (no data given), which is enough to sweep
    assert main(["predict", "--out", str(out), "--no-progress"]) == 1
    assert "give exactly one of --nusc" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["preds.pkl.parts", "scene-a.pkl"]


# ------------------------------------------------------------------------ workers and signals

# The real CLI in a child process; every sample takes SLOW_S seconds, so the run is mid-way when
# the test signals it (fork-started workers inherit the slowed function).
SLOW_CHILD = textwrap.dedent("""
    import sys, time
    import gt_builder.runner as runner
    real = runner.process_sample
    def slow(*a, **k):
        time.sleep(float(sys.argv[1]))
        return real(*a, **k)
    runner.process_sample = slow
    from guide_bench.cli import main
    raise SystemExit(main(sys.argv[2:]))
""")


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _start_slow_build(tmp_path, slow_s: float):
    samples, occ3d, infos = small_dataset(tmp_path / "data", n_samples=8)
    out = tmp_path / "gt"
    args = ["build-gt", "--infos", str(infos), "--occ3d", str(occ3d), "--out", str(out), "--workers", "2",
            "--no-progress"]
    child = subprocess.Popen([sys.executable, "-c", SLOW_CHILD, str(slow_s), *args], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ, NUMBA_NUM_THREADS="1"))
    deadline = time.monotonic() + 60
    while len(workers := _children(child.pid)) < 2:  # the pool's two workers
        assert child.poll() is None, child.communicate()
        assert time.monotonic() < deadline, "build-gt started no workers in 60 s"
        time.sleep(0.05)
    return child, workers, out, samples


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_with_a_killed_parent(tmp_path):
    child, workers, _, _ = _start_slow_build(tmp_path, slow_s=60)
    try:
        time.sleep(0.5)  # the workers are inside a sample now
        child.kill()
        _, err = child.communicate(timeout=10)
        deadline = time.monotonic() + 5
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers), "workers outlived their killed parent"
        assert "Traceback" not in err
    finally:
        for w in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(w, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_stops_like_ctrl_c_and_the_rerun_resumes(tmp_path):
    child, workers, out, samples = _start_slow_build(tmp_path, slow_s=0.3)
    try:
        deadline = time.monotonic() + 60
        while len(list(out.glob("*/*/labels.npz"))) < 2:
            assert child.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=20)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 143, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and re.fullmatch(
        r"guide-bench build-gt: interrupted after \d of 8 samples; rerun to resume", lines[0]), err
    time.sleep(0.5)
    assert not any(_alive(w) for w in workers)
    assert not (out / LOCK_NAME).exists() and not list(out.rglob("*.tmp"))
    again = build(samples, out)
    assert again.ok and again.skipped >= 2
    ref = build(samples, tmp_path / "ref")
    assert ref.ok and tree_bytes(out) == tree_bytes(tmp_path / "ref")
