"""End to end on the tiny synthetic dataset: synth -> build-gt -> score, and the dump path.

Predicting every GT instance's own voxel set (score falling with position) must give, per
class with npos GTs of which v are visible, precision 1 up to recall v/npos and 0 beyond:
AP = #{k in 11..100 : k/100 <= v/npos} / 90. The released-dump form of the same predictions,
mapped through the synthetic infos, must give the same summary.
"""

import json
import pickle

import numpy as np
import pytest

from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.predictions import PredictionWriter

P = load_protocol()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    assert main(["synth", "--out", str(d / "data"), "--preset", "tiny", "--no-devkit"]) == 0
    assert main(["build-gt", "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--occ3d",
                 str(d / "data" / "gts"), "--out", str(d / "gt"), "--no-progress"]) == 0
    return d, read_gt_store(d / "gt" / "gt_store_val.npz")


def _gt_as_predictions(store):
    """Every visible GT instance predicted as itself (hidden ones, empty sets, left out: they'd be FPs)."""
    out = {}
    for s in range(store.n_samples):
        keep = [i for i in range(store.instances(s).start, store.instances(s).stop) if len(store.voxels(i))]
        out[str(store.sample_token[s])] = (store.inst_label[keep], 1.0 - 0.001 * np.arange(len(keep)),
                                           [store.voxels(i) for i in keep])
    return out


def test_gt_as_predictions_gives_the_visible_fraction(built, capsys):
    d, store = built
    preds = _gt_as_predictions(store)
    with PredictionWriter(d / "gt_preds.pkl", P) as w:
        for token, (labels, scores, voxels) in preds.items():
            w.add(token, labels, scores, voxels)
    assert main(["score", str(d / "gt_preds.pkl"), "--gt", str(d / "gt"), "--out", str(d / "out"),
                 "--no-progress"]) == 0
    s = json.loads((d / "out" / "metrics_summary.json").read_text())["occupancy"]
    sizes = np.diff(store.vox_offsets)
    for c, name in enumerate(P.detection_classes):
        npos = int((store.inst_label == c).sum())
        visible = int(((store.inst_label == c) & (sizes > 0)).sum())
        for t in ("0.1", "0.2", "0.3"):
            if npos == 0:
                assert s["AP"][name][t] is None
            else:
                want = sum(1 for k in range(11, 101) if k / 100 <= visible / npos) / 90
                assert s["AP"][name][t] == pytest.approx(want, abs=1e-12), (name, t)
    # mIoU: instance voxels are TP, foreground voxels outside every instance are FN, no FP
    det = json.loads((d / "out" / "metrics_details.json").read_text())["occupancy"]["miou"]
    assert all(v["fp"] == 0 for v in det.values())
    assert sum(v["tp"] for v in det.values()) == int(sizes.sum())
    assert sum(v["tp"] + v["fn"] for v in det.values()) == len(store.fg_index)


def test_released_dump_form_gives_the_same_summary(built):
    d, store = built
    preds = _gt_as_predictions(store)
    infos = pickle.loads((d / "data" / "nuscenes_infos_val.pkl").read_bytes())["infos"]
    order = [i["token"] for i in sorted(infos, key=lambda e: e["timestamp"])]
    shape = tuple(store.grid_shape)
    dump = []
    for token in order:
        labels, scores, voxels = preds[token]
        dump.append({"img_bbox": {"occ_pred_category": np.asarray(labels),
                                  "occ_pred_scores": np.asarray(scores, np.float32),
                                  "occ_pred_occ": [np.stack(np.unravel_index(v, shape), 1) for v in voxels]}})
    (d / "results.pkl").write_bytes(pickle.dumps(dump, protocol=2))
    assert main(["score", str(d / "results.pkl"), "--gt", str(d / "gt"), "--out", str(d / "out_dump"),
                 "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--no-progress"]) == 0
    a = json.loads((d / "out" / "metrics_summary.json").read_text())
    b = json.loads((d / "out_dump" / "metrics_summary.json").read_text())
    assert a["occupancy"] == b["occupancy"] and b["inputs"]["predictions"]["source"] == "guide-dump"
