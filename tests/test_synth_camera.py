"""Camera images and lidar sweeps of the synthetic world agree with its labels (tiny preset)."""

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from guide_bench.core.protocol import load_protocol
from guide_bench.formats.occ3d import read_occ3d_labels
from guide_bench.synth import dataset, sensors
from guide_bench.synth.camera import render_camera, render_cameras, sample_inputs, scene_look
from guide_bench.synth.catalog import occ3d_class
from guide_bench.synth.render import render
from tests.camera_reference import ray_boxes_reference, render_reference

P = load_protocol()

TINY = dataset.PRESETS["tiny"]


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_cam")
    dataset.generate(out, P, "tiny", seed=0)
    return out


@pytest.fixture(scope="module")
def nusc(tiny_dir):
    from nuscenes import NuScenes

    return NuScenes("v1.0-trainval", str(tiny_dir), verbose=False)


@pytest.fixture(scope="module")
def scene0(tiny_dir):
    """The first tiny scene re-created in memory, with its renders of sample 2."""
    job = dataset.scene_jobs(tiny_dir, TINY, 0, 1.0, P, TINY.camera_size)[0]
    scene, _ = dataset.scene_of_job(job)
    k = 2
    frame = render(scene, k)
    look = scene_look(scene)
    images = render_cameras(scene, frame, look, k, TINY.camera_size)
    return scene, job, k, frame, look, images


def _sample_token(nusc, scene_name, k):
    scene = next(s for s in nusc.scene if s["name"] == scene_name)
    t = scene["first_sample_token"]
    for _ in range(k):
        t = nusc.get("sample", t)["next"]
    return t


def test_sensor_files_match_records_and_renders(tiny_dir, nusc, scene0):
    from nuscenes.utils.data_classes import LidarPointCloud

    scene, job, k, frame, _, images = scene0
    w, h = TINY.camera_size
    for sd in nusc.sample_data:
        path = tiny_dir / sd["filename"]
        assert path.is_file(), sd["filename"]
        if sd["fileformat"] == "jpg":
            with Image.open(path) as im:
                assert im.format == "JPEG" and im.size == (sd["width"], sd["height"]) == (w, h)
    sample = nusc.get("sample", _sample_token(nusc, scene.name, k))
    for image in images:
        sd = nusc.get("sample_data", sample["data"][image.channel])
        cal = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        np.testing.assert_allclose(cal["camera_intrinsic"], image.camera.intrinsic)
        decoded = np.asarray(Image.open(tiny_dir / sd["filename"]).convert("RGB"), np.float64)
        assert np.abs(decoded - image.rgb).mean() < 4.0  # the file is this render (JPEG loss only)
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    pc = LidarPointCloud.from_file(str(tiny_dir / lidar["filename"]))
    raw = np.fromfile(tiny_dir / lidar["filename"], np.float32).reshape(-1, 5)
    assert pc.points.shape == (4, len(frame.sweep.points))
    ego = pc.points[:3].T @ sensors.lidar_rotation().T + np.array(sensors.LIDAR_TRANSLATION)
    np.testing.assert_allclose(ego, frame.sweep.points, atol=1e-4)
    np.testing.assert_array_equal(raw[:, 4], frame.sweep.ring)
    assert set(np.unique(raw[:, 4])) <= set(range(32)) and len(np.unique(raw[:, 4])) > 20


def test_intrinsics_scale_with_camera_size():
    full = sensors.cameras()[0].intrinsic
    half = sensors.cameras((800, 450))[0].intrinsic
    np.testing.assert_allclose(half[:2], full[:2] / 2)
    assert sensors.parse_camera_size("800x450") == (800, 450)
    with pytest.raises(ValueError, match="WIDTHxHEIGHT"):
        sensors.parse_camera_size("800*450")


def test_numba_renderer_equals_numpy_reference(scene0):
    scene, _, k, frame, look, _ = scene0
    inputs = sample_inputs(scene, frame.layout, look, k)
    w, h = 64, 36
    for j, cam in enumerate(sensors.cameras((w, h))):
        fast = render_camera(inputs, cam, w, h, j)
        rgb, depth, shape = render_reference(scene, inputs, cam, w, h, j)
        np.testing.assert_array_equal(fast.shape, shape)
        np.testing.assert_array_equal(fast.depth, depth)
        np.testing.assert_array_equal(fast.rgb, rgb)
        assert len(np.unique(shape)) > 5  # ground, sky and several shapes in view


