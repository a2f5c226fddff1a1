"""Pins the Occ3D labels reader: a wrong dtype or a missing field is one clear error."""

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from guide_bench.formats.occ3d import read_occ3d_labels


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
