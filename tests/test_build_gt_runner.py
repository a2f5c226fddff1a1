"""build-gt over many samples: resumable (same bytes as one run), deterministic across worker
counts, bad input counted or refused with messages naming the file and the sample."""

import pickle

import numpy as np
import pytest

from gt_builder.loaders import load_devkit, load_infos
from gt_builder.runner import run_build
from guide_bench.cli import main
from guide_bench.formats.gt_store import read_gt_store
from tests.build_gt_helpers import SHAPE, P, info_of, sample, small_dataset, tree_bytes


class Interrupt(Exception):
    pass


def stop_after(k):
    def hook(done):
        if done == k:
            raise Interrupt
    return hook


def build(samples, out, **kw):
    kw.setdefault("workers", 1)
    return run_build(samples, out, split="val", source="infos", protocol=P, progress=False, **kw)


def test_interrupted_run_resumes_to_the_same_bytes(tmp_path):
    samples, _, _ = small_dataset(tmp_path / "data")
    one = build(samples, tmp_path / "one")
    assert (one.built, one.skipped, one.failed) == (5, 0, [])
    with pytest.raises(Interrupt):
        build(samples, tmp_path / "two", after_sample=stop_after(2))
    part = tree_bytes(tmp_path / "two")
    assert sum(k.endswith("labels.npz") for k in part) == 2 and "gt_store_val.npz" not in part
    assert not [k for k in part if k.endswith(".tmp")]
    again = build(samples, tmp_path / "two")
    assert (again.built, again.skipped) == (3, 2)
    assert tree_bytes(tmp_path / "one") == tree_bytes(tmp_path / "two")


def test_rerun_checks_finished_samples_and_rebuilds_a_broken_one(tmp_path):
    samples, _, _ = small_dataset(tmp_path / "data")
    build(samples, tmp_path / "out")
    want = tree_bytes(tmp_path / "out")
    victim = next((tmp_path / "out").rglob("labels.npz"))
    victim.write_bytes(victim.read_bytes()[:1000])  # a truncated file
    (victim.parent / ".labels.npz.abc.tmp").write_bytes(b"litter of a killed run")
    again = build(samples, tmp_path / "out")
    assert (again.built, again.skipped) == (1, 4)
    assert tree_bytes(tmp_path / "out") == want


def test_two_workers_give_the_same_bytes_as_one(tmp_path):
    samples, _, _ = small_dataset(tmp_path / "data", n_samples=6, seed=3)
    build(samples, tmp_path / "w1", workers=1)
    build(samples, tmp_path / "w2", workers=2)
    assert tree_bytes(tmp_path / "w1") == tree_bytes(tmp_path / "w2")


def test_store_holds_samples_in_timestamp_order(tmp_path):
    samples, _, _ = small_dataset(tmp_path / "data")
    st = read_gt_store(build(samples, tmp_path / "out").store)
    assert list(st.sample_token) == [s.token for s in sorted(samples, key=lambda s: s.timestamp)]
    assert np.all(np.diff(st.timestamp) > 0)
    assert st.meta["convention"] == "guide" and st.meta["source"] == "infos" and st.meta["split"] == "val"
    assert st.meta["protocol"] == "guide-occ-v1" and st.meta["protocol_config"]["name"] == "guide-occ-v1"
    # each sample: car (3 pts) and truck (2 pts) count; the pedestrian has 0 pts, debris is no class
    assert list(st.n_instances_per_sample()) == [2] * 5
    assert np.allclose(st.ego2global_translation, [100.0, 200.0, 0.0])


def test_bad_labels_are_counted_and_reported(tmp_path):
    samples, occ3d, _ = small_dataset(tmp_path / "data")
    paths = [s.labels_path for s in samples]
    import os

    os.remove(paths[0])
    with open(paths[1], "wb") as f:
        f.write(b"not a zip")
    np.savez(paths[2], semantics=np.zeros(SHAPE, np.int32), mask_lidar=np.zeros(SHAPE, np.uint8),
             mask_camera=np.zeros(SHAPE, np.uint8))
    np.savez(paths[3], semantics=np.zeros((200, 200, 8), np.uint8), mask_lidar=np.zeros(SHAPE, np.uint8),
             mask_camera=np.zeros(SHAPE, np.uint8))
    summary = build(samples, tmp_path / "out")
    assert (summary.built, summary.skipped, summary.store) == (1, 0, None)
    msgs = dict(summary.failed)
    assert set(msgs) == {s.token for s in samples[:4]}
    assert "does not exist" in msgs["tok00"] and paths[0] in msgs["tok00"] and "tok00" in msgs["tok00"]
    assert "corrupt" in msgs["tok01"] and paths[1] in msgs["tok01"]
    assert "semantics has dtype int32" in msgs["tok02"]
    assert "semantics has shape (200, 200, 8)" in msgs["tok03"]
    text = summary.format()
    assert "built 1, skipped 0 (already built), failed 4" in text and "not written" in text


