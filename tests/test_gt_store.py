"""Pins the GT store format: byte-identical round trip, path resolution, refusal of bad files."""

import re
from pathlib import Path

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import GTStore, read_gt_store, resolve_store_path, write_gt_store


def tiny_store(**override) -> GTStore:
    """Two samples; sample 0 has two GT instances (one hidden), sample 1 none."""
    V = 200 * 200 * 16
    cam = np.zeros((2, V), bool)
    cam[0, :100] = True
    fields = dict(
        meta={"grid_shape": [200, 200, 16], "protocol": "guide-occ-v1", "split": "val"},
        sample_token=np.array(["s0", "s1"]),
        scene_name=np.array(["scene-0001", "scene-0001"]),
        scene_token=np.array(["sc", "sc"]),
        lidar_token=np.array(["l0", "l1"]),
        timestamp=np.array([1_000_000, 1_500_000], np.int64),
        ego2global_translation=np.zeros((2, 3)),
        ego2global_rotation=np.tile([1.0, 0, 0, 0], (2, 1)),
        inst_offsets=np.array([0, 2, 2], np.int64),
        inst_label=np.array([0, 8], np.int64),
        inst_id=np.array([5, 7], np.int64),
        inst_ann_token=np.array(["a", "b"]),
        inst_box=np.zeros((2, 7)),
        inst_num_lidar_pts=np.array([3, 1], np.int64),
        vox_offsets=np.array([0, 3, 3], np.int64),
        vox_index=np.array([1, 2, 3], np.int64),
        camera_bits=np.packbits(cam, axis=1),
        fg_offsets=np.array([0, 3, 3], np.int64),
        fg_index=np.array([1, 2, 3], np.int64),
        fg_class=np.array([4, 4, 4], np.uint8),
    )
    fields.update(override)
    return GTStore(**fields)


def test_round_trip_and_same_bytes(tmp_path):
    st = tiny_store()
    write_gt_store(tmp_path / "a" / "gt_store_val.npz", st)
    write_gt_store(tmp_path / "b" / "gt_store_val.npz", st)
    a = (tmp_path / "a" / "gt_store_val.npz").read_bytes()
    assert a == (tmp_path / "b" / "gt_store_val.npz").read_bytes()
    back = read_gt_store(tmp_path / "a")  # a directory with one store
    assert back.meta["version"] == 1 and back.meta["split"] == "val"
    assert list(back.voxels(0)) == [1, 2, 3] and back.voxels(1).size == 0
    assert back.instances(1) == slice(2, 2)
    assert back.camera_mask(0).sum() == 100 and back.camera_mask(1).sum() == 0
    assert list(back.n_instances_per_sample()) == [2, 0]


