"""Prediction files: writer round trip, accepted voxel forms, validation errors, the GUIDE dump."""

import pickle

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from guide_bench.formats.predictions import (
    PredictionWriter,
    file_meta,
    read_predictions,
)

P = load_protocol()
V = 200 * 200 * 16


def _write(tmp_path, results, meta=None, name="p.pkl"):
    path = tmp_path / name
    path.write_bytes(pickle.dumps({"meta": meta or file_meta(P), "results": results}, protocol=4))
    return path


def _entry(**kw):
    e = {"labels": np.array([0, 5]), "scores": np.array([0.9, 0.4]),
         "voxels": [np.array([3, 1, 2, 2]), np.array([], np.int64)]}
    e.update(kw)
    return e


def test_writer_round_trip_and_atomic(tmp_path):
    path = tmp_path / "out" / "preds.pkl"
    with PredictionWriter(path, P) as w:
        w.add("s0", [0, 5], [0.9, 0.4], [[3, 1, 2, 2], []])
        w.add("s1", [], [], [])
    preds = read_predictions(path, P)
    assert preds.tokens == ["s0", "s1"]
    s0 = preds.get("s0")
    assert s0.labels.tolist() == [0, 5] and s0.vox_offsets.tolist() == [0, 3, 3]
    assert s0.vox_index.tolist() == [1, 2, 3]  # sorted, duplicates removed (a set)
    assert len(preds.get("s1")) == 0 and preds.get("nope") is None
    with pytest.raises(RuntimeError), PredictionWriter(tmp_path / "never.pkl", P) as w:
        w.add("s0", [0], [0.5], [[1]])
        raise RuntimeError("model crashed")
    assert not (tmp_path / "never.pkl").exists()
    with pytest.raises(ValueError, match="protocol must be a loaded Protocol, got 'guide-occ-v1'"):
        PredictionWriter(tmp_path / "named.pkl", "guide-occ-v1")  # the caller loads it: no default here


def test_index_triplets_and_instance_grid_equal_linear(tmp_path):
    lin = np.array([5, 17, 639999])
    xyz = np.stack(np.unravel_index(lin, (200, 200, 16)), axis=1)
    grid = np.full((200, 200, 16), -1, np.int16)
    grid.reshape(-1)[lin[:2]] = 0
    grid.reshape(-1)[lin[2]] = 1
    path = _write(tmp_path, {
        "a": {"labels": [0, 1], "scores": [0.5, 0.5], "voxels": [lin[:2], lin[2:]]},
        "b": {"labels": [0, 1], "scores": [0.5, 0.5], "voxels": [xyz[:2], xyz[2:]]},
        "c": {"labels": [0, 1], "scores": [0.5, 0.5], "instance_grid": grid},
        "d": {"labels": [0, 1], "scores": [0.5, 0.5], "voxel_index": lin[[1, 0, 2]],
              "voxel_offsets": [0, 2, 3]},
    })
    preds = read_predictions(path, P)
    for t in "abcd":
        assert preds.get(t).vox_index.tolist() == lin.tolist(), t
        assert preds.get(t).vox_offsets.tolist() == [0, 2, 3], t