def _instance_of_shape(frame, look):
    """Instance index of each layout shape (-1 static)."""
    lay = frame.layout
    owner = [np.full(len(lay.static_boxes), -1)]
    owner += [np.full(len(look.instance_material[i]), i) for i in lay.ann]
    return np.concatenate(owner)


def test_box_centres_project_onto_their_objects(nusc, scene0):
    """GT box centre -> devkit camera frame -> view_points: the pixel shows that object, whenever
    nothing else lies between the camera and the centre (checked with the reference ray caster)."""
    from nuscenes.utils.geometry_utils import view_points

    scene, job, k, frame, look, images = scene0
    key, name = dataset.token_key(job[9], job[1]), job[3]
    inst_of = {dataset.token(key, name, "instance", i): i for i in range(len(scene.instances))}
    shape_inst = _instance_of_shape(frame, look)
    shapes = frame.layout.shapes()
    sample = nusc.get("sample", _sample_token(nusc, scene.name, k))
    det = set(load_protocol().detection_classes)
    checked = 0
    for image in images:
        cam = image.camera
        _, boxes, K = nusc.get_sample_data(sample["data"][image.channel])
        np.testing.assert_allclose(K, cam.intrinsic)
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            i = inst_of[ann["instance_token"]]
            if box.center[2] < 1.0 or box.name not in _categories_of(det):
                continue
            u, v = view_points(box.center[:, None], K, normalize=True)[:2, 0]
            if not (0 <= u < image.rgb.shape[1] and 0 <= v < image.rgb.shape[0]):
                continue
            centre_ego = cam.rotation @ box.center + cam.translation
            own = shape_inst == i
            if not _inside_any(centre_ego, shapes[own]):
                continue  # the centre lies between parts (e.g. a rack's bars)
            # unoccluded: rays through the centre's projection and one pixel around it reach the
            # centre's depth without meeting any other shape
            near = np.array([[u + du, v + dv, 1.0] for du in (-1, 0, 1) for dv in (-1, 0, 1)])
            r = near @ np.linalg.inv(K).T  # camera frame, z = 1
            norm = np.linalg.norm(r, axis=1)
            t, _, _ = ray_boxes_reference(cam.translation, (r / norm[:, None]) @ cam.rotation.T, shapes[~own])
            if (t / norm < box.center[2]).any():
                continue
            hit = image.shape[int(v), int(u)]
            assert hit >= 0 and shape_inst[hit] == i, (image.channel, box.name, u, v, hit)
            checked += 1
    assert checked >= 10


def _categories_of(det):
    from guide_bench.synth.catalog import CATEGORIES, detection_name

    return {c for c in CATEGORIES if detection_name(c, P) in det}


def _inside_any(p, boxes):
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    dx, dy = p[0] - boxes[:, 0], p[1] - boxes[:, 1]
    along, across = np.abs(c * dx + s * dy), np.abs(-s * dx + c * dy)
    return bool(((along < 0.5 * boxes[:, 3]) & (across < 0.5 * boxes[:, 4])
                 & (np.abs(p[2] - boxes[:, 2]) < 0.5 * boxes[:, 5])).any())


