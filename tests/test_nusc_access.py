"""Pins guide_bench.formats.nuscenes: one split rule (devkit splits, splits.json, the v1.0-mini
aliases, all), keyframes with their LIDAR_TOP poses, and that build-gt, predict, score --nusc
and the ray origins select the same samples of ``--split val`` on a synthetic v1.0-mini layout."""

from __future__ import annotations

import json

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from guide_bench.formats import nuscenes
from guide_bench.formats.nuscenes import Tables, eval_set, keyframes, split_scene_names

P = load_protocol()
DEVKIT = nuscenes.devkit_splits()
CAMS = ("CAM_FRONT",)


def write_tables(root, version, scenes: dict[str, int], splits: dict | None = None, shuffle_samples=False):
    """Tables of ``scenes`` (name -> number of samples): per sample a LIDAR_TOP and a CAM_FRONT
    keyframe; sample k of scene j has its ego pose at x = 100 j + k, lidar 1.5 m above the ego."""
    t = {n: [] for n in ("scene", "sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose")}
    for ch in ("LIDAR_TOP", *CAMS):
        t["sensor"].append({"token": f"sensor-{ch}", "channel": ch})
        t["calibrated_sensor"].append({"token": f"cs-{ch}", "sensor_token": f"sensor-{ch}",
                                       "translation": [0.0, 0.0, 1.5 if ch == "LIDAR_TOP" else 1.0],
                                       "rotation": [1.0, 0.0, 0.0, 0.0],
                                       "camera_intrinsic": [] if ch == "LIDAR_TOP" else np.eye(3).tolist()})
    for j, (name, n) in enumerate(scenes.items()):
        toks = [f"{name}-s{k}" for k in range(n)]
        t["scene"].append({"token": f"{name}-tok", "name": name, "first_sample_token": toks[0],
                           "last_sample_token": toks[-1], "nbr_samples": n})
        for k, tok in enumerate(toks):
            t["sample"].append({"token": tok, "scene_token": f"{name}-tok", "timestamp": 10**6 * (60 * j + k),
                                "prev": toks[k - 1] if k else "", "next": toks[k + 1] if k + 1 < n else ""})
            for ch in ("LIDAR_TOP", *CAMS):
                sd = f"{tok}-{ch}"
                t["sample_data"].append({"token": sd, "sample_token": tok,
                                         "calibrated_sensor_token": f"cs-{ch}", "ego_pose_token": sd,
                                         "is_key_frame": True, "filename": f"samples/{ch}/{sd}.bin"})
                t["ego_pose"].append({"token": sd, "translation": [100.0 * j + k, 0.0, 0.0],
                                      "rotation": [1.0, 0.0, 0.0, 0.0]})
    if shuffle_samples:
        t["sample"].reverse()
    d = root / version
    d.mkdir(parents=True)
    for name, recs in t.items():
        (d / f"{name}.json").write_text(json.dumps(recs))
    if splits is not None:
        (d / "splits.json").write_text(json.dumps(splits))
    return Tables(root, version)


VAL, TRAIN = DEVKIT["val"][:2], DEVKIT["train"][:1]
MINI_VAL, MINI_TRAIN = DEVKIT["mini_val"], DEVKIT["mini_train"][:1]


def test_devkit_splits_on_a_trainval_layout(tmp_path):
    t = write_tables(tmp_path, "v1.0-trainval", {n: 1 for n in (*TRAIN, *VAL)})
    assert split_scene_names(t, "val") & {*TRAIN, *VAL} == set(VAL)
    assert split_scene_names(t, "train") & {*TRAIN, *VAL} == set(TRAIN)
    assert split_scene_names(t, "all") == {*TRAIN, *VAL}
    assert eval_set("v1.0-trainval", "val") == "val"
    with pytest.raises(ValueError, match="split 'mini_val' needs a v1.0-mini dataset"):
        split_scene_names(t, "mini_val")
    with pytest.raises(ValueError, match="'mine' is not a devkit split .*/splits.json does not exist"):
        split_scene_names(t, "mine")
    test_layout = write_tables(tmp_path / "t", "v1.0-test", {VAL[0]: 1})
    with pytest.raises(ValueError, match="no scene of split 'test' is in the tables"):
        split_scene_names(test_layout, "test")


