import os
import pickle

import numpy as np
import pytest

from guide_bench.safe_pickle import UnsafePickleError, safe_load


class _RunsCommand:
    def __reduce__(self):
        return (os.system, ("echo pwned > pwned.txt",))


def test_plain_data_with_arrays_round_trips(tmp_path):
    data = {"infos": [{"token": "a", "gt_boxes": np.arange(14.0).reshape(2, 7),
                       "n": np.int64(3), "f": np.float32(0.5)}], "metadata": {"version": "v"}}
    p = tmp_path / "x.pkl"
    p.write_bytes(pickle.dumps(data, protocol=4))
    back = safe_load(p)
    assert back["infos"][0]["token"] == "a"
    np.testing.assert_array_equal(back["infos"][0]["gt_boxes"], data["infos"][0]["gt_boxes"])
    assert back["infos"][0]["n"] == 3


def test_pickle_that_runs_a_command_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"results": _RunsCommand()}))
    with pytest.raises(UnsafePickleError, match=r"evil.pkl: refused to load (posix|os)\.system"):
        safe_load(p)
    assert not (tmp_path / "pwned.txt").exists()


def test_truncated_pickle(tmp_path):
    p = tmp_path / "t.pkl"
    p.write_bytes(pickle.dumps({"a": np.zeros(100)})[:50])
    with pytest.raises(ValueError, match="t.pkl: not a readable pickle"):
        safe_load(p)
