"""The shipped checkpoint and predict's --voxels-from boxes."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from guide_bench.core.geometry import box_voxels  # noqa: E402
from guide_bench.core.protocol import load_protocol  # noqa: E402
from guide_bench.model import checkpoint as ckpt  # noqa: E402
from guide_bench.model.postprocess import to_prediction  # noqa: E402
from guide_bench.model.weights import SHIPPED_CONFIG, default_checkpoint  # noqa: E402

PROTO = load_protocol()


def decoded():
    boxes = np.array([[5.0, 2.0, 0.5, 4.2, 1.9, 1.6, 0.3, 1.0, 0.0, 0.0],
                      [-12.0, 7.0, 0.4, 0.7, 0.7, 1.8, 0.0, 0.0, 0.0, 0.0],
                      [60.0, 0.0, 0.5, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0, 0.0]])  # outside the range
    k = 4
    means = np.repeat(boxes[:, None, :3], k, axis=1) + np.linspace(-0.5, 0.5, k)[None, :, None]
    return {"boxes": boxes, "labels": np.array([0, 8, 0]), "scores": np.array([0.9, 0.5, 0.9]),
            "cls_scores": np.array([0.9, 0.6, 0.9]), "track_ids": np.array([1, 2, 3]),
            "gs_means": means, "gs_scales": np.full((3, k, 3), 0.5),
            "gs_quats": np.tile([1.0, 0, 0, 0], (3, k, 1))}


def test_voxels_from_boxes_are_the_boxes_voxels_and_detections_are_unchanged():
    names = PROTO.detection_classes
    g = to_prediction(decoded(), PROTO, names)
    b = to_prediction(decoded(), PROTO, names, voxels_from="boxes")
    assert len(b["voxels"]) == len(g["voxels"]) == 2  # the third is outside the occupancy range
    want = box_voxels(decoded()["boxes"][:2, :7], PROTO.grid)
    for got, w in zip(b["voxels"], want):
        assert np.array_equal(got, w) and len(w) > 0
    assert not np.array_equal(b["voxels"][0], g["voxels"][0])
    for key in ("boxes", "labels", "scores"):
        assert np.array_equal(b["detections"][key], g["detections"][key])
    with pytest.raises(ValueError, match="voxels_from"):
        to_prediction(decoded(), PROTO, names, voxels_from="voxels")


def test_shipped_checkpoint_is_small_and_loads_strictly_with_its_config():
    from guide_bench.model.guide import GUIDE

    path = default_checkpoint()
    assert path is not None and path.stat().st_size <= 15_000_000
    cfg = ckpt.config_of_checkpoint(path)
    assert cfg.name == SHIPPED_CONFIG and list(cfg.class_names) == list(PROTO.detection_classes)
    model = GUIDE(cfg)
    fresh = {k: v.clone() for k, v in model.state_dict().items()}
    meta = ckpt.load_weights(model, path)
    assert meta.get("dtype") == "float16" and "training" in meta
    key = "head.det_head.instance_bank.anchor"
    assert (model.state_dict()[key] - fresh[key]).abs().max() > 0.1  # trained (k-means + steps), not random


def test_shipped_checkpoint_was_trained_single_frame_so_predict_runs_it_without_the_bank():
    from guide_bench.model import runner

    path = default_checkpoint()
    _, meta = ckpt.read_state_dict(path)
    assert '"clip_len": 1' in meta["training"]
    assert ckpt.temporal_of_checkpoint(path) is False
    assert runner.resolve_temporal("auto", path) is False
