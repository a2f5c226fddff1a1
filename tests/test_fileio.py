"""Pins atomic writes (rename on success, nothing left on failure) and byte-reproducible npz files."""

import os
import stat

import pytest

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write


def test_atomic_write_renames_on_success_with_normal_mode(tmp_path):
    p = tmp_path / "sub" / "f.bin"
    with atomic_write(p) as f:
        f.write(b"abc")
    assert p.read_bytes() == b"abc"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask
    assert [q.name for q in p.parent.iterdir()] == ["f.bin"]


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    p = tmp_path / "f.bin"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_write(p) as f:
            f.write(b"half")
            raise RuntimeError("killed")
    assert p.read_bytes() == b"old"
    assert [q.name for q in tmp_path.iterdir()] == ["f.bin"]


def test_write_npz_reads_back_and_is_byte_reproducible(tmp_path):
    import time

    import numpy as np

    from guide_bench.core.fileio import write_npz

    arrays = {"grid": np.arange(24, dtype=np.uint8).reshape(2, 3, 4), "names": np.array(["a", "bcd"]),
              "empty": np.zeros(0, np.int32), "flags": np.array([True, False]),
              "fortran": np.asfortranarray(np.arange(6.0).reshape(2, 3))}
    write_npz(tmp_path / "a.npz", arrays)
    time.sleep(2.1)  # zip dates have 2 s resolution: a stamped date would differ now
    write_npz(tmp_path / "b.npz", arrays)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    with np.load(tmp_path / "a.npz", allow_pickle=False) as z:
        assert sorted(z.files) == sorted(arrays)
        for k, v in arrays.items():
            assert z[k].dtype == v.dtype and np.array_equal(z[k], v)
    with pytest.raises(UserError, match="object arrays"):
        write_npz(tmp_path / "c.npz", {"o": np.array([{}], dtype=object)})
    assert not (tmp_path / "c.npz").exists()
