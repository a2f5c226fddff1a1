"""Pins the semantic baseline (guide_bench.baseline_semantic): painting order, the background's
degradation, and the written directory read back and scored with the Occ3D metrics."""

import numpy as np
import pytest

from guide_bench.baseline import BaselineConfig
from guide_bench.baseline_semantic import paint, semantic_background, write_semantic_baseline
from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.occ3d import Occ3DTree
from guide_bench.formats.semantic_preds import open_semantic_predictions
from metrics.occ3d_panoptic import PanopticStats
from metrics.occ3d_semantic import SemanticStats, combine_masks, semantic_config

P = load_protocol()
FREE, CAR, TRUCK, ROAD = 17, P.occ3d_index("car"), P.occ3d_index("truck"), P.occ3d_index("driveable_surface")


def test_paint_best_score_wins_ties_later_first():
    bg = np.array([ROAD, ROAD, FREE, FREE], np.uint8)
    car, truck = P.detection_classes.index("car"), P.detection_classes.index("truck")
    sem, inst = paint(bg, [car, truck], [0.9, 0.5], [np.array([0, 2]), np.array([2, 3])], P)
    assert sem.tolist() == [CAR, ROAD, CAR, TRUCK]  # voxel 2: the car (0.9) over the truck
    assert inst.tolist() == [1, 0, 1, 2]  # rank + 1
    sem, inst = paint(bg, [car, truck], [0.5, 0.5], [np.array([2]), np.array([2])], P)
    assert sem[2] == TRUCK and inst[2] == 1  # equal scores: the later instance ranks first
    sem, inst = paint(bg, [], [], [], P)
    assert sem.tolist() == bg.tolist() and inst.sum() == 0


def test_background_clears_objects_and_thins_the_rest():
    sem = np.array([CAR, TRUCK, ROAD, ROAD, 0, FREE] * 1000, np.uint8)
    none = semantic_background(sem, np.random.default_rng(0), BaselineConfig(voxel_drop=0.0), P)
    assert none.tolist() == [FREE, FREE, ROAD, ROAD, 0, FREE] * 1000
    some = semantic_background(sem, np.random.default_rng(0), BaselineConfig(voxel_drop=0.5), P)
    kept = (some != FREE).sum() / 3000  # ROAD, ROAD, others of every group of six
    assert 0.45 < kept < 0.55 and not np.isin(some, [CAR, TRUCK]).any()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("sem_baseline")
    assert main(["synth", "--out", str(d / "data"), "--preset", "tiny"]) == 0
    assert main(["build-gt", "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--occ3d",
                 str(d / "data" / "gts"), "--out", str(d / "gt"), "--workers", "1", "--no-progress"]) == 0
    return d, read_gt_store(d / "gt" / "gt_store_val.npz")


def test_written_directory_reads_back_and_scores_between_0_and_1(tiny):
    d, store = tiny
    tokens = write_semantic_baseline(store, d / "data" / "gts", d / "sem", P, seed=0)
    assert tokens == [str(t) for t in store.sample_token]
    again = write_semantic_baseline(store, d / "data" / "gts", d / "sem2", P, seed=0)
    for t in tokens:  # same seed, same bytes
        assert (d / "sem" / f"{t}.npz").read_bytes() == (d / "sem2" / f"{t}.npz").read_bytes()
    assert again == tokens
    preds = open_semantic_predictions(d / "sem", P.grid.shape)
    assert preds.layout == "token_npz" and preds.match_tokens(tokens) == []
    tree = Occ3DTree(d / "data" / "gts", P)
    cfg = semantic_config(P)
    st, pq = SemanticStats(cfg), PanopticStats(cfg)
    for t in tokens:
        lab = tree.get(tree.scene_of(t), t)
        sem, inst = preds.get(t)
        m = combine_masks(lab.mask_camera, lab.mask_lidar, cfg.mask)
        st.update(lab.semantics, sem, m, t)
        pq.update(lab.semantics, np.zeros_like(inst), sem, inst, m, t)
    r = st.compute()
    assert 0.3 < r["mIoU"] < 0.95 and 0.5 < r["geometry"]["IoU"] < 1 and 0.5 < r["fscore"]["F"] < 1
    assert r["IoU_per_class"]["driveable_surface"] > r["IoU_per_class"]["car"] > 0
    assert 0 < pq.compute()["PQ"] < 1
