"""score of Occ3D semantic predictions end to end: a directory of per-sample grids with only
--occ3d (no GT store, no second file), the numbers equal to the restated released Metric_mIoU
over the same files, an instance file painted for the same metrics, and the refusals before any
work."""

import json

import numpy as np
import pytest

from benchmarks.reference.occ3d_metrics import KitMIoU
from guide_bench.baseline_semantic import write_semantic_baseline
from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.occ3d import Occ3DTree

P = load_protocol()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("semantic")
    assert main(["synth", "--out", str(d / "data"), "--preset", "tiny"]) == 0
    assert main(["build-gt", "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--occ3d",
                 str(d / "data" / "gts"), "--out", str(d / "gt"), "--workers", "1", "--no-progress"]) == 0
    store = read_gt_store(d / "gt" / "gt_store_val.npz")
    write_semantic_baseline(store, d / "data" / "gts", d / "sem", seed=0, protocol=P)
    return d, store


def _kit_miou(d, mask_key="mask_camera"):
    """The released Metric_mIoU restated, over every sample of the gts tree and the predictions."""
    kit, tree = KitMIoU(), Occ3DTree(d / "data" / "gts", P)
    for scene, token in tree.samples:
        gt = tree.get(scene, token)
        pred = np.load(d / "sem" / f"{token}.npz")["pred"]
        kit.add_batch(pred, gt.semantics, getattr(gt, mask_key).astype(bool))
    return kit


def test_a_directory_of_semantic_grids_needs_only_the_occ3d_tree(tiny):
    d, store = tiny
    assert main(["score", str(d / "sem"), "--occ3d", str(d / "data" / "gts"), "--out", str(d / "run"),
                 "--no-progress"]) == 0
    s = json.loads((d / "run" / "metrics_summary.json").read_text())
    kit = _kit_miou(d)
    assert s["n_samples"] == store.n_samples and s["occupancy"] is None
    assert s["semantic"]["mIoU"] == pytest.approx(kit.miou(), abs=1e-12)
    per_class = kit.per_class_iou()
    for c, name in enumerate(P.occ3d_classes[:-1]):
        got = s["semantic"]["IoU_per_class"][name]
        assert (got is None and np.isnan(per_class[c])) or got == pytest.approx(per_class[c], abs=1e-12), name
    details = json.loads((d / "run" / "metrics_details.json").read_text())
    assert np.array_equal(np.array(details["semantic"]["confusion"]), kit.hist.astype(np.int64))
    assert 0 < s["semantic"]["mIoU"] < 1  # the baseline is neither perfect nor empty


def test_the_lidar_mask_is_the_kit_with_the_lidar_mask(tiny):
    d, _ = tiny
    assert main(["score", str(d / "sem"), "--occ3d", str(d / "data" / "gts"), "--out", str(d / "lidar"),
                 "--mask", "lidar", "--no-progress"]) == 0
    s = json.loads((d / "lidar" / "metrics_summary.json").read_text())
    assert s["semantic"]["mIoU"] == pytest.approx(_kit_miou(d, "mask_lidar").miou(), abs=1e-12)
    assert s["semantic"]["protocol"]["mask"] == "lidar"


def test_instances_with_a_gt_store_and_the_occ3d_tree_score_both_families(tiny):
    d, store = tiny
    from guide_bench.formats.predictions import PredictionWriter

    with PredictionWriter(d / "inst.pkl", P) as w:  # every visible GT instance predicted as itself
        for s in range(store.n_samples):
            sl = store.instances(s)
            keep = [i for i in range(sl.start, sl.stop) if len(store.voxels(i))]
            w.add(str(store.sample_token[s]), store.inst_label[keep], 1.0 - 0.01 * np.arange(len(keep)),
                  [store.voxels(i) for i in keep])
    assert main(["score", str(d / "inst.pkl"), "--gt", str(d / "gt"), "--occ3d", str(d / "data" / "gts"),
                 "--out", str(d / "both"), "--no-progress"]) == 0
    s = json.loads((d / "both" / "metrics_summary.json").read_text())
    assert s["occupancy"]["mAP_occ"]["10"] > 0.5
    # painted over free space, every predicted class voxel is a GT voxel of that class: precision 1
    car = s["semantic"]["IoU_per_class"]["car"]
    assert 0 < car < 1 and s["semantic"]["geometry"]["precision"] == pytest.approx(1.0)


def test_semantic_refusals_come_before_any_work(tiny, tmp_path, capsys):
    d, _ = tiny
    out = tmp_path / "o"
    assert main(["score", str(d / "sem"), "--out", str(out), "--no-progress"]) == 1
    assert "pass --occ3d DIR" in capsys.readouterr().err
    (tmp_path / "extra").mkdir()
    z = np.load(d / "sem" / next(p.name for p in (d / "sem").iterdir()))
    np.savez(tmp_path / "extra" / "not-a-token.npz", pred=z["pred"])
    assert main(["score", str(tmp_path / "extra"), "--occ3d", str(d / "data" / "gts"), "--out", str(out),
                 "--no-progress", "--allow-missing"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not-a-token" in err[0] and "not in the GT" in err[0]
    assert not out.exists()


def test_voxel_pq_with_a_sparseocc_gt_equals_the_restated_release(tiny, tmp_path):
    """A sparseocc build-gt beside the Occ3D tree: the semantic baseline's instance grids get voxel
    PQ, equal to the restated released Metric_Panoptic over the same files."""
    from benchmarks.reference.occ3d_metrics import SparseOccPanoptic

    d, _ = tiny
    gt = tmp_path / "gt_sparseocc"
    assert main(["build-gt", "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--occ3d",
                 str(d / "data" / "gts"), "--out", str(gt), "--convention", "sparseocc", "--workers", "1",
                 "--no-progress"]) == 0
    assert main(["score", str(d / "sem"), "--gt", str(gt), "--occ3d", str(d / "data" / "gts"),
                 "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    s = json.loads((tmp_path / "run" / "metrics_summary.json").read_text())
    ref = SparseOccPanoptic(min_points=P.semantic.panoptic_min_segment_voxels)
    tree = Occ3DTree(d / "data" / "gts", P)
    for scene, token in tree.samples:
        g = np.load(gt / scene / token / "labels.npz")
        p = np.load(d / "sem" / f"{token}.npz")
        ref.add_batch(p["pred"], g["semantics"], p["pano_inst"], g["instances"],
                      tree.get(scene, token).mask_camera.astype(bool))
    for name, want in zip(("PQ", "SQ", "RQ"), ref.means()):
        assert s["panoptic"][name] == pytest.approx(want, abs=1e-12), name
    assert 0 < s["panoptic"]["PQ"] < 1 and s["occupancy"] is None
