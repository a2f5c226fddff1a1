from pathlib import Path

import numpy as np
import pytest

from guide_bench.occ3d import read_occ3d_labels

FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "data" / "occ3d_real_frame" / "labels.npz"


def test_real_frame_reads():
    lab = read_occ3d_labels(FIXTURE, sample="real")
    assert lab.semantics.shape == (200, 200, 16)
    # Real Occ3D frame: mostly free (17), some camera-visible voxels.
    assert (lab.semantics == 17).mean() > 0.9
    assert 0 < lab.mask_camera.mean() < 0.2


def test_wrong_dtype_and_missing_field(tmp_path):
    z = np.zeros((200, 200, 16), np.uint8)
    np.savez(tmp_path / "a.npz", semantics=z.astype(np.int64), mask_lidar=z, mask_camera=z)
    with pytest.raises(ValueError, match=r"a.npz \(sample s1\): field semantics has dtype int64"):
        read_occ3d_labels(tmp_path / "a.npz", sample="s1")
    np.savez(tmp_path / "b.npz", semantics=z, mask_lidar=z)
    with pytest.raises(ValueError, match=r"missing field\(s\) \['mask_camera'\]"):
        read_occ3d_labels(tmp_path / "b.npz")
    (tmp_path / "c.npz").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt labels.npz"):
        read_occ3d_labels(tmp_path / "c.npz")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_occ3d_labels(tmp_path / "d.npz")
