"""Ray origins from keyframe poses (docs/ray_metrics.md): every keyframe's lidar position in the
sample's ego frame, |x|, |y| < 39 m, at most 8 by round(linspace), worked out by hand."""

import pickle

import numpy as np
import pytest

from guide_bench.formats.ray_origins import Keyframe, ScenePoses, load_poses

LIDAR = np.array([0.986, 0.0, 1.84])
YAW90 = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # ego x along global y


def drive(n=20, step=5.0):
    """n keyframes 5 m apart, driving along global +y (ego yaw 90 deg), same lidar mount."""
    return [Keyframe(f"k{k:02d}", 1000 * k, LIDAR, np.array([1.0, 0, 0, 0]), np.array([3.0, step * k, 0.5]),
                     YAW90) for k in range(n)]


def test_origins_of_a_straight_drive():
    poses = ScenePoses({"scene": drive()}, "test")
    o = poses.origins("k10")
    # frame k sits 5 (k - 10) m ahead: its lidar at x = 5 (k - 10) + 0.986; |x| < 39 keeps k = 3..17
    # (15 frames), round(linspace(0, 14, 8)) = 0, 2, ..., 14 picks k = 3, 5, ..., 17: not k = 10 itself
    ks = np.arange(3, 18, 2)
    want = np.stack([5.0 * (ks - 10) + 0.986, np.zeros(8), np.full(8, 1.84)], axis=1)
    assert np.allclose(o, want, atol=1e-9)
    # near the scene's start fewer frames qualify: k = 0..7 from k = 0 (x = 0.986 ... 35.986)
    o0 = poses.origins("k00")
    assert len(o0) == 8 and np.allclose(o0[:, 0], 5.0 * np.arange(8) + 0.986, atol=1e-9)
    assert np.allclose(o0[0], LIDAR)  # its own lidar origin, exactly where the mount puts it


def test_scene_of_few_frames_keeps_all_and_unknown_sample_is_an_error():
    poses = ScenePoses({"scene": drive(3)}, "poses.pkl")
    assert len(poses.origins("k01")) == 3
    with pytest.raises(ValueError, match="poses.pkl: no keyframe pose for sample nope"):
        poses.origins("nope")


def test_from_infos_sorted_by_time(tmp_path):
    frames = drive(12)
    infos = []
    for k in frames[::-1]:  # listed backwards
        infos.append({"token": k.token, "timestamp": k.timestamp, "scene_token": "s",
                      "lidar2ego_translation": k.lidar2ego_t, "lidar2ego_rotation": k.lidar2ego_q,
                      "ego2global_translation": k.ego2global_t, "ego2global_rotation": k.ego2global_q})
    path = tmp_path / "infos.pkl"
    path.write_bytes(pickle.dumps({"infos": infos}))
    a, b = load_poses(path), ScenePoses({"s": frames}, "x")
    assert np.array_equal(a.origins("k05"), b.origins("k05"))
    del infos[3]["ego2global_rotation"]
    path.write_bytes(pickle.dumps({"infos": infos}))
    with pytest.raises(ValueError, match=r"infos\[3\]: entry lacks"):
        load_poses(path)
