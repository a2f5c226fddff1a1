"""Prediction files written by ``predict``: meta.model, and raw Gaussians next to voxels."""

from __future__ import annotations

import numpy as np

from guide_bench.core.protocol import load_protocol
from guide_bench.formats.predictions import PredictionWriter, read_predictions


def _write(path, meta=None):
    g = {"means": np.zeros((1, 2, 3)), "scales": np.ones((1, 2, 3)),
         "rotations": np.tile([1.0, 0, 0, 0], (1, 2, 1)), "boxes": np.array([[0.0, 0, 0, 2, 2, 2, 0]])}
    with PredictionWriter(path, load_protocol(), meta=meta) as w:
        w.add("tok", [0], [0.9], [np.array([5, 6])], gaussians=g)


def test_meta_model_is_kept_and_labelled(tmp_path):
    _write(tmp_path / "p.pkl", {"model": {"weights": "random weights", "config": "tiny"}})
    preds = read_predictions(tmp_path / "p.pkl", load_protocol())
    assert preds.model_label == "random weights" and preds.meta["format"] == "guide-bench-preds"
    _write(tmp_path / "q.pkl")
    assert read_predictions(tmp_path / "q.pkl", load_protocol()).model_label is None


def test_voxels_are_used_unless_gaussians_are_splatted(tmp_path):
    _write(tmp_path / "p.pkl")
    preds = read_predictions(tmp_path / "p.pkl", load_protocol())
    assert not preds.has_gaussians and preds.carries_gaussians
    assert preds.get("tok").vox_index.tolist() == [5, 6]
    seen = []

    def voxelize(gaussians, labels):  # the issue-10 voxelizer signature
        seen.append(gaussians["means"].shape)
        return [np.array([7])]

    preds.materialize(voxelize)
    assert preds.has_gaussians and preds.get("tok").vox_index.tolist() == [7] and seen == [(1, 2, 3)]