@pytest.mark.parametrize("entry, message", [
    (_entry(labels=np.array([0, 10])), "sample s0: field labels has 10, outside the 10 detection classes"),
    (_entry(labels=np.array([0.0, 1.0])), "sample s0: field labels must be a 1-d integer array"),
    (_entry(scores=np.array([0.9, np.nan])), "sample s0: field scores has NaN or infinite values"),
    (_entry(scores=np.array([0.9, np.inf])), "sample s0: field scores has NaN or infinite values"),
    (_entry(scores=np.array([0.9])), r"sample s0: fields labels \(2\) and scores \(1\) differ in length"),
    (_entry(voxels=[np.array([1])]), "sample s0: field voxels has 1 entries but labels has 2"),
    (_entry(voxels=[np.array([1]), np.array([V])]),
     r"sample s0: field voxels\[1\] has voxel indices outside"),
    (_entry(voxels=[np.array([-1]), np.array([2])]),
     r"sample s0: field voxels\[0\] has voxel indices outside"),
    (_entry(voxels=[np.array([[0, 0, 16]]), np.zeros((0, 3), int)]),
     r"field voxels\[0\] has voxel indices outside"),
    (_entry(voxels=[np.array([1.5]), np.array([2])]),
     "sample s0: field voxels must hold integer voxel indices"),
    (_entry(voxels=[np.array([1]), np.array([[0, 0, 1]])]), "mixes linear indices and"),
    (_entry(voxels=None, voxel_index=np.array([1, 2]), voxel_offsets=np.array([0, 1])),
     r"sample s0: field voxel_offsets must be 3 non-decreasing offsets from 0 to len\(voxel_index\) = 2"),
    (_entry(voxels=None, voxel_index=np.array([1, V]), voxel_offsets=np.array([0, 1, 2])),
     r"sample s0: field voxel_index \(instance 1\) has voxel indices outside"),
    (_entry(voxels=None, voxel_index=np.array([1, 2])), "field voxel_index needs voxel_offsets"),
    (_entry(voxel_offsets=np.array([0, 1, 2])), "field voxel_offsets goes with voxel_index only"),
    (_entry(extra=1), r"sample s0: unknown field\(s\) \['extra'\]"),
    (_entry(voxels=None), "sample s0: give exactly one of"),
    ({"labels": [0], "scores": [1.0], "gaussians": {"means": np.zeros((1, 4, 3))}},
     "sample s0: this prediction carries Gaussians; pass --splat"),
    (_entry(instance_grid=np.zeros((200, 200, 8), int), voxels=None),
     r"sample s0: field instance_grid must be an integer array of shape \(200, 200, 16\)"),
])
def test_validation_errors_name_sample_and_field(tmp_path, entry, message):
    preds = read_predictions(_write(tmp_path, {"s0": entry}), P)
    with pytest.raises(ValueError, match=message):
        preds.get("s0")


def test_instance_grid_index_beyond_labels(tmp_path):
    grid = np.full((200, 200, 16), -1)
    grid[0, 0, 0] = 2
    entry = {"labels": [0, 1], "scores": [1.0, 1.0], "instance_grid": grid}
    preds = read_predictions(_write(tmp_path, {"s0": entry}), P)
    with pytest.raises(ValueError, match="instance_grid has instance index 2 but only 2 labels"):
        preds.get("s0")


@pytest.mark.parametrize("change, message", [
    ({"format": "other"}, "meta.format is 'other'"),
    ({"version": 2}, "meta.version is 2"),
    ({"class_names": ["car"]}, "meta.class_names"),
    ({"grid": {**file_meta(P)["grid"], "voxel_size": 0.2}}, "meta.grid.voxel_size is 0.2"),
])
def test_wrong_meta(tmp_path, change, message):
    with pytest.raises(ValueError, match=message):
        read_predictions(_write(tmp_path, {}, meta={**file_meta(P), **change}), P)


def test_coverage_unknown_and_missing(tmp_path):
    preds = read_predictions(_write(tmp_path, {"s0": _entry(), "zz": _entry()}), P)
    with pytest.raises(ValueError, match="1 sample token.* not in the GT split, e.g. 'zz'"):
        preds.check_coverage(["s0", "s1"])
    preds = read_predictions(_write(tmp_path, {"s0": _entry()}), P)
    with pytest.raises(ValueError, match="1 sample.* have no predictions, e.g. 's1'.*--allow-missing"):
        preds.check_coverage(["s0", "s1"])
    assert preds.check_coverage(["s0", "s1"], allow_missing=True) == 1


def test_gaussians_materialized_by_a_pluggable_voxelizer(tmp_path):
    g = {"means": np.zeros((1, 2, 3)), "scales": np.ones((1, 2, 3)),
         "rotations": np.tile([1.0, 0, 0, 0], (1, 2, 1))}
    preds = read_predictions(_write(tmp_path, {"s0": {"labels": [3], "scores": [0.7], "gaussians": g}}), P)
    assert preds.has_gaussians

    def voxelizer(gaussians, labels):
        assert gaussians["means"].shape == (1, 2, 3) and labels.tolist() == [3]
        return [np.array([9, 4])]

    assert preds.materialize(voxelizer).get("s0").vox_index.tolist() == [4, 9]