def test_resolve_store_path(tmp_path):
    write_gt_store(tmp_path / "a" / "gt_store_val.npz", tiny_store())
    assert resolve_store_path(tmp_path / "a") == tmp_path / "a" / "gt_store_val.npz"
    assert resolve_store_path(str(tmp_path / "a" / "gt_store_val.npz")) == tmp_path / "a" / "gt_store_val.npz"
    assert resolve_store_path(tmp_path / "a", "val") == tmp_path / "a" / "gt_store_val.npz"
    # a single store is taken whatever the split (the commands check the samples it holds)
    assert resolve_store_path(tmp_path / "a", "train") == tmp_path / "a" / "gt_store_val.npz"
    with pytest.raises(ValueError, match="no gt_store\\*.npz in the directory"):
        resolve_store_path(tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resolve_store_path(tmp_path / "nope.npz")


def test_resolve_store_path_picks_the_split_beside_another(tmp_path):
    # build-gt --split val and --split train into one directory, as docs/model.md does
    write_gt_store(tmp_path / "gt" / "gt_store_val.npz", tiny_store())
    write_gt_store(tmp_path / "gt" / "gt_store_train.npz", tiny_store())
    assert resolve_store_path(tmp_path / "gt", "train") == tmp_path / "gt" / "gt_store_train.npz"
    assert resolve_store_path(tmp_path / "gt", "val") == tmp_path / "gt" / "gt_store_val.npz"
    with pytest.raises(ValueError, match="^" + re.escape(f"{tmp_path / 'gt'}: 2 GT stores in the directory "
                                                         "(gt_store_train.npz, gt_store_val.npz); none is "
                                                         "gt_store_test.npz") + "$"):
        resolve_store_path(tmp_path / "gt", "test")
    with pytest.raises(ValueError, match="2 GT stores in the directory .*name the file, or give the split"):
        read_gt_store(tmp_path / "gt")


def test_train_resolves_gt_by_its_split(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from guide_bench.cli import main
    from guide_bench.model import train_data

    write_gt_store(tmp_path / "gt" / "gt_store_val.npz", tiny_store())
    write_gt_store(tmp_path / "gt" / "gt_store_train.npz", tiny_store())
    (tmp_path / "nusc").mkdir()
    seen = []

    def fake_cache(cache_dir, nusc, infos, split, gt, config, progress=True):
        seen.append((split, gt))
        Path(cache_dir).mkdir(parents=True)
        (Path(cache_dir) / "manifest.json").write_text("{}")

    monkeypatch.setattr(train_data, "ensure_cache", fake_cache)
    args = ["train", "--nusc", str(tmp_path / "nusc"), "--gt", str(tmp_path / "gt"), "--cache-only"]
    assert main([*args, "--out", str(tmp_path / "r1")]) == 0
    assert main([*args, "--out", str(tmp_path / "r2"), "--split", "val"]) == 0
    assert seen == [("train", tmp_path / "gt" / "gt_store_train.npz"),
                    ("val", tmp_path / "gt" / "gt_store_val.npz")]


def test_score_resolves_gt_by_its_split(tmp_path):
    from guide_bench.cli import main
    from guide_bench.formats.predictions import PredictionWriter

    write_gt_store(tmp_path / "gt" / "gt_store_val.npz", tiny_store())
    write_gt_store(tmp_path / "gt" / "gt_store_train.npz", tiny_store(sample_token=np.array(["x", "y"])))
    with PredictionWriter(tmp_path / "p.pkl", load_protocol()) as w:
        for token in tiny_store().sample_token:
            w.add(str(token), [], [], [])
    assert main(["score", str(tmp_path / "p.pkl"), "--gt", str(tmp_path / "gt"), "--out", str(tmp_path / "r"),
                 "--no-progress", "--no-analysis"]) == 0


def test_bad_offsets_rejected(tmp_path):
    with pytest.raises(ValueError, match="inst_offsets"):
        write_gt_store(tmp_path / "x.npz", tiny_store(inst_offsets=np.array([0, 3, 2])))
    assert not list(tmp_path.iterdir())


def test_out_of_grid_voxel_rejected(tmp_path):
    with pytest.raises(ValueError, match="vox_index has voxel indices outside the grid"):
        write_gt_store(tmp_path / "x.npz", tiny_store(vox_index=np.array([1, 2, 640000])))


def test_wrong_version_and_corrupt_file(tmp_path):
    import json
    import zipfile

    p = tmp_path / "gt_store_val.npz"
    write_gt_store(p, tiny_store())
    with zipfile.ZipFile(p) as zf:
        items = {n: zf.read(n) for n in zf.namelist()}
    meta = json.loads(items["meta.json"])
    meta["version"] = 99
    items["meta.json"] = json.dumps(meta).encode()
    q = tmp_path / "old.npz"
    with zipfile.ZipFile(q, "w") as zf:
        for n, b in items.items():
            zf.writestr(n, b)
    with pytest.raises(ValueError, match="version 99"):
        read_gt_store(q)
    r = tmp_path / "corrupt.npz"
    r.write_bytes(p.read_bytes()[:200])
    with pytest.raises(ValueError, match="corrupt GT store"):
        read_gt_store(r)


def test_npy_members_read_back_exactly(tmp_path):
    import io
    import zipfile

    from guide_bench.core.fileio import read_npy_member as _npy_member
    from guide_bench.core.fileio import zip_add_array, zip_add_bytes
    from guide_bench.formats.gt_store import _read_members

    rng = np.random.default_rng(0)
    arrays = {"f": np.asfortranarray(rng.random((5, 7))), "u": np.array(["a", "bcd", ""]),
              "e": np.zeros((0, 3), np.int64), "big": rng.integers(0, 9, 3_000_000).astype(np.uint8)}
    path = tmp_path / "m.zip"
    with zipfile.ZipFile(path, "w") as zf:
        for k, a in arrays.items():
            if a.flags.f_contiguous and a.ndim > 1:  # the writer writes C order; numpy may write F
                buf = io.BytesIO()
                np.save(buf, a)
                zip_add_bytes(zf, f"{k}.npy", buf.getvalue())
            else:
                zip_add_array(zf, f"{k}.npy", a)
        buf = io.BytesIO()
        np.save(buf, np.arange(10))
        zip_add_bytes(zf, "cut.npy", buf.getvalue()[:-64])  # 16 of the 80 data bytes
    with zipfile.ZipFile(path) as zf:
        got = _read_members(zf, list(arrays))
        for k, a in arrays.items():
            assert got[k].dtype == a.dtype and got[k].shape == a.shape and np.array_equal(got[k], a)
        assert got["f"].flags.f_contiguous and got["big"].flags.writeable
        with pytest.raises(EOFError, match="16 of 80 bytes"):
            _npy_member(zf, "cut.npy", chunk=7)


def test_npy_members_read_on_many_threads_at_once(tmp_path):
    # CPython 3.11's ast (numpy's header parser) can fail when two threads parse at once; the race
    # is rare (not reproduced on demand): this checks the results on 8 threads, the lock prevents it
    import zipfile
    from concurrent.futures import ThreadPoolExecutor

    from guide_bench.core.fileio import read_npy_member, zip_add_array

    path = tmp_path / "many.npz"
    with zipfile.ZipFile(path, "w") as zf:
        for k in range(64):
            zip_add_array(zf, f"a{k}.npy", np.full((k + 1, 3), k, np.int16))
    with zipfile.ZipFile(path) as zf, ThreadPoolExecutor(8) as pool:
        for _ in range(5):
            got = list(pool.map(lambda k: read_npy_member(zf, f"a{k}.npy"), range(64)))
            assert all(g.shape == (k + 1, 3) and (g == k).all() for k, g in enumerate(got))