def test_lidar_points_agree_with_rendered_depth(scene0):
    """A lidar point seen by a camera lies at the rendered depth of its pixel (or behind it, hidden
    by parallax between lidar and camera), never in front of every surface around that pixel."""
    scene, _, k, frame, _, images = scene0
    pts = frame.sweep.points
    agree = total = 0
    for image in images:
        cam = image.camera
        pc = (pts - cam.translation) @ cam.rotation
        z = pc[:, 2]
        ok = z > 1.0
        uv = (cam.intrinsic @ pc[ok].T).T
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        h, w = image.depth.shape
        inside = (u >= 1) & (u < w - 1) & (v >= 1) & (v < h - 1)
        u, v, zp = u[inside].astype(int), v[inside].astype(int), z[ok][inside]
        win = np.stack([image.depth[v + dv, u + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], 1)
        lo, hi = win.min(1), win.max(1)
        # footprint: a pixel spans depth * (1 / f) metres; surfaces seen at grazing angles spread
        # further in depth, so compare with the depths of the 3 x 3 pixels around the projection
        tol = 0.02 + 2.0 * zp / cam.intrinsic[0, 0]
        assert (zp >= lo - tol).all(), f"{image.channel}: a lidar return in front of the rendered surface"
        agree += int(((zp >= lo - tol) & (zp <= hi + tol)).sum())
        total += len(zp)
    assert total > 5000 and agree / total > 0.9


def test_visible_object_surface_voxels(tiny_dir, nusc, scene0):
    """Where an image shows an object's surface, its voxel holds the object's class and lies in
    mask_camera (rays through every 8th pixel mark the voxels up to the first occupied one)."""
    scene, _, k, frame, look, images = scene0
    grid = load_protocol().grid
    token = _sample_token(nusc, scene.name, k)
    labels = read_occ3d_labels(tiny_dir / "gts" / scene.name / token / "labels.npz", P)
    np.testing.assert_array_equal(labels.semantics, frame.semantics)
    shape_inst = _instance_of_shape(frame, look)
    lo = np.asarray(grid.range_min)
    same_class = in_mask = total = 0
    for image in images:
        cam = image.camera
        ys, xs = np.nonzero(image.shape >= 0)
        inst = shape_inst[image.shape[ys, xs]]
        sel = inst >= 0
        ys, xs, inst = ys[sel], xs[sel], inst[sel]
        pix = np.stack([xs + 0.5, ys + 0.5, np.ones(len(xs))])
        ray = cam.rotation @ (np.linalg.inv(cam.intrinsic) @ pix)
        p = cam.translation[:, None] + ray * image.depth[ys, xs][None]  # depth = camera z
        p = p + 1e-4 * ray / np.linalg.norm(ray, axis=0)  # just inside the surface
        idx = np.floor((p.T - lo) / grid.voxel_size).astype(int)
        inside = ((idx >= 0) & (idx < np.array(grid.shape))).all(1)
        idx, inst = idx[inside], inst[inside]
        cls = np.array([occ3d_class(scene.instances[i].category, P) for i in inst])
        sem = labels.semantics[idx[:, 0], idx[:, 1], idx[:, 2]]
        same_class += int((sem == cls).sum())
        in_mask += int(labels.mask_camera[idx[:, 0], idx[:, 1], idx[:, 2]].sum())
        total += len(idx)
    assert total > 2000
    assert same_class / total > 0.95, same_class / total
    assert in_mask / total > 0.8, in_mask / total


def test_train_and_val_scenes_never_overlap():
    from nuscenes.utils.splits import create_splits_scenes

    official = create_splits_scenes()
    for preset in dataset.PRESETS.values():
        names = dataset.scene_names(preset)
        train = {n for n, s in names if s == "train"}
        val = {n for n, s in names if s == "val"}
        assert not train & val, preset.name
        assert train <= set(official["train"]) and val <= set(official["val"]), preset.name
        assert len(train) == preset.n_train and len(val) == preset.n_val
    assert dataset.PRESETS["train"].n_train >= 60 and dataset.PRESETS["train"].samples_per_scene >= 20


def test_jpeg_bytes_are_reproducible(scene0):
    image = scene0[5][0]

    def encode():
        buf = io.BytesIO()
        Image.fromarray(image.rgb).save(buf, format="JPEG", quality=dataset.JPEG_QUALITY)
        return buf.getvalue()

    assert encode() == encode()


def test_no_sensor_files_option(tmp_path):
    out = Path(tmp_path)
    dataset.generate(out, P, "tiny", seed=0, sensor_files=False)
    assert not (out / "samples").exists() or not any((out / "samples").rglob("*.*"))


def test_check_finds_missing_and_broken_sensor_files(tiny_dir, tmp_path):
    import shutil

    from guide_bench.synth.validate import dataset_statistics, format_report, sensor_file_report

    good = sensor_file_report(tiny_dir)
    assert not good["none_written"] and good["images"] == 72 and good["sweeps"] == 12
    assert not good["missing"] and not good["bad"] and good["points_per_sweep"] > 10000
    broken = tmp_path / "broken"
    shutil.copytree(tiny_dir, broken)
    jpgs = sorted((broken / "samples" / "CAM_FRONT").glob("*.jpg"))
    jpgs[0].unlink()
    Image.new("RGB", (16, 9)).save(jpgs[1], format="JPEG")  # wrong size
    jpgs[2].write_bytes(b"not a jpeg")
    sweep = sorted((broken / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))[0]
    sweep.write_bytes(sweep.read_bytes()[:-4])  # not a multiple of 5 columns
    rep = sensor_file_report(broken)
    assert rep["missing"] == [f"samples/CAM_FRONT/{jpgs[0].name}"]
    assert len(rep["bad"]) == 3 and "16x9" in " ".join(rep["bad"])
    stats = dataset_statistics(broken, P)
    text = format_report({"dir": str(broken), "version": "v1.0-trainval", "sensor_files": rep,
                          "statistics": stats})
    assert "1 missing, 3 unreadable -> FAILED" in text