def test_the_mini_layout_aliases_train_and_val(tmp_path):
    t = write_tables(tmp_path, "v1.0-mini", {n: 1 for n in (*MINI_TRAIN, *MINI_VAL)})
    assert split_scene_names(t, "val") == split_scene_names(t, "mini_val") == set(MINI_VAL)
    assert split_scene_names(t, "train") & set(MINI_TRAIN + MINI_VAL) == set(MINI_TRAIN)
    assert eval_set("v1.0-mini", "val") == "mini_val" and eval_set("v1.0-mini", "train") == "mini_train"
    with pytest.raises(ValueError, match="split 'train_detect' needs a v1.0-trainval dataset"):
        split_scene_names(t, "train_detect")
    with pytest.raises(ValueError, match="'all' cannot be evaluated by the nuScenes devkit"):
        eval_set("v1.0-mini", "all")


def test_custom_splits_json(tmp_path):
    t = write_tables(tmp_path, "v1.0-trainval", {n: 1 for n in (*TRAIN, *VAL)},
                     splits={"mine": [VAL[1], TRAIN[0]], "val": list(VAL), "empty": ["scene-9999"]})
    assert split_scene_names(t, "mine") == {VAL[1], TRAIN[0]}
    assert split_scene_names(t, "val") & {*TRAIN, *VAL} == set(VAL)  # agrees with the devkit: allowed
    with pytest.raises(ValueError, match="neither a devkit split nor in .*splits.json .*mine, val, empty"):
        split_scene_names(t, "other")
    with pytest.raises(ValueError, match="no scene of split 'empty' is in the tables"):
        split_scene_names(t, "empty")
    bad = write_tables(tmp_path / "b", "v1.0-trainval", {n: 1 for n in (*TRAIN, *VAL)},
                       splits={"val": [VAL[0], TRAIN[0]]})
    with pytest.raises(ValueError, match="other scenes under the devkit split name 'val'"):
        split_scene_names(bad, "val")


def test_keyframes_follow_the_chain_with_the_lidar_pose(tmp_path):
    t = write_tables(tmp_path, "v1.0-trainval", {VAL[0]: 3, VAL[1]: 2}, shuffle_samples=True)
    ks = keyframes(t, "val")
    want = [f"{VAL[0]}-s{k}" for k in range(3)] + [f"{VAL[1]}-s{k}" for k in range(2)]
    assert [k.token for k in ks] == want
    assert [k.scene_name for k in ks] == [VAL[0]] * 3 + [VAL[1]] * 2
    k = ks[4]  # scene 1, sample 1: ego at x = 100 * 1 + 1
    np.testing.assert_array_equal(k.ego2global_translation, [101.0, 0.0, 0.0])
    np.testing.assert_array_equal(k.lidar2ego_translation, [0.0, 0.0, 1.5])
    assert k.lidar_token == f"{VAL[1]}-s1-LIDAR_TOP" and k.timestamp == 10**6 * (60 + 1)
    cam = nuscenes.sensor_records(t, k.sample, CAMS)["CAM_FRONT"]
    assert cam.filename == f"samples/CAM_FRONT/{VAL[1]}-s1-CAM_FRONT.bin"
    np.testing.assert_array_equal(cam.intrinsic, np.eye(3))
    with pytest.raises(ValueError, match=r"sample .*-s1\): no keyframe sample_data for \['CAM_BACK'\]"):
        nuscenes.sensor_records(t, k.sample, ("CAM_BACK",))


def test_a_broken_chain_is_an_error(tmp_path):
    write_tables(tmp_path, "v1.0-trainval", {VAL[0]: 2})
    path = tmp_path / "v1.0-trainval" / "sample.json"
    recs = json.loads(path.read_text())
    recs[1]["next"] = recs[0]["token"]
    path.write_text(json.dumps(recs))
    with pytest.raises(ValueError, match=f"sample chain of scene {VAL[0]} loops"):
        keyframes(Tables(tmp_path, "v1.0-trainval"), "val")
    del recs[1]["timestamp"]
    recs[1]["next"] = ""
    path.write_text(json.dumps(recs))
    with pytest.raises(ValueError, match=f"scene {VAL[0]}\\): a table record lacks field 'timestamp'"):
        keyframes(Tables(tmp_path, "v1.0-trainval"), "val")
    with pytest.raises(FileNotFoundError, match="nuScenes table missing"):
        Tables(tmp_path, "v1.0-mini")


# ----------------------------------------------------------------------------- the mini layout


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    from guide_bench import synth
    from guide_bench.synth.dataset import Preset

    root = tmp_path_factory.mktemp("v1-mini")
    preset = Preset("mini-layout-test", 1, 2, 3, (1.0,), 0.0)  # 1 train + 2 val scenes, no sensor files
    synth.generate(root, P, preset, seed=0, version="v1.0-mini")
    return root


