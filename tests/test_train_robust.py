"""A training run against kills, Ctrl-C and damaged files: stale temps removed by a rerun,
one-line errors for hostile or truncated checkpoints, a damaged log found at the start, the
same bytes for the same inputs (a resumed run's checkpoint is an uninterrupted run's)."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol

torch = pytest.importorskip("torch")

from guide_bench.model import checkpoint as ckpt  # noqa: E402
from guide_bench.model import train as T  # noqa: E402
from guide_bench.model.train_data import ensure_cache  # noqa: E402
from tests.train_helpers import FakeConfig, FakeGUIDE, make_cache  # noqa: E402

P = load_protocol()

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("robust"), 1, 3)


def opts(cache, out, **kw):
    base = dict(cache=str(cache.path), out=str(out), config="fake", steps=4, warmup=2, ckpt_every=2,
                lr=1e-3, progress=False, threads=1, seed=3)
    base.update(kw)
    return T.TrainOptions(**base)


def train(cache, out, **kw):
    calls = kw.pop("on_step", None)
    return T.train(opts(cache, out, **kw), P, model_factory=FakeGUIDE, config=FakeConfig(), on_step=calls)


class _Stop(Exception):
    pass


def _stop_at(n):
    def on_step(step, _):
        if step == n:
            raise _Stop
    return on_step


def _two_steps(cache, run):
    with pytest.raises(_Stop):
        train(cache, run, on_step=_stop_at(3))  # killed in step 3, after the checkpoint of step 2
    return run / "checkpoints" / "step_000002"


def _one_line(e) -> str:
    text = str(e.value)
    assert "\n" not in text and "weights_only=False" not in text
    return text


# ---------------------------------------------------------------- 28.2: temp files of a killed run


def test_a_rerun_removes_the_temps_a_killed_run_left(cache, tmp_path):
    run = tmp_path / "run"
    _two_steps(cache, run)
    half = run / "checkpoints" / ".tmp_step_000004_31337"      # a killed run's pid in the name
    half.mkdir()
    (half / "state.pt").write_bytes(b"PK\x03\x04half")
    plot_tmp = run / ".loss_curve.png.k2j3h4.tmp"
    plot_tmp.write_bytes(b"\x89PNG half")
    latest_tmp = run / "checkpoints" / ".latest.json.abc.tmp"
    latest_tmp.write_text("{")
    train(cache, run, extra={"resume": True})
    assert not half.exists() and not plot_tmp.exists() and not latest_tmp.exists()
    left = [p.name for p in run.rglob("*") if p.name.startswith(".")]
    assert left == []
    assert (run / "checkpoints" / "step_000004" / "model.safetensors").is_file()


# ---------------------------------------------------------------- 28.4: hostile / truncated checkpoints


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_resume_refuses_a_hostile_state_pt_in_one_line(cache, tmp_path):
    ck = _two_steps(cache, tmp_path / "run")
    hostile = {"optimizer": _Evil(), "scheduler": {}, "step": 2, "torch_rng": torch.zeros(1)}
    torch.save(hostile, ck / "state.pt", pickle_module=pickle)
    with pytest.raises(ValueError) as e:
        train(cache, tmp_path / "run", extra={"resume": True})
    text = _one_line(e)
    assert text.startswith(str(ck / "state.pt")) and "refused" in text and "posix.system" in text


def test_resume_with_a_truncated_state_pt_or_weights_is_one_line(cache, tmp_path):
    ck = _two_steps(cache, tmp_path / "run")
    good = (ck / "state.pt").read_bytes()
    (ck / "state.pt").write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError) as e:
        train(cache, tmp_path / "run", extra={"resume": True})
    assert _one_line(e).startswith(f"{ck / 'state.pt'}: truncated or corrupt training state")
    (ck / "state.pt").write_bytes(good)
    weights = (ck / "model.safetensors").read_bytes()
    (ck / "model.safetensors").write_bytes(weights[:-100])
    with pytest.raises(ValueError) as e:
        train(cache, tmp_path / "run", extra={"resume": True})
    assert _one_line(e).startswith(f"{ck / 'model.safetensors'}: truncated safetensors file")
    (ck / "state.pt").write_bytes(b"12345678")                # not even a pickle
    (ck / "model.safetensors").write_bytes(weights)
    with pytest.raises(ValueError) as e:
        train(cache, tmp_path / "run", extra={"resume": True})
    assert "not a training state (neither a torch zip archive nor a pickle" in _one_line(e)


def test_train_refuses_infos_without_gt_boxes_before_any_work(tmp_path):
    from guide_bench.model.config import load_config

    infos = tmp_path / "infos.pkl"
    info = {"token": "tok0", "scene_token": "s", "timestamp": 0, "lidar_path": "x.bin", "gt_names": ["car"],
            "lidar2ego_rotation": [1, 0, 0, 0], "lidar2ego_translation": [0, 0, 0]}
    with open(infos, "wb") as f:
        pickle.dump({"infos": [info]}, f)
    cache_dir = tmp_path / "cache"
    with pytest.raises(ValueError) as e:
        ensure_cache(cache_dir, tmp_path, infos, "train", None, load_config("tiny"), P, progress=False)
    assert _one_line(e) == (f"{infos}: sample tok0: field gt_boxes missing (training needs token, "
                            "lidar_path, gt_boxes, gt_names, lidar2ego_rotation, lidar2ego_translation)")
    assert not cache_dir.exists()
    with open(infos, "wb") as f:
        pickle.dump({"infos": [{**info, "gt_boxes": np.zeros((1, 9))}]}, f)
    with pytest.raises(ValueError, match=r"tok0: field gt_boxes has shape \(1, 9\), expected \(1, 7\)"):
        ensure_cache(cache_dir, tmp_path, infos, "train", None, load_config("tiny"), P, progress=False)


def test_a_failed_cache_build_leaves_no_files(tmp_path, monkeypatch):
    from guide_bench.model import train_data

    cache_dir = tmp_path / "cache"
    cache_dir.mkdir()

    def fail(*a, **k):
        (cache_dir / "images.u8").write_bytes(b"\0" * 10)
        raise ValueError("sample x: broken")

    monkeypatch.setattr(train_data, "build_cache", fail)
    monkeypatch.setattr(train_data, "records_from_infos", lambda *a: [], raising=False)
    import guide_bench.model.data as data
    monkeypatch.setattr(data, "records_from_infos", lambda *a: [])
    infos = tmp_path / "infos.pkl"
    info = {"token": "t", "scene_token": "s", "timestamp": 0, "lidar_path": "x.bin", "gt_names": [],
            "gt_boxes": np.zeros((0, 7)), "lidar2ego_rotation": [1, 0, 0, 0],
            "lidar2ego_translation": [0, 0, 0]}
    with open(infos, "wb") as f:
        pickle.dump({"infos": [info]}, f)
    from guide_bench.model.config import load_config
    with pytest.raises(ValueError, match="broken"):
        ensure_cache(cache_dir, tmp_path, infos, "train", None, load_config("tiny"), P, progress=False)
    assert not cache_dir.exists()


# ---------------------------------------------------------------- 28.6: damaged run files named


def test_latest_json_that_is_not_json_names_the_file(cache, tmp_path):
    run = tmp_path / "run"
    _two_steps(cache, run)
    latest = run / "checkpoints" / "latest.json"
    latest.write_text('{"step": 2, "dir": "step_0')
    with pytest.raises(ValueError) as e:
        train(cache, run, extra={"resume": True})
    assert _one_line(e).startswith(f"{latest}: not JSON")
    latest.write_text('{"step": 2, "dir": "../../elsewhere"}')
    with pytest.raises(ValueError, match="field dir must name a checkpoint directory step_NNNNNN"):
        train(cache, run, extra={"resume": True})


def test_a_short_log_row_is_found_before_training(cache, tmp_path):
    run = tmp_path / "run"
    _two_steps(cache, run)
    log = run / "train_log.csv"
    lines = log.read_text().splitlines()
    log.write_text("\n".join([lines[0], lines[1], ",".join(lines[2].split(",")[:3])]) + "\n")
    steps = []
    with pytest.raises(ValueError) as e:
        train(cache, run, extra={"resume": True}, on_step=lambda s, _: steps.append(s))
    n = len(lines[0].split(","))
    assert _one_line(e).startswith(f"{log}: line 3 has 3 fields, the header {n}")
    assert steps == []                                          # nothing trained, nothing written
    assert ckpt.latest_checkpoint(run).name == "step_000002"


# ---------------------------------------------------------------- 28.7: same inputs, same bytes


def test_a_resumed_runs_checkpoint_has_the_uninterrupted_runs_bytes(cache, tmp_path):
    full, part = tmp_path / "a" / "run", tmp_path / "b" / "run"
    train(cache, full)
    _two_steps(cache, part)
    train(cache, part, extra={"resume": True})
    for name in ("model.safetensors", "state.pt"):
        a = (full / "checkpoints" / "step_000004" / name).read_bytes()
        b = (part / "checkpoints" / "step_000004" / name).read_bytes()
        assert a == b, name
    ma = json.loads((full / "checkpoints" / "step_000004" / "meta.json").read_text())
    mb = json.loads((part / "checkpoints" / "step_000004" / "meta.json").read_text())
    assert ma["options"].pop("out") != mb["options"].pop("out") and ma == mb


_SAVE = """
import sys, torch
from guide_bench.model import build_model, checkpoint
torch.manual_seed(0)
checkpoint.save_checkpoint(build_model('tiny'), sys.argv[1], {'training': '{"step": 1}', 'note': [1, 2]})
"""


def test_safetensors_bytes_do_not_depend_on_the_process(tmp_path):
    paths = [tmp_path / f"{i}.safetensors" for i in range(3)]
    for p in paths:
        subprocess.run([sys.executable, "-c", _SAVE, str(p)], cwd=ROOT, check=True)
    blobs = [p.read_bytes() for p in paths]
    assert blobs[0] == blobs[1] == blobs[2]
    meta, entries = ckpt.read_header(paths[0])
    assert list(meta) == sorted(meta) and meta["note"] == "[1, 2]"
    from safetensors.torch import load_file
    torch.manual_seed(0)
    from guide_bench.model import build_model
    own = build_model("tiny").state_dict()
    got = load_file(str(paths[0]))
    assert set(got) == set(own) and all(torch.equal(got[k], own[k]) for k in own)


# ---------------------------------------------------------------- 29.14: Ctrl-C at the end


def _sigint_in(fn):
    def wrapped(*a, **k):
        os.kill(os.getpid(), signal.SIGINT)   # Ctrl-C while the checkpoint / curve is written
        return fn(*a, **k)
    return wrapped


def test_ctrl_c_during_the_final_checkpoint_completes_the_run(cache, tmp_path, monkeypatch):
    run = tmp_path / "run"
    monkeypatch.setattr(T, "plot_curve", _sigint_in(T.plot_curve))
    def save(*a, **k):
        return (_sigint_in(ckpt.save_run_checkpoint) if a[1] == 4 else ckpt.save_run_checkpoint)(*a, **k)

    monkeypatch.setattr(T, "save_run_checkpoint", save)
    summary = T.train(opts(cache, run, ckpt_every=4), P, model_factory=FakeGUIDE, config=FakeConfig())
    assert summary["end_step"] == 4
    assert ckpt.latest_checkpoint(run).name == "step_000004" and (run / "loss_curve.png").is_file()


def test_ctrl_c_during_an_intermediate_checkpoint_stops_after_it(cache, tmp_path, monkeypatch):
    run = tmp_path / "run"
    monkeypatch.setattr(T, "save_run_checkpoint", _sigint_in(ckpt.save_run_checkpoint))
    steps = []
    with pytest.raises(KeyboardInterrupt):
        T.train(opts(cache, run), P, model_factory=FakeGUIDE, config=FakeConfig(),
                on_step=lambda s, _: steps.append(s))
    assert steps == [1, 2]
    ck = ckpt.latest_checkpoint(run)
    assert ck.name == "step_000002" and ckpt.read_training_state(ck)["step"] == 2


# ---------------------------------------------------------------- 29.7: option ranges


@pytest.mark.parametrize("field, value, message", [
    ("steps", 0, "--steps must be an integer >= 1, got 0"),
    ("samples", 0, "--samples must be an integer >= 1, got 0"),
    ("samples", -3, "--samples must be an integer >= 1, got -3"),
    ("threads", -1, "--threads must be an integer >= 1, got -1"),
    ("batch_size", 0, "--batch-size must be an integer >= 1, got 0"),
    ("lr", float("nan"), "--lr must be a finite number > 0, got nan"),
    ("grad_clip", 0.0, "--grad-clip must be a finite number > 0, got 0.0"),
])
def test_train_options_out_of_range_are_refused(cache, tmp_path, field, value, message):
    with pytest.raises(ValueError) as e:
        T.train(opts(cache, tmp_path / "run", **{field: value}), P, model_factory=FakeGUIDE,
                config=FakeConfig())
    assert str(e.value) == message
    assert not (tmp_path / "run").exists()


def test_resume_beyond_steps_is_refused(cache, tmp_path):
    run = tmp_path / "run"
    train(cache, run)
    with pytest.raises(ValueError, match=r"step_000004: the run is at step 4, beyond --steps 2"):
        train(cache, run, steps=2, extra={"resume": True})


@pytest.mark.parametrize("argv, message", [
    (["--steps", "0"], "argument --steps: must be an integer >= 1, got 0"),
    (["--samples", "0"], "argument --samples: must be an integer >= 1, got 0"),
    (["--threads", "0"], "argument --threads: must be an integer >= 1, got 0"),
    (["--lr=-1e-3"], "argument --lr: must be a number > 0, got -1e-3"),
    (["--ckpt-every", "x"], "argument --ckpt-every: must be an integer >= 1, got 'x'"),
    (["--seed=-2"], "argument --seed: must be an integer >= 0, got -2"),
])
def test_train_command_refuses_out_of_range_options(tmp_path, capsys, argv, message):
    from guide_bench.cli import main

    with pytest.raises(SystemExit) as e:
        main(["train", "--nusc", str(tmp_path), "--out", str(tmp_path / "run"), *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------- one run per run directory


def test_train_refused_while_another_run_owns_the_run_directory(tmp_path, capsys):
    from guide_bench.cli import main
    from tests.outdir_helpers import held

    run = tmp_path / "run"
    (tmp_path / "nusc").mkdir()
    with held(run, "train") as holder:
        code = main(["train", "--nusc", str(tmp_path / "nusc"), "--out", str(run), "--no-progress"])
        err = capsys.readouterr().err.strip()
    assert code == 1 and "\n" not in err
    assert f"is in use by `guide-bench train` (pid {holder.pid}" in err
    assert not (run / "cache").exists()
