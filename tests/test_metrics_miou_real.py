"""Foreground mIoU on the real Occ3D frame against a direct dense confusion-matrix computation."""

import numpy as np
import pytest

from guide_bench.core.protocol import load_protocol
from guide_bench.formats.occ3d import read_occ3d_labels
from metrics import evaluate_occupancy
from tests.metrics_helpers import SHAPE, make_store, to_sample_predictions

P = load_protocol()
FRAME = "tests/data/occ3d_real_frame/labels.npz"


def _confusion_miou(sem, cam, preds):
    """Dense: paint instances in rising score order, then a (K+1)x(K+1) confusion matrix on mask_camera."""
    names = list(P.miou.classes)
    K = len(names)
    occ3d_to_k = np.full(256, K)
    for k, c in enumerate(names):
        occ3d_to_k[P.occ3d_index(c)] = k
    pred_k = np.full(sem.size, K)
    for i in sorted(range(len(preds)), key=lambda i: (preds[i][1], i)):  # ties: later instance last
        label, _, vox = preds[i]
        pred_k[np.asarray(vox)] = names.index(P.detection_classes[label])
    gt_k = occ3d_to_k[sem.reshape(-1)]
    m = cam.reshape(-1).astype(bool)
    cm = np.bincount(gt_k[m] * (K + 1) + pred_k[m], minlength=(K + 1) ** 2).reshape(K + 1, K + 1)
    out = {}
    for k, c in enumerate(names):
        denom = cm[k, :].sum() + cm[:, k].sum() - cm[k, k]
        out[c] = cm[k, k] / denom if denom else float("nan")
    return out


def test_miou_on_real_occ3d_frame_equals_confusion_matrix():
    lab = read_occ3d_labels(FRAME, P)
    sem, cam = lab.semantics, lab.mask_camera.astype(bool)
    flat = sem.reshape(-1)
    car, bus, barrier = (np.flatnonzero(flat == P.occ3d_index(c)) for c in ("car", "bus", "barrier"))
    rng = np.random.default_rng(0)
    xs, ys, zs = np.meshgrid(np.arange(90, 110), np.arange(90, 110), np.arange(0, 8), indexing="ij")
    box = ((xs * SHAPE[1] + ys) * SHAPE[2] + zs).ravel()
    preds = [
        (0, 0.8, car[: len(car) // 2]),  # half the cars, right class
        # the cars shifted by one in x, as a truck
        (1, 0.6, np.unique(np.clip(car + SHAPE[1] * SHAPE[2], 0, flat.size - 1))),
        (3, 0.6, bus[rng.random(len(bus)) < 0.7]),  # most of the bus; ties with the truck above
        (5, 0.7, np.concatenate([barrier, rng.integers(0, flat.size, 500)])),  # barrier + clutter
        (8, 0.9, box),  # a pedestrian box over everything it covers
    ]
    preds = [(lbl, s, np.unique(v)) for lbl, s, v in preds]
    fg = np.flatnonzero((flat >= 1) & (flat <= 10))
    store = make_store([{"gts": [], "cam": cam.reshape(-1), "fg": (fg, flat[fg])}])
    res = evaluate_occupancy(store, to_sample_predictions({"tok0000": preds}), P)
    want = _confusion_miou(sem, cam, preds)
    for c in P.miou.classes:
        if np.isnan(want[c]):
            assert np.isnan(res.miou_per_class[c]), c
        else:
            assert res.miou_per_class[c] == pytest.approx(want[c], abs=1e-12), c
    assert 0 < res.miou_per_class["car"] < 1 and 0 < res.miou_per_class["barrier"] < 1
    vals = [v for v in want.values() if not np.isnan(v)]
    assert res.miou["mIoU_10"] == pytest.approx(sum(vals) / len(vals), abs=1e-12)
