"""Pins the Occ3D labels reader: a wrong dtype or a missing field is one clear error, and the
grid shape and class count checked are those of the protocol passed (a custom one is honoured)."""

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol, protocol_from_dict
from guide_bench.formats.occ3d import Occ3DTree, read_occ3d_labels


def _custom_protocol(extra_classes: int, shape=(10, 10, 4)):
    """The default protocol with ``extra_classes`` more Occ3D classes before 'free', on a small grid."""
    d = load_protocol().to_dict()
    d["name"] = "custom-occ3d"
    d["occ3d_classes"] = d["occ3d_classes"][:-1] + [f"extra_{i}" for i in range(extra_classes)] + ["free"]
    d["grid"] = {"range_min": [-2.0, -2.0, -1.0], "range_max": [2.0, 2.0, 0.6], "voxel_size": 0.4,
                 "shape": list(shape)}
    return protocol_from_dict(d, "custom protocol")


def _write_labels(path, semantics):
    z = np.zeros(semantics.shape, np.uint8)
    np.savez(path, semantics=semantics.astype(np.uint8), mask_lidar=z, mask_camera=z)


def test_a_custom_protocol_sets_the_class_count_and_the_grid(tmp_path):
    custom = _custom_protocol(2)  # 18 + 2 = 20 classes: 'free' is 19
    assert len(custom.occ3d_classes) == 20
    sem = np.zeros((10, 10, 4), np.uint8)
    sem[0, 0, 0] = 19  # a valid class of the custom protocol, beyond the default's 18
    _write_labels(tmp_path / "labels.npz", sem)
    labels = read_occ3d_labels(tmp_path / "labels.npz", custom, sample="s1")
    assert labels.semantics[0, 0, 0] == 19 and labels.semantics.shape == (10, 10, 4)
    # the default protocol refuses the same file: its grid is 200 x 200 x 16
    with pytest.raises(ValueError, match=r"semantics has shape \(10, 10, 4\), expected \(200, 200, 16\)"):
        read_occ3d_labels(tmp_path / "labels.npz", load_protocol())
    # a protocol with the default's 18 classes on the small grid refuses class 19 (was: always 18)
    with pytest.raises(ValueError, match=r"\(sample s1\): field semantics has class 19, Occ3D has 18 "):
        read_occ3d_labels(tmp_path / "labels.npz", _custom_protocol(0), sample="s1")
    sem[0, 0, 0] = 20  # one past the custom protocol's last class
    _write_labels(tmp_path / "labels.npz", sem)
    with pytest.raises(ValueError, match="has class 20, Occ3D has 20 classes"):
        read_occ3d_labels(tmp_path / "labels.npz", custom)


def test_a_gts_tree_reads_with_its_protocol(tmp_path):
    custom = _custom_protocol(1)
    sem = np.full((10, 10, 4), 18, np.uint8)  # 'extra_0' in the custom protocol
    (tmp_path / "scene-1" / "tok").mkdir(parents=True)
    _write_labels(tmp_path / "scene-1" / "tok" / "labels.npz", sem)
    tree = Occ3DTree(tmp_path, custom)
    assert tree.samples == [("scene-1", "tok")]
    np.testing.assert_array_equal(tree.get("scene-1", "tok").semantics, sem)
    with pytest.raises(ValueError, match=r"tok\): field semantics has shape"):
        Occ3DTree(tmp_path, load_protocol()).get("scene-1", "tok")


def test_wrong_dtype_and_missing_field(tmp_path):
    z = np.zeros((200, 200, 16), np.uint8)
    np.savez(tmp_path / "a.npz", semantics=z.astype(np.int64), mask_lidar=z, mask_camera=z)
    with pytest.raises(ValueError, match=r"a.npz \(sample s1\): field semantics has dtype int64"):
        read_occ3d_labels(tmp_path / "a.npz", load_protocol(), sample="s1")
    np.savez(tmp_path / "b.npz", semantics=z, mask_lidar=z)
    with pytest.raises(ValueError, match=r"missing field\(s\) \['mask_camera'\]"):
        read_occ3d_labels(tmp_path / "b.npz", load_protocol())
    (tmp_path / "c.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt labels.npz"):
        read_occ3d_labels(tmp_path / "c.npz", load_protocol())
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_occ3d_labels(tmp_path / "d.npz", load_protocol())
