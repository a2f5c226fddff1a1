"""Inputs of score --ray: guide-bench instances painted by descending score, SparseOcc folders,
GT trees (refused when built in the guide convention), with messages naming file and sample."""

import json

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from guide_bench.formats.predictions import SamplePrediction
from metrics.ray_eval import GTSource, PaintedPredictions, SparseOccPredictions, ray_config

P = load_protocol()
CFG = ray_config(P)
SHAPE = CFG.shape


def pred(labels, scores, voxels):
    off = np.cumsum([0] + [len(v) for v in voxels])
    return SamplePrediction(np.array(labels, np.int64), np.array(scores, float), off.astype(np.int64),
                            np.concatenate([np.asarray(v, np.int64) for v in voxels]))


def test_painting_by_descending_score_later_first_on_ties():
    car, truck, ped = (P.detection_classes.index(c) for c in ("car", "truck", "pedestrian"))
    # instance 0 car 0.5 on voxels 10, 11; 1 truck 0.9 on 11, 12; 2 pedestrian 0.9 on 12, 13
    p = pred([car, truck, ped], [0.5, 0.9, 0.9], [[10, 11], [11, 12], [12, 13]])
    sem, inst = PaintedPredictions(P, CFG, predictions={"t": p}).get("t")
    sem, inst = sem.reshape(-1), inst.reshape(-1)
    occ = {c: P.occ3d_index(c) for c in ("car", "truck", "pedestrian", "free")}
    # ranks: pedestrian (0.9, later) 0, truck 1, car 2; ids = rank + 1
    assert list(sem[10:14]) == [occ["car"], occ["truck"], occ["pedestrian"], occ["pedestrian"]]
    assert list(inst[10:14]) == [3, 2, 1, 1]
    assert sem[9] == occ["free"] and inst[9] == 0 and (sem != occ["free"]).sum() == 4
    sem, inst = PaintedPredictions(P, CFG, predictions={}).get("missing")  # no prediction: all free
    assert (sem == occ["free"]).all() and not inst.any()


def test_sparseocc_folder(tmp_path):
    sem = np.full(SHAPE, 17, np.uint8)
    sem[1, 2, 3] = 4
    np.savez_compressed(tmp_path / "a.npz", pred=sem)
    np.savez_compressed(tmp_path / "b.npz", pred=sem, pano_inst=np.ones(SHAPE, np.int16))
    np.savez_compressed(tmp_path / "c.npz", semantics=sem)
    np.savez_compressed(tmp_path / "d.npz", pred=sem[:100])
    src = SparseOccPredictions(tmp_path, CFG)
    s, i = src.get("a")
    assert s[1, 2, 3] == 4 and i is None
    assert src.get("b")[1].dtype == np.int16
    with pytest.raises(ValueError, match=r"c\.npz \(sample c\): no field pred"):
        src.get("c")
    with pytest.raises(ValueError, match=r"d\.npz \(sample d\): field pred is uint8\(100, 200, 16\)"):
        src.get("d")
    with pytest.raises(FileNotFoundError, match="sample e"):
        src.get("e")


def test_gt_tree(tmp_path):
    sem = np.full(SHAPE, 17, np.uint8)
    (tmp_path / "occ" / "sc" / "tok").mkdir(parents=True)
    np.savez_compressed(tmp_path / "occ" / "sc" / "tok" / "labels.npz", semantics=sem)
    s, i = GTSource(tmp_path / "occ", CFG).get("sc", "tok")
    assert i is None and (s == 17).all()
    (tmp_path / "g").mkdir()
    (tmp_path / "g" / "build_gt.json").write_text(json.dumps({"convention": "guide"}))
    with pytest.raises(ValueError, match="guide convention"):
        GTSource(tmp_path / "g", CFG)
    (tmp_path / "so" / "sc" / "tok").mkdir(parents=True)
    (tmp_path / "so" / "build_gt.json").write_text(json.dumps({"convention": "sparseocc"}))
    bad = sem.copy()
    bad[0, 0, 0] = 40
    np.savez_compressed(tmp_path / "so" / "sc" / "tok" / "labels.npz", semantics=bad,
                        instances=np.zeros(SHAPE, np.uint8))
    with pytest.raises(ValueError, match=r"labels\.npz \(sample tok\): semantics above 17"):
        GTSource(tmp_path / "so", CFG).get("sc", "tok")