def _write_infos(path, infos):
    with open(path, "wb") as f:
        pickle.dump({"infos": infos, "metadata": {}}, f)
    return path


def test_infos_errors_name_the_file_sample_and_field(tmp_path):
    s = sample([[0, 0, 0, 1, 1, 1, 0]], ["car"], token="tokA")
    good = info_of(s)
    for broken, pattern in [
        ({k: v for k, v in good.items() if k != "instance_inds"}, r"tokA.*lacks \['instance_inds'\]"),
        (dict(good, lidar_token=""), r"tokA.*no LIDAR_TOP"),
        (dict(good, gt_boxes=np.zeros((1, 5))), r"tokA.*gt_boxes has shape \(1, 5\)"),
        (dict(good, timestamp="noon"), r"tokA.*timestamp 'noon' is not an integer"),
        (dict(good, gt_names=np.array(["car", "car"])), r"tokA.*gt_names has shape \(2,\)"),
        (dict(good, gt_names=np.array(["vehicle.hovercraft"])),
         r"tokA.*unknown category name 'vehicle.hovercraft'"),
    ]:
        path = _write_infos(tmp_path / "nuscenes_infos_val.pkl", [broken])
        with pytest.raises(ValueError, match=pattern) as e:
            load_infos(path, tmp_path, P)
        assert f"{path}: infos[0]" in str(e.value)
    with pytest.raises(ValueError, match="expected a dict with an 'infos' list"):
        (tmp_path / "x.pkl").write_bytes(pickle.dumps(3))
        load_infos(tmp_path / "x.pkl", tmp_path, P)
    with pytest.raises(ValueError, match="refused to load posix.system"):
        (tmp_path / "evil.pkl").write_bytes(b"cposix\nsystem\n(S'true'\ntR.")
        load_infos(tmp_path / "evil.pkl", tmp_path, P)


def test_devkit_sample_without_lidar_top(tmp_path):
    import json

    from guide_bench.formats import nuscenes

    tables = {"scene": [{"token": "st", "name": "scene-0001", "first_sample_token": "tokB"}],
              "sample": [{"token": "tokB", "scene_token": "st", "timestamp": 0, "next": "", "prev": ""}],
              "sensor": [{"token": "cam", "channel": "CAM_FRONT"}],
              "calibrated_sensor": [{"token": "cs", "sensor_token": "cam"}],
              "sample_data": [{"token": "c", "sample_token": "tokB", "calibrated_sensor_token": "cs",
                               "is_key_frame": True}]}
    (tmp_path / "v1.0-trainval").mkdir()
    for name, recs in tables.items():
        (tmp_path / "v1.0-trainval" / f"{name}.json").write_text(json.dumps(recs))
    with pytest.raises(ValueError, match=r"v1.0-trainval \(sample tokB\): no keyframe sample_data for "
                                         r"\['LIDAR_TOP'\]"):
        nuscenes.keyframes(nuscenes.Tables(tmp_path, "v1.0-trainval"), "all")
    with pytest.raises(ValueError, match=r"v1.0-trainval: cannot load the nuScenes tables"):  # incomplete
        load_devkit(tmp_path, "v1.0-trainval", "all", tmp_path / "gts", P)


def test_conventions_do_not_mix_in_one_output(tmp_path):
    samples, _, _ = small_dataset(tmp_path / "data", n_samples=1)
    build(samples, tmp_path / "out")
    with pytest.raises(ValueError, match="convention='guide' \\(now 'sparseocc'\\)"):
        build(samples, tmp_path / "out", convention="sparseocc")


def test_cli_from_infos(tmp_path, capsys):
    samples, occ3d, infos = small_dataset(tmp_path / "data")
    args = ["build-gt", "--infos", str(infos), "--occ3d", str(occ3d), "--out", str(tmp_path / "out"),
            "--workers", "1", "--no-progress"]
    assert main(args) == 0
    assert "built 5, skipped 0" in capsys.readouterr().out
    assert main(args) == 0
    assert "built 0, skipped 5" in capsys.readouterr().out
    st = read_gt_store(tmp_path / "out" / "gt_store_val.npz")
    assert st.n_samples == 5 and st.meta["inputs"]["infos_sha256"]
    for s in samples:
        assert (tmp_path / "out" / s.scene_name / s.lidar_token / "labels.npz").is_file()
    assert main(["build-gt", "--occ3d", str(occ3d), "--out", str(tmp_path / "o")]) == 1
    assert "exactly one of --nusc DIR or --infos PKL" in capsys.readouterr().err
    assert main(args[:5] + ["--out", str(tmp_path / "so"), "--convention", "sparseocc", "--workers", "1",
                             "--no-progress"]) == 0
    for s in samples:
        z = np.load(tmp_path / "so" / s.scene_name / s.token / "labels.npz")
        assert z["instances"].dtype == np.uint8 and list(z.files)[0] == "semantics"
