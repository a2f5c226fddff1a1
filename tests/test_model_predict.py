"""``guide-bench predict`` end to end on the tiny synthetic dataset (images drawn by the test),
resume / shards / merge, and that ``score`` / ``build-gt`` never import torch."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from guide_bench.cli import main  # noqa: E402
from guide_bench.core.protocol import load_protocol  # noqa: E402
from guide_bench.formats.predictions import read_predictions  # noqa: E402
from guide_bench.model import data, runner  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from model_helpers import write_camera_images  # noqa: E402

P = load_protocol()

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("predict")
    assert main(["synth", "--out", str(d / "data"), "--preset", "tiny"]) == 0
    write_camera_images(d / "data")
    assert main(["build-gt", "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--occ3d",
                 str(d / "data" / "gts"), "--out", str(d / "gt"), "--no-progress"]) == 0
    return d


def test_records_are_scene_ordered_with_projections(world):
    recs = data.records_from_nusc(world / "data", "v1.0-trainval", "val")
    infos = data.records_from_infos(world / "data" / "nuscenes_infos_val.pkl", world / "data")
    assert [r.token for r in recs] == [r.token for r in infos]
    for a, b in zip(recs[:3], infos[:3]):
        pa = data.projection_matrix(a, a.cams[0], 0.16, 16)
        pb = data.projection_matrix(b, b.cams[0], 0.16, 16)
        assert np.allclose(pa, pb, atol=1e-6)
    scenes = [r.scene_token for r in recs]
    assert scenes == sorted(scenes, key=scenes.index)              # contiguous scenes
    for s in set(scenes):
        ts = [r.timestamp for r in recs if r.scene_token == s]
        assert ts == sorted(ts)
    # a point 10 m ahead of the ego lands in the front camera, near the image centre column
    f = data.load_frame(recs[0], (256, 128))
    assert f["img"].shape == (6, 128, 256, 3) and f["img"].dtype == np.uint8
    x = f["projection_mat"][0] @ np.array([10.0, 0.0, 1.0, 1.0])
    u, v = x[0] / x[2], x[1] / x[2]
    assert 100 < u < 160 and 0 < v < 128


def test_predict_writes_a_file_score_reads_without_torch(world, capsys):
    out = world / "preds.pkl"
    assert main(["predict", "--random-weights", "--config", "tiny", "--nusc", str(world / "data"), "--split",
                 "val", "--out", str(out), "--samples", "2", "--gaussians", "--no-progress", "--threads",
                 "1"]) == 0
    assert "random weights" in capsys.readouterr().out
    preds = read_predictions(out, P)
    assert len(preds) == 2 and preds.model_label == "random weights"
    tok = preds.tokens[0]
    det = preds.detections(tok)
    assert det["boxes"].shape == (96, 9) and len(det["track_ids"]) == 96
    assert preds.get(tok).labels.shape == preds.results[tok]["scores"].shape
    assert not (world / "preds.pkl.parts").exists()
    code = (
        "import sys\n"
        "from guide_bench.cli import main\n"
        f"rc = main(['score', {str(out)!r}, '--gt', {str(world / 'gt')!r}, '--out', {str(world / 's')!r},"
        " '--allow-missing', '--no-progress'])\n"
        "import gt_builder.runner, guide_bench.commands.build_gt, metrics, reports.report  # noqa\n"
        "assert rc == 0, rc\n"
        "assert 'torch' not in sys.modules, 'score imported torch'\n"
        "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert "random weights" in r.stdout and r.stdout.strip().endswith("ok")
    assert main(["score", str(out), "--gt", str(world / "gt"), "--out", str(world / "s2"),
                 "--allow-missing", "--no-progress", "--splat", "guide-cuda"]) == 0


def _fake_scene(model, records, sinks, protocol, gaussians, device, bar=None, temporal=True,
                occ_threshold=0.2, quirks=None):
    for rec in records:
        for writer, _ in sinks:
            writer.add(rec.token, [], [], [])


def test_resume_shards_and_merge(world, monkeypatch, tmp_path):
    calls = []

    def fake(model, records, *a, **k):
        calls.append(records[0].scene_token)
        if len(calls) == 2 and fail["on"]:
            raise KeyboardInterrupt
        _fake_scene(model, records, *a, **k)

    fail = {"on": True}
    monkeypatch.setattr(runner, "predict_scene", fake)
    kw = dict(nusc=world / "data", split="val", progress=False, config="tiny", protocol=P)
    out = tmp_path / "p.pkl"
    s = runner.predict(out=out, **kw)
    assert s["interrupted"] and s["scenes_done"] == 1 and not out.exists()
    fail["on"] = False
    s = runner.predict(out=out, **kw)                  # resumes: only the second scene runs again
    assert not s["interrupted"] and calls[2:] == [calls[1]] and len(read_predictions(out, P)) == 12
    a, b = tmp_path / "a.pkl", tmp_path / "b.pkl"
    runner.predict(out=a, shard=(0, 2), **kw)
    runner.predict(out=b, shard=(1, 2), **kw)
    assert len(read_predictions(a, P)) == 6 and len(read_predictions(b, P)) == 6
    merged = tmp_path / "m.pkl"
    assert main(["predict", "--merge", str(a), str(b), "--out", str(merged)]) == 0
    assert sorted(read_predictions(merged, P).tokens) == sorted(read_predictions(out, P).tokens)
    with open(merged, "rb") as f:
        assert pickle.load(f)["meta"]["model"]["weights"] == "random weights"


def test_temporal_auto_follows_the_training_clip_length(tmp_path):
    import json

    from guide_bench.model import checkpoint as ckpt
    from guide_bench.model.config import load_config
    from guide_bench.model.guide import GUIDE

    model = GUIDE(load_config("tiny"))
    paths = {}
    for name, extra in {"single": {"training": json.dumps({"clip_len": 1})},
                        "clips": {"training": json.dumps({"clip_len": 3})},
                        "old": {"training": json.dumps({"step": 5})},
                        "shipped": {"training": json.dumps({"clip_len": 3}), "temporal": "false"}}.items():
        paths[name] = tmp_path / f"{name}.safetensors"
        ckpt.save_checkpoint(model, paths[name], extra=extra)
    auto = {name: runner.resolve_temporal("auto", p) for name, p in paths.items()}
    assert auto == {"single": False, "clips": True, "old": True, "shipped": False}
    assert runner.resolve_temporal("auto", None) is True           # random weights: the model as built
    assert runner.resolve_temporal("on", paths["single"]) is True
    assert runner.resolve_temporal("off", paths["clips"]) is False
    with pytest.raises(ValueError, match="temporal"):
        runner.resolve_temporal("yes", None)


def test_temporal_off_runs_every_frame_alone(world, tmp_path):
    from guide_bench.formats.predictions import PredictionWriter

    kw = dict(nusc=world / "data", split="val", progress=False, config="tiny", threads=1, samples=3,
              protocol=P)
    runner.predict(out=tmp_path / "on.pkl", temporal="on", **kw)
    runner.predict(out=tmp_path / "off.pkl", temporal="off", **kw)
    on, off = read_predictions(tmp_path / "on.pkl", P), read_predictions(tmp_path / "off.pkl", P)
    assert on.meta["model"]["temporal"] is True and off.meta["model"]["temporal"] is False
    recs = data.records_from_nusc(world / "data", "v1.0-trainval", "val")[:3]
    assert len({r.scene_token for r in recs}) == 1
    model, _ = runner.build("tiny")
    protocol = load_protocol()
    alone = PredictionWriter(tmp_path / "alone.pkl", protocol)
    runner.predict_scene(model, recs[2:], [(alone, "gaussians")], protocol, False, "cpu")  # a scene of one
    alone.write()
    third = recs[2].token
    want = read_predictions(tmp_path / "alone.pkl", P).detections(third)
    assert np.array_equal(off.detections(third)["boxes"], want["boxes"])
    assert np.array_equal(on.detections(recs[0].token)["boxes"], off.detections(recs[0].token)["boxes"])
    assert not np.array_equal(on.detections(third)["boxes"], want["boxes"])   # the bank changes it
    ids = [set(off.detections(r.token)["track_ids"].tolist()) for r in recs]
    assert not (ids[0] & ids[1]) and not (ids[1] & ids[2])                     # no id lives on


def test_boxes_out_equals_a_separate_boxes_run(world, tmp_path):
    kw = dict(nusc=world / "data", split="val", progress=False, config="tiny", threads=1, samples=3,
              protocol=P)
    runner.predict(out=tmp_path / "gs.pkl", boxes_out=tmp_path / "both.pkl", **kw)
    runner.predict(out=tmp_path / "boxes.pkl", voxels_from="boxes", **kw)
    runner.predict(out=tmp_path / "gs2.pkl", **kw)
    both, boxes = read_predictions(tmp_path / "both.pkl", P), read_predictions(tmp_path / "boxes.pkl", P)
    gs, gs2 = read_predictions(tmp_path / "gs.pkl", P), read_predictions(tmp_path / "gs2.pkl", P)
    assert both.meta["model"]["voxels_from"] == "boxes" and gs.meta["model"]["voxels_from"] == "gaussians"
    n_inst = 0
    for tok in boxes.tokens:
        a, b = both.get(tok), boxes.get(tok)
        assert np.array_equal(a.labels, b.labels) and np.array_equal(a.scores, b.scores)
        for x, y in ((a, b), (gs.get(tok), gs2.get(tok))):
            assert np.array_equal(x.vox_offsets, y.vox_offsets) and np.array_equal(x.vox_index, y.vox_index)
        for key in ("boxes", "scores", "track_ids"):
            assert np.array_equal(both.detections(tok)[key], gs.detections(tok)[key])
        n_inst += len(b.labels)
    assert n_inst > 0                                              # instances were compared
    with pytest.raises(ValueError, match="boxes-out"):
        runner.predict(out=tmp_path / "x.pkl", boxes_out=tmp_path / "x.pkl", **kw)


def test_occ_threshold_picks_the_instances_that_get_voxels(world, tmp_path):
    from guide_bench.model.postprocess import OCC_RANGE

    kw = dict(nusc=world / "data", split="val", progress=False, config="tiny", threads=1, samples=2,
              protocol=P)
    counts, thresholds = {}, [0.2]
    for thr in thresholds:
        runner.predict(out=tmp_path / f"{thr}.pkl", occ_threshold=thr, **kw)
        p = read_predictions(tmp_path / f"{thr}.pkl", P)
        if len(thresholds) == 1:  # then the median detection score: about half the instances
            thresholds.append(float(np.median(np.concatenate([p.detections(t)["scores"] for t in p.tokens]))))
        assert p.meta["model"]["occ_threshold"] == thr
        counts[thr] = 0
        for tok in p.tokens:
            det = p.detections(tok)
            c = det["boxes"][:, :3]
            inside = np.all((c > np.array(OCC_RANGE[:3])) & (c < np.array(OCC_RANGE[3:])), axis=1)
            want = np.sort(det["scores"][(det["scores"] > thr) & inside])
            assert np.array_equal(np.sort(p.get(tok).scores), want)
            counts[thr] += len(want)
    assert 0 < counts[thresholds[1]] < counts[0.2]
    with pytest.raises(ValueError, match="occ-threshold"):
        runner.predict(out=tmp_path / "x.pkl", occ_threshold=1.5, **kw)


def test_bad_inputs_give_one_line(world, tmp_path, capsys):
    assert main(["predict", "--out", str(tmp_path / "x.pkl")]) == 1
    assert "--nusc" in capsys.readouterr().err
    assert main(["predict", "--nusc", str(world / "data"), "--out", str(tmp_path / "x.pkl"),
                 "--shard", "2/2"]) == 1
    assert main(["predict", "--nusc", str(tmp_path), "--out", str(tmp_path / "x.pkl")]) == 1
    err = capsys.readouterr().err
    assert "0 <= I < N" in err and "table missing" in err


def test_predict_threads_default_passive_and_kept_on_resume(world, monkeypatch, tmp_path):
    """No --threads: the free CPUs (from the load average), OpenMP threads wait passively, the
    count is recorded in meta.model.threads and a resumed run keeps it."""
    import os

    from guide_bench.model import threads

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "usable_cpus", lambda: 2)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    monkeypatch.setattr(os, "getloadavg", lambda: (2.0, 2.0, 2.0))   # two busy processes: 1 thread
    before = torch.get_num_threads()
    out = tmp_path / "p.pkl"
    args = ["predict", "--random-weights", "--config", "tiny", "--nusc", str(world / "data"), "--split",
            "val", "--out", str(out), "--samples", "1", "--no-progress"]
    try:
        assert main(args) == 0
        assert os.environ["OMP_WAIT_POLICY"] == "PASSIVE" and torch.get_num_threads() == 1
        assert read_predictions(out, P).meta["model"]["threads"] == 1
        # interrupted after one scene at that load, resumed when the machine is idle: still 1 thread
        resumed = [*args[:-5], "--out", str(tmp_path / "r.pkl"), "--samples", "7", "--no-progress"]
        monkeypatch.setattr(runner, "predict_scene", _interrupt_second_scene(runner.predict_scene))
        assert main(resumed) == 130
        monkeypatch.setattr(runner, "predict_scene", _interrupt_second_scene.real)
        monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
        assert main(resumed) == 0
        assert torch.get_num_threads() == 1
        assert read_predictions(tmp_path / "r.pkl", P).meta["model"]["threads"] == 1
        assert main(args) == 0                                          # a new run when idle: 2
        assert read_predictions(out, P).meta["model"]["threads"] == 2
    finally:
        torch.set_num_threads(before)


def _interrupt_second_scene(real):
    _interrupt_second_scene.real = real
    calls = []

    def run(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    return run


@pytest.mark.parametrize("argv, message", [
    (["--samples", "0"], "argument --samples: must be an integer >= 1, got 0"),
    (["--samples=-3"], "argument --samples: must be an integer >= 1, got -3"),
    (["--threads", "0"], "argument --threads: must be an integer >= 1, got 0"),
    (["--occ-threshold", "1"], "argument --occ-threshold: must be a number >= 0 and < 1, got 1"),
    (["--occ-threshold", "nan"], "argument --occ-threshold: must be a number >= 0 and < 1, got nan"),
    (["--seed=-1"], "argument --seed: must be an integer >= 0, got -1"),
])
def test_numeric_options_out_of_range_are_refused_before_work(world, tmp_path, capsys, argv, message):
    out = tmp_path / "x.pkl"
    with pytest.raises(SystemExit) as e:
        main(["predict", "--nusc", str(world / "data"), "--out", str(out), *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "x.pkl.parts").exists()
    with pytest.raises(ValueError, match="--samples must be an integer >= 1, got 0"):
        runner.predict(out=out, nusc=world / "data", split="val", samples=0, config="tiny", protocol=P)


def test_a_text_file_as_checkpoint_says_what_it_is(world, tmp_path, capsys):
    bad = tmp_path / "x.pth"
    bad.write_text("12345678")
    assert main(["predict", "--checkpoint", str(bad), "--nusc", str(world / "data"), "--out",
                 str(tmp_path / "x.pkl")]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (f"guide-bench predict: error: {bad}: not a torch checkpoint (neither a torch zip archive "
                   "nor a pickle; 8 bytes starting b'12345678')")


def test_config_typo_and_missing_weights_fail_before_any_warning(world, tmp_path, capsys, caplog):
    out = tmp_path / "x.pkl"
    assert main(["predict", "--config", "tiny-synht", "--nusc", str(world / "data"), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "tiny-synht" in err and "random weights" not in err and "random weights" not in caplog.text
    assert main(["predict", "--config", "tiny", "--nusc", str(world / "data"), "--out", str(out)]) == 1
    assert ("no weights for config tiny (the shipped checkpoint is tiny-synth's): give --checkpoint FILE, or "
            "--random-weights") in capsys.readouterr().err
    assert not out.exists()
    from guide_bench.commands import predict as command
    first = command.DESCRIPTION.split("Examples:")[1].strip().splitlines()[0]
    assert first == "guide-bench predict --nusc data/mini --split val --out preds.pkl"   # the default path


def test_part_writes_do_not_log_under_the_progress_bar(world, tmp_path, caplog):
    import logging

    caplog.set_level(logging.INFO)
    out = tmp_path / "p.pkl"
    assert main(["predict", "--random-weights", "--config", "tiny", "--nusc", str(world / "data"), "--out",
                 str(out), "--samples", "7", "--threads", "1"]) == 0
    wrote = [r.getMessage() for r in caplog.records if r.getMessage().startswith("wrote")]
    assert wrote == [f"wrote 7 samples to {out}"]                      # the merged file only, no parts


def test_build_reads_the_checkpoint_once(tmp_path, monkeypatch):
    from guide_bench.core.fileio import sha256_file
    from guide_bench.model import checkpoint as ckpt
    from guide_bench.model.weights import default_checkpoint

    path = default_checkpoint()
    reads = []
    real = Path.read_bytes
    monkeypatch.setattr(Path, "read_bytes", lambda self: reads.append(self) or real(self))
    for name in ("read_header", "read_state_dict", "config_of_checkpoint"):
        monkeypatch.setattr(ckpt, name, lambda *a, **k: pytest.fail("read the checkpoint again"))
    monkeypatch.setattr(runner, "sha256_file", lambda *a: pytest.fail("hashed the file again"), raising=False)
    model, meta = runner.build(None, path)
    assert reads == [path]
    assert meta["checkpoint_sha256"] == sha256_file(path) and meta["config"] == "tiny-synth"
    assert meta["temporal"] is False


def test_quirks_default_follows_the_checkpoint_format():
    assert runner.resolve_quirks(None, "guide_gs32.pth") == "release"      # the released checkpoint
    assert runner.resolve_quirks(None, "model.safetensors") == "fixed"     # guide-bench's own
    assert runner.resolve_quirks(None, None) == "fixed"                    # random weights
    assert runner.resolve_quirks("fixed", "guide_gs32.pth") == "fixed"
    assert runner.resolve_quirks("release", None) == "release"
    with pytest.raises(ValueError, match="quirks"):
        runner.resolve_quirks("paper", None)


def test_quirks_are_recorded_and_release_emits_cls_scores_in_the_top_k_order(world, tmp_path):
    args = ["predict", "--random-weights", "--config", "tiny", "--nusc", str(world / "data"),
            "--split", "val", "--samples", "2", "--no-progress", "--threads", "1"]
    assert main(args + ["--out", str(tmp_path / "f.pkl")]) == 0
    assert main(args + ["--out", str(tmp_path / "r.pkl"), "--quirks", "release"]) == 0
    fixed, release = read_predictions(tmp_path / "f.pkl", P), read_predictions(tmp_path / "r.pkl", P)
    assert fixed.meta["model"]["quirks"] == "fixed" and release.meta["model"]["quirks"] == "release"
    for tok in fixed.tokens:
        f, r = fixed.detections(tok), release.detections(tok)
        for key in ("boxes", "scores", "labels", "track_ids"):
            assert np.array_equal(f[key], r[key])
        # the same max sigmoids, in the top-k (descending) order instead of the boxes' order
        assert np.array_equal(r["cls_scores"], np.sort(f["cls_scores"])[::-1])
        assert not np.array_equal(r["cls_scores"], f["cls_scores"])
    from guide_bench.formats.predictions import merge_prediction_files as merge

    with pytest.raises(ValueError, match="another model"):     # files of both quirks do not merge
        merge([tmp_path / "f.pkl", tmp_path / "r.pkl"], tmp_path / "m.pkl", P)
