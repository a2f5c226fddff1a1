"""Pins the semantic prediction readers (guide_bench.formats.semantic_preds) and the Occ3D gts tree
reader: every layout is read to the same grids, every bad input is one ValueError naming the file,
the sample and the field."""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from guide_bench.formats.occ3d import Occ3DTree
from guide_bench.formats.semantic_preds import open_semantic_predictions

SHAPE = (4, 3, 2)
TOK = ["a" * 32, "b" * 32, "c" * 32]


def sem(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 18, SHAPE).astype(np.uint8)


def open_(d, **kw):
    return open_semantic_predictions(d, SHAPE, **kw)


def test_token_npz_with_each_key_and_instances(tmp_path):
    np.savez(tmp_path / f"{TOK[0]}.npz", pred=sem(0), pano_inst=np.arange(24, dtype=np.int32).reshape(SHAPE))
    np.savez_compressed(tmp_path / f"{TOK[1]}.npz", sem(1))  # the kit's submission: arr_0
    np.savez(tmp_path / f"{TOK[2]}.npz", semantics=sem(2).reshape(-1))  # flat, as SparseOcc reshapes
    p = open_(tmp_path)
    assert p.layout == "token_npz" and p.tokens == sorted(TOK)
    s0, i0 = p.get(TOK[0])
    assert np.array_equal(s0, sem(0)) and s0.dtype == np.uint8
    assert i0.dtype == np.int64 and np.array_equal(i0, np.arange(24).reshape(SHAPE))
    for k in (1, 2):
        s, i = p.get(TOK[k])
        assert np.array_equal(s, sem(k)) and i is None
    assert p.get("d" * 32) is None and TOK[0] in p and len(p) == 3


def test_255_allowed_and_pano_sem_fallback(tmp_path):
    g = sem(3)
    g[0, 0, 0] = 255
    np.savez(tmp_path / f"{TOK[0]}.npz", pano_sem=g, instances=np.zeros(SHAPE, np.uint8))
    s, i = open_(tmp_path).get(TOK[0])
    assert s[0, 0, 0] == 255 and np.array_equal(s, g) and i.sum() == 0


def test_fbocc_names_and_occ3d_tree(tmp_path):
    fb = tmp_path / "fb"
    fb.mkdir()
    np.savez(fb / f"scene-0003_{TOK[0]}.npz", pred=sem(0))
    np.savez(fb / f"scene-0012_{TOK[1]}.npz", pred=sem(1))
    p = open_(fb)
    assert p.layout == "fbocc_npz" and p.tokens == TOK[:2] and np.array_equal(p.get(TOK[1])[0], sem(1))
    tree = tmp_path / "tree"
    for k, scene in enumerate(["scene-0003", "scene-0003", "scene-0012"]):
        (tree / scene / TOK[k]).mkdir(parents=True)
        np.savez(tree / scene / TOK[k] / "labels.npz", semantics=sem(k), mask_camera=np.ones(SHAPE, np.uint8))
    t = open_(tree)
    assert t.layout == "occ3d_tree" and t.tokens == TOK
    assert np.array_equal(t.get(TOK[2])[0], sem(2))


def test_sparse_npy_index_and_label_rows(tmp_path):
    rows = np.array([[0, 0, 0, 4], [3, 2, 1, 11], [1, 2, 0, 255]])
    np.save(tmp_path / f"{TOK[0]}.npy", rows)
    np.save(tmp_path / f"{TOK[1]}.npy", rows.astype(np.float32))  # SurroundOcc writes floats
    p = open_(tmp_path)
    assert p.layout == "sparse_npy"
    want = np.full(SHAPE, 17, np.uint8)  # unlisted voxels are free
    want[0, 0, 0], want[3, 2, 1], want[1, 2, 0] = 4, 11, 255
    for t in TOK[:2]:
        s, i = p.get(t)
        assert np.array_equal(s, want) and i is None


def test_pred_key_chooses_and_ambiguity_is_refused(tmp_path):
    np.savez(tmp_path / f"{TOK[0]}.npz", pred=sem(0), semantics=sem(1))
    with pytest.raises(ValueError, match=r"a.npz \(sample a{32}\): fields \['pred', 'semantics'\] could"):
        open_(tmp_path).get(TOK[0])
    assert np.array_equal(open_(tmp_path, pred_key="semantics").get(TOK[0])[0], sem(1))
    with pytest.raises(ValueError, match=r"no field 'occ' \(has \['pred', 'semantics'\]\)"):
        open_(tmp_path, pred_key="occ").get(TOK[0])


@pytest.mark.parametrize("arr,msg", [
    (np.zeros((4, 3, 3), np.uint8), r"field pred is uint8\(4, 3, 3\), expected an integer grid \(4, 3, 2\)"),
    (np.zeros(SHAPE, np.float32), r"field pred is float32\(4, 3, 2\)"),
    (np.zeros(SHAPE, bool), r"field pred is bool"),
    (np.full(SHAPE, 18, np.uint8), r"field pred has label 18, expected 0..17 or 255"),
    (np.full(SHAPE, -1, np.int8), r"field pred has label -1"),
])
def test_bad_grids_are_refused_naming_file_sample_field(tmp_path, arr, msg):
    np.savez(tmp_path / f"{TOK[0]}.npz", pred=arr)
    with pytest.raises(ValueError, match=rf"{TOK[0]}.npz \(sample {TOK[0]}\): {msg}"):
        open_(tmp_path).get(TOK[0])


