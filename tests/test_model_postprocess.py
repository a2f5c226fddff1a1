"""Post-processing on hand-built model outputs: top-k, score, filters, prediction fields."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from guide_bench.core.protocol import load_protocol  # noqa: E402
from guide_bench.model import postprocess as pp  # noqa: E402
from guide_bench.model.config import load_config  # noqa: E402

CFG = load_config("tiny")


def _logit(p):
    return math.log(p / (1 - p))


def _out(n=5, k=2):
    cls = torch.full((1, n, 10), -20.0)
    box = torch.zeros(1, n, 11)
    quality = torch.zeros(1, n, 2)
    probs = [0.9, 0.6, 0.8, 0.3, 0.95]
    labels = [0, 8, 1, 3, 9]
    cent = [0.1, 0.9, 0.5, 0.9, 0.4]
    for i in range(n):
        cls[0, i, labels[i]] = _logit(probs[i])
        quality[0, i, 0] = _logit(cent[i])
        box[0, i, :3] = torch.tensor([5.0 * i, -2.0, 0.5])
        box[0, i, 3:6] = torch.log(torch.tensor([4.0, 2.0, 1.5]))
        box[0, i, 6], box[0, i, 7] = math.sin(0.4), math.cos(0.4)
        box[0, i, 8:] = torch.tensor([1.0, 2.0, 0.0])
    box[0, 4, 0] = 45.0                                  # on the range border: no voxels
    gs_mean = box[:, :, None, :3] + torch.randn(1, n, k, 3) * 0.3
    gs_scale = torch.full((1, n, k, 3), 0.6)
    gs_quat = torch.tensor([1.0, 0, 0, 0]).expand(1, n, k, 4)
    layer = {"cls": cls, "box": box, "quality": quality, "gs_mean": gs_mean, "gs_scale": gs_scale,
             "gs_quat": gs_quat}
    return {"layers": [layer], "track_ids": torch.arange(10, 10 + n)[None]}, probs, labels, cent


def test_decode_top_k_score_and_order():
    out, probs, labels, cent = _out()
    dec = pp.decode(out, top_k=4)[0]
    # top 4 by max sigmoid: queries 4, 0, 2, 1 (query 3, p = 0.3, dropped); then by p * centerness
    score = {i: probs[i] * cent[i] for i in (4, 0, 2, 1)}
    order = sorted(score, key=lambda i: -score[i])
    assert order == [1, 2, 4, 0]
    assert dec["scores"] == pytest.approx([score[i] for i in order], abs=1e-6)
    assert dec["cls_scores"] == pytest.approx([probs[i] for i in order], abs=1e-6)
    assert dec["labels"].tolist() == [labels[i] for i in order]
    assert dec["track_ids"].tolist() == [10 + i for i in order]
    b = dec["boxes"][0]
    assert b[:3] == pytest.approx([5.0, -2.0, 0.5]) and b[3:6] == pytest.approx([4.0, 2.0, 1.5], rel=1e-6)
    assert b[6] == pytest.approx(0.4, abs=1e-6) and b[7:] == pytest.approx([1.0, 2.0, 0.0])
    assert dec["gs_means"].shape == (4, 2, 3)


def test_occupancy_filter_is_strict():
    dec = {"scores": np.array([0.2, 0.21, 0.5, 0.5, 0.5]),
           "boxes": np.array([[0, 0, 0], [0, 0, 0], [44.99, -44.99, 7.99], [0, 0, 8.0], [0, -45.0, 0]],
                             float)}
    assert pp.occupancy_mask(dec).tolist() == [False, True, True, False, False]


def test_to_prediction_fields_and_voxels():
    out, probs, labels, cent = _out()
    P = load_protocol()
    dec = pp.decode(out, top_k=5)[0]
    kw = pp.to_prediction(dec, P, CFG.class_names, with_gaussians=True)
    keep = pp.occupancy_mask(dec)
    names = [CFG.class_names[i] for i in dec["labels"][keep]]
    assert [P.detection_classes[i] for i in kw["labels"]] == names
    assert len(kw["voxels"]) == keep.sum() and all(len(v) > 0 for v in kw["voxels"])
    det = kw["detections"]
    assert det["boxes"].shape == (5, 9) and det["track_ids"].tolist() == dec["track_ids"].tolist()
    assert kw["gaussians"]["means"].shape == (keep.sum(), 2, 3)
    # the query on x = 45 m is a detection but has no voxels
    assert 45.0 in det["boxes"][:, 0] and 45.0 not in kw["gaussians"]["boxes"][:, 0]


def test_release_quirks_emit_cls_scores_in_the_top_k_order():
    out, probs, labels, cent = _out()
    fixed, release = pp.decode(out, top_k=4)[0], pp.decode(out, top_k=4, quirks="release")[0]
    # the same boxes, labels, scores and ids; cls_scores stay in the max-sigmoid top-k order
    # (queries 4, 0, 2, 1), so cls_scores[j] is not box j's: boxes are in the order 1, 2, 4, 0
    for key in ("boxes", "labels", "scores", "track_ids", "gs_means"):
        assert np.array_equal(fixed[key], release[key])
    assert release["cls_scores"] == pytest.approx([0.95, 0.9, 0.8, 0.6], abs=1e-6)
    assert fixed["cls_scores"] == pytest.approx([0.6, 0.8, 0.95, 0.9], abs=1e-6)
    with pytest.raises(ValueError, match="quirks"):
        pp.decode(out, quirks="paper")


def _released_decoder(cls, quality, box, k):
    """The released decoder's order of operations (squeezed classes, quality present)."""
    cls_scores, cls_ids = cls.sigmoid().max(dim=-1)
    cls_scores, indices = cls_scores.topk(k, dim=1, sorted=True)
    origin = cls_scores.clone()
    cls_scores = cls_scores * quality[..., 0].gather(1, indices).sigmoid()
    cls_scores, idx = torch.sort(cls_scores, dim=1, descending=True)
    indices = indices.gather(1, idx)
    return {"scores": cls_scores[0], "labels": cls_ids[0, indices[0]], "cls_scores": origin[0],
            "boxes": pp.decode_boxes(box[0, indices[0]])}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_release_decode_equals_the_released_decoder_on_random_outputs(dtype):
    g = torch.Generator().manual_seed(3)
    n = 40
    layer = {"cls": torch.randn(1, n, 10, generator=g, dtype=dtype) * 3,
             "quality": torch.randn(1, n, 2, generator=g, dtype=dtype),
             "box": torch.randn(1, n, 11, generator=g, dtype=dtype)}
    dec = pp.decode({"layers": [layer]}, top_k=25, quirks="release")[0]
    want = _released_decoder(layer["cls"], layer["quality"], layer["box"], 25)
    for key, value in want.items():
        assert np.array_equal(dec[key], value.numpy().astype(dec[key].dtype)), key
