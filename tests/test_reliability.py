"""Issue 28 at the command level: one run per output, no litter a rerun keeps, workers that die
with their parent, one line for bad input."""

from __future__ import annotations

import pytest

from gt_builder.runner import run_build
from guide_bench.cli import main
from guide_bench.core.outdir import LOCK_NAME, OutDirInUse
from tests.build_gt_helpers import P, small_dataset, tree_bytes
from tests.outdir_helpers import held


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