def test_corrupt_and_fieldless_files(tmp_path):
    (tmp_path / f"{TOK[0]}.npz").write_bytes(b"not a zip")
    np.savez(tmp_path / f"{TOK[1]}.npz", logits=sem(0))
    np.savez(tmp_path / f"{TOK[2]}.npz", pred=np.array([{"a": 1}], dtype=object))
    p = open_(tmp_path)
    with pytest.raises(ValueError, match=rf"{TOK[0]}.npz \(sample {TOK[0]}\): not a readable .npz"):
        p.get(TOK[0])
    no_field = r"no semantic field \['pred', 'arr_0', 'semantics'\] \(has \['logits'\]\)"
    with pytest.raises(ValueError, match=no_field):
        p.get(TOK[1])
    with pytest.raises(ValueError, match=r"field pred: .*object arrays are not allowed"):
        p.get(TOK[2])


@pytest.mark.parametrize("rows,msg", [
    (np.zeros((3, 3)), r"sparse prediction is float64\(3, 3\), expected \[N, 4\]"),
    (np.array([[0, 0, 0, 4], [4, 0, 0, 4]]), r"sparse row 1 index \[4, 0, 0\] is outside the grid"),
    (np.array([[0, 0, 0, 4], [0, 0, 0, 5]]), r"sparse prediction lists voxel \[0, 0, 0\] twice"),
    (np.array([[0, 0, 0.5, 4]]), r"sparse prediction has non-integer values"),
    (np.array([[0, 0, 0, 20]]), r"the label column has label 20, expected 0..17 or 255"),
])
def test_bad_sparse_rows(tmp_path, rows, msg):
    np.save(tmp_path / f"{TOK[0]}.npy", rows)
    with pytest.raises(ValueError, match=rf"{TOK[0]}.npy \(sample {TOK[0]}\): {msg}"):
        open_(tmp_path).get(TOK[0])


def test_directory_refusals(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        open_(tmp_path / "nope")
    (tmp_path / "f.npz").write_bytes(b"")
    with pytest.raises(ValueError, match="expected a directory"):
        open_(tmp_path / "f.npz")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no prediction files"):
        open_(empty)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    np.savez(mixed / f"{TOK[0]}.npz", pred=sem(0))
    np.save(mixed / f"{TOK[1]}.npy", np.zeros((0, 4)))
    with pytest.raises(ValueError, match=r"mixes prediction layouts \['token_npz', 'sparse_npy'\]"):
        open_(mixed)
    twice = tmp_path / "twice"
    twice.mkdir()
    np.savez(twice / f"scene-0001_{TOK[0]}.npz", pred=sem(0))
    np.savez(twice / f"scene-0002_{TOK[0]}.npz", pred=sem(0))
    with pytest.raises(ValueError, match=f"sample {TOK[0]} has two files"):
        open_(twice)


def test_match_tokens(tmp_path):
    np.savez(tmp_path / f"{TOK[0]}.npz", pred=sem(0))
    np.savez(tmp_path / f"{TOK[1]}.npz", pred=sem(1))
    p = open_(tmp_path)
    assert p.match_tokens(TOK[:2]) == []
    with pytest.raises(ValueError, match=rf"{TOK[1]}.npz: sample {TOK[1]} is not in the GT"):
        p.match_tokens(TOK[:1])
    with pytest.raises(ValueError, match=r"no prediction for 1 GT samples, e.g. c{32} \(--gt GT_STORE"):
        p.match_tokens(TOK)
    assert p.match_tokens(TOK, allow_missing=True) == [TOK[2]]


def test_reads_from_several_threads_equal_serial_reads(tmp_path):
    tokens = [f"{k:032x}" for k in range(24)]
    for k, t in enumerate(tokens):
        np.savez_compressed(tmp_path / f"{t}.npz", pred=sem(k), pano_inst=sem(k + 100).astype(np.int16))
    p = open_(tmp_path)
    serial = [p.get(t) for t in tokens]
    with ThreadPoolExecutor(4) as pool:
        threaded = list(pool.map(p.get, tokens))
    for (a, b), (c, d) in zip(serial, threaded):
        assert np.array_equal(a, c) and np.array_equal(b, d)


def test_occ3d_tree_reader(tmp_path):
    shape = (200, 200, 16)
    z = np.zeros(shape, np.uint8)
    for scene, tok in (("scene-0002", TOK[1]), ("scene-0001", TOK[0]), ("scene-0002", TOK[2])):
        (tmp_path / scene / tok).mkdir(parents=True)
        np.savez(tmp_path / scene / tok / "labels.npz", semantics=z + 17, mask_lidar=z, mask_camera=z + 1)
    (tmp_path / "scene-0001" / "no_labels_here").mkdir()
    tree = Occ3DTree(tmp_path, load_protocol())
    assert tree.samples == [("scene-0001", TOK[0]), ("scene-0002", TOK[1]), ("scene-0002", TOK[2])]
    assert tree.scene_of(TOK[2]) == "scene-0002" and tree.scene_of("x") is None and len(tree) == 3
    lab = tree.get("scene-0002", TOK[1])
    assert lab.semantics.max() == 17 and lab.mask_camera.min() == 1
    (tmp_path / "scene-0003" / TOK[0]).mkdir(parents=True)
    np.savez(tmp_path / "scene-0003" / TOK[0] / "labels.npz", semantics=z)
    with pytest.raises(ValueError, match=f"sample {TOK[0]} is in scenes scene-0001 and scene-0003"):
        Occ3DTree(tmp_path, load_protocol())
    with pytest.raises(FileNotFoundError, match="does not exist"):
        Occ3DTree(tmp_path / "nope", load_protocol())
