"""Issue 28's crash consistency: ``score --ray``, ``predict`` and ``train`` SIGKILLed at chosen
points (inside their final write among them), rerun, and compared file by file with an
uninterrupted run; no temp, part or lock is left. (build-gt and plain score are killed the same
way in tests/test_reliability.py and tests/test_run_dir.py.)

Each kill runs in a child process that patches one function to SIGKILL itself on its n-th call;
a patched write first puts half of its first chunk into the file, as a kill mid-write would.
The uninterrupted run writes to the same path as the killed one and is moved aside, so that
paths recorded in the outputs are equal too."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from tests.build_gt_helpers import tree_bytes

P = load_protocol()
ROOT = Path(__file__).resolve().parents[1]

# What every child starts with: ``nth()`` is true on the n-th call (n = argv[2]), ``Half`` a file
# that takes half of the first chunk written to it and then kills the process, ``dying_writes``
# a module's ``atomic_write`` whose n-th file is such a ``Half``.
PRELUDE = """
import contextlib, os, signal, sys
point, n, calls = sys.argv[1], int(sys.argv[2]), [0]
def die():
    os.kill(os.getpid(), signal.SIGKILL)
def nth():
    calls[0] += 1
    return calls[0] == n
class Half:
    def __init__(self, f):
        self.f = f
    def write(self, b):
        self.f.write(b[: len(b) // 2])
        self.f.flush()
        die()
    def __enter__(self):
        return self
    def __exit__(self, *exc):
        self.f.close()
def dying_writes(*modules):
    real = modules[0].atomic_write
    @contextlib.contextmanager
    def dying(path, mode="wb"):
        with real(path, mode) as f:
            yield Half(f) if nth() else f
    for m in modules:
        m.atomic_write = dying
"""


def run_killed(child: str, point: str, n: int, *args: str) -> subprocess.CompletedProcess:
    """Run ``child`` (after PRELUDE) as ``point n *args``; asserts that it died of its SIGKILL."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", PRELUDE + child, point, str(n), *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == -signal.SIGKILL, r.stderr
    return r


def temps(files: dict) -> list[str]:
    """The names among ``files`` that an interrupted run leaves (hidden files, parts)."""
    return [k for k in files if any(part.startswith(".") or part.endswith(".parts")
                                    for part in Path(k).parts)]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny synthetic dataset with camera images; its infos cut to the first sample of each
    of its two val scenes (two frames for predict, two ray samples for score)."""
    from guide_bench.core.safe_pickle import safe_load
    from tests.model_helpers import write_camera_images

    d = tmp_path_factory.mktemp("crash")
    assert main(["synth", "--out", str(d / "data"), "--preset", "tiny"]) == 0
    write_camera_images(d / "data")
    data = safe_load(d / "data" / "nuscenes_infos_val.pkl")
    infos = sorted(data["infos"], key=lambda i: i["timestamp"])
    first = [next(i for i in infos if i["scene_token"] == s) for s in dict.fromkeys(i["scene_token"]
                                                                                  for i in infos)]
    assert len(first) == 2
    (d / "infos").mkdir()
    with open(d / "infos" / "nuscenes_infos_val.pkl", "wb") as f:
        pickle.dump(dict(data, infos=first), f)
    return d


# ------------------------------------------------------------------------ score --ray

SCORE_CHILD = """
import metrics.ray_eval as ray_eval, metrics.summary as summary, guide_bench.core.outdir as outdir
if point == "ray":  # in the ray walk: the n-th sample's rays
    real_update = ray_eval.RayAccumulator.update
    def update(self, sample):
        if nth():
            die()
        return real_update(self, sample)
    ray_eval.RayAccumulator.update = update
elif point == "write":  # inside the n-th staged JSON file
    dying_writes(summary)
else:  # in the commit, after the n-th rename of a staged file into OUT
    real_replace = os.replace
    def replace(a, b):
        real_replace(a, b)
        if ".staging-" in str(a) and ".staging-" not in str(b) and nth():
            die()
    outdir.os.replace = replace
from guide_bench.cli import main
raise SystemExit(main(sys.argv[3:]))
"""


def _outputs(out: Path) -> dict:
    """Every file under ``out``, the summary without its wall time."""
    files = tree_bytes(out)
    s = json.loads(files["metrics_summary.json"])
    s.pop("eval_time_s")
    files["metrics_summary.json"] = json.dumps(s).encode()
    return files


@pytest.fixture(scope="module")
def ray_case(tiny):
    """sparseocc GT of the two samples, every visible GT instance predicted as itself, and an
    uninterrupted ``score --ray``."""
    from guide_bench.formats.gt_store import read_gt_store
    from guide_bench.formats.predictions import PredictionWriter

    d = tiny
    infos = d / "infos" / "nuscenes_infos_val.pkl"
    assert main(["build-gt", "--infos", str(infos), "--occ3d", str(d / "data" / "gts"), "--out",
                 str(d / "gt"), "--convention", "sparseocc", "--workers", "1", "--no-progress"]) == 0
    store = read_gt_store(d / "gt" / "gt_store_val.npz")
    with PredictionWriter(d / "preds.pkl", P) as w:
        for s in range(store.n_samples):
            sl = store.instances(s)
            keep = [i for i in range(sl.start, sl.stop) if len(store.voxels(i))]
            w.add(str(store.sample_token[s]), store.inst_label[keep], 1.0 - 0.01 * np.arange(len(keep)),
                  [store.voxels(i) for i in keep])
    args = ["score", str(d / "preds.pkl"), "--gt", str(d / "gt"), "--out", str(d / "scored"), "--no-progress",
            "--ray", "--ray-origins", str(infos), "--no-analysis"]
    assert main(args) == 0
    ref = _outputs(d / "scored")
    assert "ray" in json.loads(ref["metrics_summary.json"])
    shutil.rmtree(d / "scored")
    return args, d / "scored", ref


@pytest.mark.parametrize("point, n", [("ray", 2), ("write", 1), ("write", 2), ("commit", 1)])
def test_score_ray_killed_anywhere_reruns_to_the_same_bytes(ray_case, point, n):
    args, out, ref = ray_case
    shutil.rmtree(out, ignore_errors=True)
    run_killed(SCORE_CHILD, point, n, *args)
    left = tree_bytes(out) if out.exists() else {}
    if point != "commit":  # killed before the commit: no result in OUT yet
        assert "metrics_summary.json" not in left and temps(left)
    assert main(args) == 0  # the rerun redoes or finishes the run and removes every temp
    assert _outputs(out) == ref


# ------------------------------------------------------------------------ predict

PREDICT_CHILD = """
import guide_bench.formats.predictions as predictions
if point == "write":  # inside the n-th file written: the scenes' parts, then the merged file
    dying_writes(predictions)
else:  # removing the parts after the merged file is written: after the n-th part is gone
    real_unlink = os.unlink
    def unlink(p, *a, **k):
        real_unlink(p, *a, **k)
        if str(p).endswith(".pkl") and nth():
            die()
    os.unlink = unlink  # what shutil.rmtree calls
from guide_bench.cli import main
raise SystemExit(main(sys.argv[3:]))
"""


@pytest.fixture(scope="module")
def predict_case(tiny):
    """Random weights on the two frames (one per scene), one thread; an uninterrupted run."""
    pytest.importorskip("torch")
    d = tiny
    out = d / "predicted" / "preds.pkl"
    args = ["predict", "--random-weights", "--config", "tiny", "--infos",
            str(d / "infos" / "nuscenes_infos_val.pkl"), "--data-root", str(d / "data"), "--out", str(out),
            "--threads", "1", "--no-progress"]
    assert main(args) == 0
    ref = tree_bytes(out.parent)
    assert list(ref) == ["preds.pkl"]
    shutil.rmtree(out.parent)
    return args, out, ref


# write 1, 2: inside the first / second scene's part; write 3: inside the merged file
@pytest.mark.parametrize("point, n", [("write", 1), ("write", 2), ("write", 3), ("cleanup", 1)])
def test_predict_killed_anywhere_resumes_to_the_same_bytes(predict_case, point, n, monkeypatch):
    from guide_bench.formats.predictions import read_predictions
    from guide_bench.model import runner

    args, out, ref = predict_case
    shutil.rmtree(out.parent, ignore_errors=True)
    run_killed(PREDICT_CHILD, point, n, *args)
    left = tree_bytes(out.parent)
    assert temps(left)  # a lock, a half-written temp or parts
    parts = sorted(k for k in left if k.startswith("preds.pkl.parts/") and k.endswith(".pkl"))
    assert len(parts) == (n - 1 if point == "write" else 2 - n)  # the finished scenes' parts
    for k in parts:  # a finished part is whole (it is kept and not predicted again)
        assert len(read_predictions(out.parent / k, P)) == 1
    assert ("preds.pkl" in left) == (point == "cleanup")
    real, scenes = runner.predict_scene, []

    def counted(model, recs, *a, **k):
        scenes.append(recs)
        return real(model, recs, *a, **k)

    monkeypatch.setattr(runner, "predict_scene", counted)
    assert main(args) == 0
    assert len(scenes) == 2 - len(parts)  # resumed: the scenes with a part are not predicted again
    assert tree_bytes(out.parent) == ref


# ------------------------------------------------------------------------ train

TRAIN_CHILD = """
import json, torch
from guide_bench.core import fileio
from guide_bench.core.protocol import load_protocol
from guide_bench.model import train as T, train_log
from tests.train_helpers import FakeConfig, FakeGUIDE
on_step = None
if point == "between":  # after the n-th step's log row, before its checkpoint (if any)
    def on_step(step, _):
        if nth():
            die()
elif point == "log":  # inside the n-th appended log row
    real_open = open
    def dying_open(path, mode="r", *a, **k):
        f = real_open(path, mode, *a, **k)
        return Half(f) if mode == "a" and nth() else f
    train_log.open = dying_open
elif point == "state":  # inside the n-th checkpoint's state.pt
    real_save = torch.save
    def save(obj, f, *a, **k):
        if nth():
            with open(f, "wb") as h:
                real_save(obj, Half(h), *a, **k)
        return real_save(obj, f, *a, **k)
    torch.save = save
else:  # inside the n-th atomic write of the file named point
    real_atomic = fileio.atomic_write
    @contextlib.contextmanager
    def dying(path, mode="wb"):
        with real_atomic(path, mode) as f:
            yield Half(f) if os.path.basename(path) == point and nth() else f
    fileio.atomic_write = train_log.atomic_write = dying
opts = T.TrainOptions(**json.loads(sys.argv[3]))
T.train(opts, load_protocol(), model_factory=FakeGUIDE, config=FakeConfig(), on_step=on_step)
"""

TRAIN_OPTS = dict(config="fake", steps=4, warmup=2, ckpt_every=2, lr=1e-3, progress=False, threads=1, seed=3)


def _train_outputs(run: Path) -> dict:
    """Every file of a run, less what docs/model.md says may differ between an uninterrupted and
    a resumed run: run.json (the last invocation's options) and the log's steps_per_s (wall time)."""
    files = tree_bytes(run)
    files.pop("run.json")
    lines = [line.split(",") for line in files["train_log.csv"].decode().splitlines()]
    wall = lines[0].index("steps_per_s")
    files["train_log.csv"] = [row[:wall] + row[wall + 1:] for row in lines]
    return files


@pytest.fixture(scope="module")
def train_case(tmp_path_factory):
    """A cache of one scene's three samples; a 4-step run with checkpoints at steps 2 and 4, run
    uninterrupted."""
    pytest.importorskip("torch")
    from guide_bench.model import train as T
    from tests.train_helpers import FakeConfig, FakeGUIDE, make_cache

    d = tmp_path_factory.mktemp("crash_train")
    cache = make_cache(d, 1, 3)
    opts = dict(TRAIN_OPTS, cache=str(cache.path), out=str(d / "run"))
    T.train(T.TrainOptions(**opts), P, model_factory=FakeGUIDE, config=FakeConfig())
    ref = _train_outputs(d / "run")
    assert {"checkpoints/step_000004/model.safetensors", "checkpoints/step_000004/state.pt",
            "loss_curve.png"} <= set(ref) and not temps(ref)
    shutil.rmtree(d / "run")
    return opts, d / "run", ref


# between 3: after step 3 (the checkpoint of step 2 written); log 2: inside step 3's log row
# (the second appended); state 1: inside the checkpoint of step 2; model.safetensors 2: inside
# the final checkpoint; latest.json 2: the final checkpoint's directory in place, latest.json
# half-written; loss_curve.png 2: inside the final plot.
@pytest.mark.parametrize("point, n", [("between", 3), ("log", 2), ("state", 1), ("model.safetensors", 2),
                                      ("latest.json", 2), ("loss_curve.png", 2)])
def test_train_killed_anywhere_resumes_to_the_same_bytes(train_case, point, n):
    from guide_bench.model import train as T
    from tests.train_helpers import FakeConfig, FakeGUIDE

    opts, run, ref = train_case
    shutil.rmtree(run, ignore_errors=True)
    run_killed(TRAIN_CHILD, point, n, json.dumps(opts))
    if point not in ("between", "log"):
        assert temps(tree_bytes(run))  # the half-written file of the kill
    resumed = T.TrainOptions(**dict(opts, extra={"resume": True}))
    summary = T.train(resumed, P, model_factory=FakeGUIDE, config=FakeConfig())
    last_whole = {"state": 0, "loss_curve.png": 4}.get(point, 2)  # the checkpoint --resume starts from
    assert summary["start_step"] == last_whole
    got = _train_outputs(run)
    assert not temps(got)
    for name in ("model.safetensors", "state.pt"):  # named first: the files that matter most
        key = f"checkpoints/step_000004/{name}"
        assert got[key] == ref[key], key
    assert got == ref
