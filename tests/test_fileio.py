import os
import stat

import pytest

from guide_bench.fileio import atomic_write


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
