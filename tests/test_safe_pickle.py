"""Pins the restricted unpickler: plain data and arrays load, code and truncated files are refused."""

import os
import pickle

import numpy as np
import pytest

from guide_bench.core.safe_pickle import UnsafePickleError, safe_load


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


# --- torch tensors (the released GUIDE dump), without torch -----------------------------------

def test_torch_tensors_rebuilt_as_numpy(tmp_path):
    from tests.torch_pickle_helpers import FakeTensor, dumps_with_fake_torch

    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    ids = np.array([5, 7, 9], np.int64)

    def make(m):
        return [{"img_bbox": {"boxes_3d": FakeTensor(a, m), "ids": FakeTensor(ids, m, offset=2),
                              "t": FakeTensor(a, m, transpose=True), "w": FakeTensor(a, m, wrapped=True),
                              "np": np.ones(2)}}]

    p = tmp_path / "results.pkl"
    p.write_bytes(dumps_with_fake_torch(make))
    with pytest.raises(UnsafePickleError, match="torch._utils._rebuild_tensor_v2"):
        safe_load(p)  # torch globals are refused unless asked for
    r = safe_load(p, torch_tensors=True)[0]["img_bbox"]
    np.testing.assert_array_equal(r["boxes_3d"], a)
    assert r["boxes_3d"].dtype == np.float32
    np.testing.assert_array_equal(r["ids"], ids)
    np.testing.assert_array_equal(r["t"], a.T)
    np.testing.assert_array_equal(r["w"], a)


def test_command_hidden_in_a_torch_storage_is_refused(tmp_path, monkeypatch):
    from tests.torch_pickle_helpers import FakeTensor, dumps_with_fake_torch

    monkeypatch.chdir(tmp_path)
    p = tmp_path / "evil_dump.pkl"
    evil = dumps_with_fake_torch(lambda m: [FakeTensor(np.zeros(3, np.float32), m, payload=_RunsCommand())])
    p.write_bytes(evil)
    with pytest.raises(UnsafePickleError, match=r"refused to load (posix|os)\.system"):
        safe_load(p, torch_tensors=True)
    assert not (tmp_path / "pwned.txt").exists()


def test_truncated_torch_storage(tmp_path):
    from tests.torch_pickle_helpers import FakeTensor, dumps_with_fake_torch

    # the embedded torch.save stream declares 1000 elements but holds 990
    data = dumps_with_fake_torch(lambda m: [FakeTensor(np.arange(1000, dtype=np.float64), m, truncate=80)])
    p = tmp_path / "cut.pkl"
    p.write_bytes(data)
    with pytest.raises(ValueError, match="cut.pkl: truncated or inconsistent torch storage"):
        safe_load(p, torch_tensors=True)
