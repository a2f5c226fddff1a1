"""benchmarks.ray_val's split: read from its files, it scores as its grids do in memory."""

import numpy as np

from benchmarks.ray_val import build_split
from guide_bench.core.protocol import load_protocol
from metrics.ray import RayStats, cast_sample, compute
from metrics.ray_eval import GTSource, SparseOccPredictions, evaluate_rays, ray_config


def test_val_split_scores_as_its_grids_in_memory(tmp_path):
    cfg = ray_config(load_protocol())
    store, gt_dir, pred_dir, poses = build_split(tmp_path, 9)
    stats = evaluate_rays(store, GTSource(gt_dir, cfg), SparseOccPredictions(pred_dir, cfg), poses, cfg)
    want = RayStats(cfg)
    for s in range(store.n_samples):
        token = str(store.sample_token[s])
        g = np.load(gt_dir / str(store.scene_name[s]) / token / "labels.npz")
        p = np.load(pred_dir / f"{token}.npz")
        rays = cast_sample(cfg, poses.origins(token), g["semantics"], p["pred"], g["instances"],
                           p["pano_inst"])
        want.add(rays, 8, token)
    for name in ("gt_cnt", "pred_cnt", "tp", "pq_tp", "pq_iou", "pq_fp", "pq_fn"):
        assert np.array_equal(getattr(stats, name), getattr(want, name)), name
    assert stats.n_samples == 9 and stats.n_cast == 9 * 8 * 14040
    assert len({str(t) for t in store.scene_name}) > 1  # samples spread over scenes
    assert 0 < compute(stats)["RayPQ"] < compute(stats)["RayIoU"] < 1


def test_main_makes_a_missing_workdir_and_cleans_it(tmp_path, capsys):
    from benchmarks.ray_val import main

    workdir = tmp_path / "not" / "yet"
    assert main(["--samples", "2", "--workdir", str(workdir)]) == 0
    assert workdir.is_dir() and list(workdir.iterdir()) == []  # the split is removed after
    assert "over 2 samples" in capsys.readouterr().out
