"""The synthetic nuScenes + Occ3D world, end to end on the tiny preset."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from pyquaternion import Quaternion

from benchmarks.reference.synth import cast_rays_reference
from guide_bench import cli, synth
from guide_bench.core.protocol import load_protocol
from guide_bench.core.safe_pickle import safe_load
from guide_bench.formats.occ3d import read_occ3d_labels
from guide_bench.synth import catalog, sensors
from guide_bench.synth.validate import infos_boxes_in_ego

P = load_protocol()

REAL = Path(__file__).parent / "data" / "occ3d_real_frame" / "labels.npz"


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_tiny")
    summary = synth.generate(out, P, "tiny", seed=0)
    return out, summary


@pytest.fixture(scope="session")
def nusc(tiny):
    from nuscenes import NuScenes

    return NuScenes("v1.0-trainval", str(tiny[0]), verbose=False)


@pytest.fixture(scope="session")
def infos(tiny):
    return safe_load(tiny[0] / "nuscenes_infos_val.pkl")


def _tree_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_tables_load_with_devkit(tiny, nusc):
    out, summary = tiny
    assert summary["version"] == "v1.0-trainval" and summary["scenes"] == 2 and summary["samples"] == 12
    for table in nusc.table_names:
        assert len(getattr(nusc, table)) > 0, table
    assert len(nusc.table_names) == 13
    from nuscenes.utils.splits import create_splits_scenes

    val = create_splits_scenes()["val"]
    splits = json.loads((out / "v1.0-trainval" / "splits.json").read_text())
    assert splits == {"train": [], "val": val[:2]}
    assert [s["name"] for s in nusc.scene] == val[:2]
    for scene in nusc.scene:
        tokens, t = [], scene["first_sample_token"]
        while t:
            tokens.append(t)
            t = nusc.get("sample", t)["next"]
        assert len(tokens) == scene["nbr_samples"] == 6 and tokens[-1] == scene["last_sample_token"]
        stamps = [nusc.get("sample", t)["timestamp"] for t in tokens]
        assert np.all(np.diff(stamps) == 500_000)  # keyframes 0.5 s apart, in microseconds
    for sample in nusc.sample:
        assert set(sample["data"]) == {"LIDAR_TOP", *sensors.CAMERAS}
    cam = nusc.get("calibrated_sensor", nusc.get("sample_data", nusc.sample[0]["data"]["CAM_FRONT"])[
        "calibrated_sensor_token"])
    # the tiny preset writes 320 x 180 images: the 1600 x 900 rig's intrinsics scaled by 1/5
    assert np.isclose(cam["camera_intrinsic"][0][0], 1266.4 / 5)
    assert nusc.map[0]["mask"].mask().shape == (64, 64)  # the map PNG loads


def test_gt_copy_scores_are_one(tiny):
    report = synth.check(tiny[0], P)
    scores = report["devkit_gt_copy"]
    assert scores["mAP"] == pytest.approx(1.0) and scores["NDS"] == pytest.approx(1.0)
    assert scores["AMOTA"] == pytest.approx(1.0) and scores["IDS"] == 0
    assert report["ok"]
    stats = report["statistics"]
    levels = stats["crowding_levels"]
    assert sum(levels.values()) == 12
    assert levels["low"] > 0 and levels["medium"] + levels["high"] > 0  # tiny has variety
    assert 0 < stats["annotations_with_zero_lidar_pts"] < 0.5
    assert 0 < stats["object_voxels_outside_boxes"] < 1
    assert 0 < stats["eval_instances_hidden_from_cameras"] < 1
    v = stats["voxel_fractions"]
    assert 0.85 < v["free"] < 0.97 and 0.02 < v["mask_camera"] < 0.2


def test_annotations_valid(nusc):
    attr = {a["token"]: a["name"] for a in nusc.attribute}
    assert {c["name"] for c in nusc.category} == set(catalog.CATEGORIES)
    assert {v["token"] for v in nusc.visibility} == {"1", "2", "3", "4"}
    seen = set()
    for ann in nusc.sample_annotation:
        cat = ann["category_name"]
        seen.add(cat)
        names = [attr[t] for t in ann["attribute_tokens"]]
        allowed = catalog.allowed_attributes(cat)
        assert len(names) <= 1 and set(names) <= set(allowed), (cat, names)
        if allowed and catalog.detection_name(cat, P):
            assert len(names) == 1, cat  # detection classes with attributes always carry one
        assert ann["visibility_token"] in {"1", "2", "3", "4"}
        w, ln, h = ann["size"]
        assert min(w, ln, h) > 0
        assert ann["num_lidar_pts"] >= 0 and ann["num_radar_pts"] == 0
    assert len(seen) >= 8
    # instance chains: first..last through next links, every link mirrored by prev
    for inst in nusc.instance:
        chain, t = [], inst["first_annotation_token"]
        while t:
            a = nusc.get("sample_annotation", t)
            assert a["instance_token"] == inst["token"]
            if a["next"]:
                assert nusc.get("sample_annotation", a["next"])["prev"] == t
            chain.append(t)
            t = a["next"]
        assert len(chain) == inst["nbr_annotations"] >= 2 and chain[-1] == inst["last_annotation_token"]
        assert not np.isnan(nusc.box_velocity(chain[0])).any()
        # nuScenes's rule: labelled from the first to the last sample with lidar points (a single
        # seen sample is extended by one neighbour so that the velocity is defined)
        pts = [nusc.get("sample_annotation", t)["num_lidar_pts"] for t in chain]
        assert (pts[0] > 0 and pts[-1] > 0) or (len(pts) == 2 and max(pts) > 0), pts


def test_infos_agree_with_tables(nusc, infos):
    assert infos["metadata"] == {"version": "v1.0-trainval"}
    rows = infos["infos"]
    assert [r["timestamp"] for r in rows] == sorted(r["timestamp"] for r in rows)
    inst_index = {inst["token"]: i for i, inst in enumerate(nusc.instance)}
    for info in rows:
        sample = nusc.get("sample", info["token"])
        assert info["lidar_token"] == sample["data"]["LIDAR_TOP"]
        assert list(info["ann_tokens"]) == sample["anns"]  # the devkit's annotation order
        sd = nusc.get("sample_data", info["lidar_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        assert np.allclose(info["ego2global_translation"], pose["translation"])
        assert np.allclose(info["lidar2ego_rotation"], cs["rotation"])
        ego_boxes = infos_boxes_in_ego(info)
        yaw_e = 2 * np.arctan2(pose["rotation"][3], pose["rotation"][0])
        c, s = np.cos(yaw_e), np.sin(yaw_e)
        for j, token in enumerate(info["ann_tokens"]):
            ann = nusc.get("sample_annotation", token)
            x, y, z, ln, w, h, yaw = ego_boxes[j]
            g = np.array([c * x - s * y, s * x + c * y, z]) + np.array(pose["translation"])
            np.testing.assert_allclose(g, ann["translation"], atol=1e-9)
            np.testing.assert_allclose([w, ln, h], ann["size"], atol=1e-12)
            yaw_g = 2 * np.arctan2(ann["rotation"][3], ann["rotation"][0])
            assert np.isclose(np.cos(yaw + yaw_e - yaw_g), 1.0)
            assert info["num_lidar_pts"][j] == ann["num_lidar_pts"]
            assert info["valid_flag"][j] == (ann["num_lidar_pts"] > 0)
            assert nusc.instance[info["instance_inds"][j]]["token"] == ann["instance_token"]
            assert inst_index[ann["instance_token"]] == info["instance_inds"][j]
            name = catalog.detection_name(ann["category_name"], P) or ann["category_name"]
            assert info["gt_names"][j] == name
            # velocity: the devkit's box_velocity rotated into the lidar frame
            v = nusc.box_velocity(token)
            r_l = sensors.lidar_rotation()
            expected = (r_l.T @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) @ v)[:2]
            np.testing.assert_allclose(info["gt_velocity"][j], expected, atol=1e-9)
        # cameras: sensor2lidar chains the calibrated sensors
        for channel, cam in info["cams"].items():
            cs_cam = nusc.get("calibrated_sensor", nusc.get("sample_data", cam["sample_data_token"])[
                "calibrated_sensor_token"])
            p_cam = np.array([0.3, -0.2, 5.0])
            r_c = Quaternion(cs_cam["rotation"]).rotation_matrix
            ego_pt = r_c @ p_cam + np.array(cs_cam["translation"])
            lidar_pt = Quaternion(cs["rotation"]).rotation_matrix.T @ (ego_pt - np.array(cs["translation"]))
            np.testing.assert_allclose(cam["sensor2lidar_rotation"] @ p_cam + cam["sensor2lidar_translation"],
                                       lidar_pt, atol=1e-9)
            np.testing.assert_allclose(cam["cam_intrinsic"], cs_cam["camera_intrinsic"])
            assert cam["type"] == channel


def test_masks_are_ray_casts_to_the_first_occupied_voxel(tiny, infos):
    """Recompute both masks of a sample with the independent lock-step caster: equal voxel for voxel."""
    grid = load_protocol().grid
    free = load_protocol().occ3d_index("free")
    info = infos["infos"][3]
    labels = read_occ3d_labels(tiny[0] / "gts" / info["scene_name"] / info["token"] / "labels.npz", P)
    occupied = labels.semantics != free
    lidar = cast_rays_reference(occupied, np.array(sensors.LIDAR_TRANSLATION), sensors.lidar_rays(), grid)
    np.testing.assert_array_equal(lidar, labels.mask_lidar)
    cam = np.zeros_like(lidar)
    for camera in sensors.cameras():
        cam |= cast_rays_reference(occupied, camera.translation, sensors.camera_rays(camera), grid)
    np.testing.assert_array_equal(cam, labels.mask_camera)
    # and the comparison is not vacuous: the camera mask covers more than 2% of the grid
    assert labels.mask_camera.sum() > 0.02 * labels.mask_camera.size


def test_labels_and_ground(tiny, infos):
    p = load_protocol()
    for info in infos["infos"]:
        labels = read_occ3d_labels(tiny[0] / "gts" / info["scene_name"] / info["token"] / "labels.npz", P,
                                   sample=info["token"])
        sem = labels.semantics
        present = set(np.unique(sem).tolist())
        assert {p.occ3d_index("driveable_surface"), p.occ3d_index("free")} <= present
        assert present & {p.occ3d_index("manmade"), p.occ3d_index("vegetation")}
        assert (sem[:, :, 0] != p.occ3d_index("free")).mean() > 0.3  # the ground layer


def test_object_shapes_stick_out_of_boxes():
    rng = np.random.default_rng(0)
    for cat in catalog.CATEGORIES:
        size = catalog.sample_size(rng, cat)
        parts = np.array(catalog.shape_parts(rng, cat, size, (catalog.allowed_attributes(cat) or ("",))[0]))
        assert parts.shape[1] == 7 and (parts[:, 3:6] > 0).all(), cat
    # a bus's mirrors leave its box by ~0.45 m
    size = (11.0, 2.9, 3.4)
    parts = np.array(catalog.shape_parts(rng, "vehicle.bus.rigid", size, "vehicle.moving"))
    reach = np.abs(parts[:, 1]) + 0.5 * parts[:, 4]
    assert 0.3 < reach.max() - 0.5 * size[1] <= 0.5


def test_same_seed_same_bytes_other_seed_differs(tiny, tmp_path):
    from guide_bench.synth import dataset

    again = tmp_path / "again"
    # an interrupted run left its first scene behind: the rerun reuses it, and the bytes are equal
    preset = dataset.PRESETS["tiny"]
    first_job = dataset.scene_jobs(again, preset, 0, 1.0, P, preset.camera_size)[0]
    dataset._scene_job_resumable(first_job)
    assert dataset._part_path(first_job).exists()
    synth.generate(again, P, "tiny", seed=0)
    assert not (again / dataset.PARTS_DIR).exists()
    first = _tree_digest(tiny[0])
    assert _tree_digest(again) == first
    other = tmp_path / "other"
    synth.generate(other, P, "tiny", seed=1)
    digest = _tree_digest(other)
    assert digest["v1.0-trainval/sample_annotation.json"] != first["v1.0-trainval/sample_annotation.json"]
    # writing seed 0 over the seed-1 dataset leaves exactly the seed-0 dataset (stale labels and
    # sensor files removed); two worker processes give the same bytes as one
    synth.generate(other, P, "tiny", seed=0, workers=2)
    assert _tree_digest(other) == first


def test_no_train_scene_shares_a_random_stream_with_a_val_scene(tmp_path):
    # scene indices restart at 0 in every preset: keyed by index alone, the train preset's scene
    # i and the mini preset's val scene i had the same stream, so the same street layout
    import numpy as np

    from guide_bench.synth import dataset

    def first_draws(presets, split):
        out = set()
        for name in presets:
            p = dataset.PRESETS[name]
            for job in dataset.scene_jobs(tmp_path, p, 0, 1.0, P):
                if job[4] == split:
                    rng = np.random.default_rng(dataset.scene_stream(0, job[2], split))
                    out.add(tuple(rng.random(4)))
        return out

    train = first_draws(("train", "mini"), "train")
    val = first_draws(("tiny", "mini", "val"), "val")
    assert len(train) == 60 and len(val) == 150
    assert not train & val


def test_real_occ3d_fixture_reads():
    labels = read_occ3d_labels(REAL, P)
    free = load_protocol().occ3d_index("free")
    assert labels.semantics.shape == (200, 200, 16)
    assert abs((labels.semantics == free).mean() - 0.939) < 0.001
    assert abs(labels.mask_camera.mean() - 0.0677) < 0.001


def test_cli_no_progress_writes_no_bar(tmp_path, capsys):
    assert cli.main(["synth", "--preset", "tiny", "--no-sensor-files", "--out", str(tmp_path / "d"),
                     "--no-progress"]) == 0
    out = capsys.readouterr()
    assert "wrote tiny dataset" in out.out and "synth scenes" not in out.err


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="unknown synth preset"):
        synth.generate(tmp_path, P, "huge")
    with pytest.raises(ValueError, match="seed"):
        synth.generate(tmp_path, P, "tiny", seed=-1)
    with pytest.raises(FileNotFoundError, match="not a synth dataset"):
        synth.check(tmp_path, P)
    assert cli.main(["synth"]) == 1  # neither --out nor --check: one clear error line


def test_cli_check_statistics_json(tiny, tmp_path, capsys):
    out = tmp_path / "stats.json"
    assert cli.main(["synth", "--check", str(tiny[0]), "--no-devkit", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "crowding levels" in printed and "real Occ3D" in printed
    stats = json.loads(out.read_text())["statistics"]
    assert stats["samples"] == 12
    per_sample = stats["eval_instances_per_sample"]["mean"]
    assert sum(stats["eval_instances_per_class"].values()) == round(per_sample * 12)


@pytest.mark.parametrize("seed", [22, 30])  # a median without (22) and with (30) a cross street
def test_median_island_is_other_flat(seed):
    from guide_bench.synth.render import ground_classes, render
    from guide_bench.synth.world import build_scene

    p = load_protocol()
    other_flat = p.occ3d_index("other_flat")
    scene = build_scene("t", 3, np.random.default_rng(seed), 1.0, P)
    assert scene.median and (scene.cross is None) == (seed == 22)
    # on the road, where the roadside strips (some of them other_flat) do not reach
    u, v = np.meshgrid(np.arange(-40, 40, 0.4) + 0.2, np.arange(-2, 2, 0.4) + 0.2, indexing="ij")
    island = np.abs(v) < 0.8
    if scene.cross is not None:
        island &= np.abs(u - scene.cross[0]) >= scene.cross[1]
    ground = ground_classes(scene, u, v)
    assert ground.shape == u.shape
    np.testing.assert_array_equal(ground == other_flat, island)
    # the rendered ground layer: the median is a strip along the road (the ego car drives at
    # v = -1.75 m, so the strip lies near y = +1.75 m, columns 102-107), not the grid's first rows
    sem = render(scene, 0).semantics[:, :, 0]
    assert (sem[:, 102:108] == other_flat).any(axis=1).mean() > 0.5
    assert (sem[:2] == other_flat).mean() < 0.5