def test_detections_validated_and_passed_through(tmp_path):
    det = {"boxes": np.zeros((2, 9)), "labels": np.array([0, 1]), "scores": np.array([0.5, 0.2]),
           "track_ids": np.array([3, 4])}
    path = _write(tmp_path, {"s0": _entry(detections=det),
                             "s1": _entry(detections={**det, "boxes": np.zeros((2, 7))})})
    preds = read_predictions(path, P)
    assert preds.detections("s0")["track_ids"].tolist() == [3, 4]
    with pytest.raises(ValueError, match=r"sample s1: field detections.boxes must be \(D, 9\)"):
        preds.detections("s1")


def test_not_a_prediction_file(tmp_path):
    p = tmp_path / "x.pkl"
    p.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(ValueError, match="not a guide-bench prediction file"):
        read_predictions(p, P)
    p.write_bytes(pickle.dumps([{"img_bbox": {}}]))
    with pytest.raises(ValueError, match="pass --infos"):
        read_predictions(p, P)


def test_released_guide_dump_with_torch_tensors_and_infos(tmp_path):
    from tests.torch_pickle_helpers import FakeTensor, dumps_with_fake_torch

    occ = [np.array([[0, 0, 1], [0, 0, 2]]), np.zeros((0, 3), np.int64)]

    def make(m):
        return [{"img_bbox": {"boxes_3d": FakeTensor(np.ones((2, 10), np.float32), m),
                              "scores_3d": FakeTensor(np.array([0.5, 0.3], np.float32), m),
                              "labels_3d": FakeTensor(np.array([0, 9]), m),
                              "cls_scores": FakeTensor(np.array([0.6, 0.4], np.float32), m),
                              "instance_ids": FakeTensor(np.array([11, 12]), m),
                              "occ_gt_labels": np.array([0]), "occ_gt_occ": [np.zeros((1, 3), int)],
                              "occ_pred_scores": np.array([0.5, 0.3], np.float32),
                              "occ_pred_category": np.array([0, 9]), "occ_pred_occ": occ}}
                for _ in range(2)]

    dump = tmp_path / "results.pkl"
    dump.write_bytes(dumps_with_fake_torch(make))
    infos = tmp_path / "infos.pkl"
    infos.write_bytes(pickle.dumps({"infos": [{"token": "late", "timestamp": 2},
                                              {"token": "early", "timestamp": 1}],
                                    "metadata": {"version": "v1.0-trainval"}}))
    with pytest.raises(ValueError, match="pass --infos"):
        read_predictions(dump, P)
    preds = read_predictions(dump, P, infos=infos)
    assert preds.tokens == ["early", "late"]  # the dump follows the infos' timestamp order
    s = preds.get("early")
    assert s.vox_index.tolist() == [1, 2] and s.vox_offsets.tolist() == [0, 2, 2]
    assert s.scores.tolist() == [0.5, pytest.approx(0.3)]
    det = preds.detections("late")
    assert det["boxes"].shape == (2, 9) and det["track_ids"].tolist() == [11, 12]
    short = tmp_path / "short.pkl"
    short.write_bytes(pickle.dumps({"infos": [{"token": "a", "timestamp": 1}]}))
    with pytest.raises(ValueError, match="2 results but the infos list 1 samples"):
        read_predictions(dump, P, infos=short)


def test_a_sample_with_too_many_instances_is_refused_before_its_voxels_are_read():
    from guide_bench.core.errors import UserError
    from guide_bench.core.protocol import load_protocol
    from guide_bench.formats.predictions import MAX_INSTANCES_PER_SAMPLE, sample_from_entry

    n = MAX_INSTANCES_PER_SAMPLE + 1
    entry = {"labels": np.zeros(n, np.int64), "scores": np.ones(n), "voxels": None,
             "voxel_index": np.zeros(0, np.int64), "voxel_offsets": np.zeros(n + 1, np.int64)}
    with pytest.raises(UserError, match=f"field labels has {n} instances; guide-bench scores at most"):
        sample_from_entry(entry, load_protocol(), "p.pkl: sample t")
    ok = {k: (v[:-1] if k in ("labels", "scores") else v[:-1] if k == "voxel_offsets" else v)
          for k, v in entry.items()}
    assert len(sample_from_entry(ok, load_protocol(), "p.pkl: sample t")) == MAX_INSTANCES_PER_SAMPLE