def test_synth_writes_the_mini_layout(mini):
    scenes = json.loads((mini / "v1.0-mini" / "scene.json").read_text())
    assert sorted(s["name"] for s in scenes) == sorted([DEVKIT["mini_train"][0], *DEVKIT["mini_val"]])
    assert not (mini / "v1.0-mini" / "splits.json").exists() and not (mini / "v1.0-trainval").exists()
    with pytest.raises(ValueError, match="has 8 val scenes; v1.0-mini has 2 \\(mini_val\\)"):
        from guide_bench import synth

        synth.generate(mini / "refused", P, "mini", version="v1.0-mini")
    assert not (mini / "refused").exists()


def test_every_command_selects_the_same_val_samples_on_the_mini_layout(mini):
    from nuscenes.eval.common.loaders import load_gt
    from nuscenes.eval.detection.data_classes import DetectionBox

    from gt_builder.loaders import load_devkit, load_infos
    from guide_bench.formats.ray_origins import load_poses
    from guide_bench.model.data import records_from_nusc
    from metrics.nusc_eval import load_nusc
    from metrics.nusc_results import split_samples

    version = "v1.0-mini"
    build_gt = [s.token for s in load_devkit(mini, version, "val", mini / "gts", P)]
    predict = [r.token for r in records_from_nusc(mini, version, "val")]
    nusc = load_nusc(mini, version)
    score_nusc = [s.token for s in split_samples(nusc, "val")]
    devkit = load_gt(nusc, eval_set(version, "val"), DetectionBox).sample_tokens
    infos = [s.token for s in load_infos(mini / "nuscenes_infos_val.pkl", mini / "gts", P)[0]]
    assert len(build_gt) == 2 * 3  # the two mini_val scenes, three samples each
    for other in (predict, score_nusc, devkit, infos):
        assert sorted(other) == sorted(build_gt)
    assert build_gt == [s.token for s in load_devkit(mini, version, "mini_val", mini / "gts", P)]
    # score --ray scores the GT store's samples (build-gt's list); the poses cover each of them
    poses = load_poses(mini, version)
    assert all(t in poses for t in build_gt)
    train = [s.token for s in load_devkit(mini, version, "train", mini / "gts", P)]
    assert len(train) == 3 and not set(train) & set(build_gt)


def test_the_devkit_tables_and_the_json_tables_give_the_same_keyframes(mini):
    from metrics.nusc_eval import load_nusc

    a = keyframes(Tables(mini, "v1.0-mini"), "all")
    b = keyframes(Tables.of_devkit(load_nusc(mini, "v1.0-mini")), "all")
    assert [k.token for k in a] == [k.token for k in b] and len(a) == 9
    for x, y in zip(a, b):
        assert x.lidar_token == y.lidar_token
        np.testing.assert_array_equal(x.ego2global_rotation, y.ego2global_rotation)
        np.testing.assert_array_equal(x.lidar2ego_translation, y.lidar2ego_translation)


def test_the_commands_end_to_end_with_split_val_on_the_mini_layout(mini, tmp_path, capsys):
    """build-gt, score --nusc and score --ray through the CLI with `--split val` on v1.0-mini: the
    same samples; a GT store of another split is refused before any sample."""
    from guide_bench.baseline import write_baseline
    from guide_bench.cli import main
    from guide_bench.formats.gt_store import read_gt_store

    common = ["--nusc", str(mini), "--version", "v1.0-mini"]
    gt = tmp_path / "gt"
    assert main(["build-gt", *common, "--occ3d", str(mini / "gts"), "--split", "val", "--out", str(gt),
                 "--convention", "sparseocc", "--workers", "1", "--no-progress"]) == 0
    store = read_gt_store(gt / "gt_store_val.npz")
    write_baseline(store, tmp_path / "p.pkl", P, seed=0)
    out = tmp_path / "run"
    assert main(["score", str(tmp_path / "p.pkl"), "--gt", str(gt), "--out", str(out), *common,
                 "--split", "val", "--ray", "--no-progress"]) == 0
    s = json.loads((out / "metrics_summary.json").read_text())
    assert s["n_samples"] == store.n_samples == 6 and s["ray"]["n_samples"] == 6
    assert s["detection"]["n_samples"] == 6 and s["tracking"]["n_samples"] == 6
    assert main(["build-gt", *common, "--occ3d", str(mini / "gts"), "--split", "train", "--out",
                 str(tmp_path / "gt_train"), "--workers", "1", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["score", str(tmp_path / "p.pkl"), "--gt", str(tmp_path / "gt_train"), "--out",
                 str(tmp_path / "bad"), *common, "--split", "val", "--no-progress", "--allow-missing"]) == 1
    err = capsys.readouterr().err
    assert "the split has 6 samples, the GT store" in err or "not in the GT split" in err
