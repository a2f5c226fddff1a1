"""Occ3D semantic metrics per sample: guide-bench against the restated released code.

    python -m benchmarks occ3d [--quick]

GT = the real Occ3D frame (tests/data), prediction = the frame shifted by one voxel in x with 5%
of its voxels relabelled at random, scored under mask_camera. Compared, per sample, without file
reads: guide-bench's ``SemanticStats.update`` (mIoU matrix with its distance rings, geometry,
F-score) against the restated ``Metric_mIoU`` + ``Metric_FScore`` (benchmarks/reference), whose
nearest neighbours come from scikit-learn's KDTree (leaf size 10, as released) when it is
installed, else from scipy's cKDTree; then ``PanopticStats.update`` against the restated
``Metric_Panoptic`` (instance ids: connected runs of each thing class along x, made up for the
benchmark). Outputs are checked equal before timing. ``--quick``: fewer repeats.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from benchmarks.harness import Comparison, compare
from benchmarks.reference.occ3d_metrics import KitFScore, KitMIoU, SparseOccPanoptic
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.occ3d import read_occ3d_labels
from metrics.occ3d_panoptic import PanopticStats
from metrics.occ3d_semantic import SemanticStats, semantic_config

REAL = Path(__file__).resolve().parent.parent / "tests" / "data" / "occ3d_real_frame" / "labels.npz"


def _kd_nearest():
    try:
        from sklearn.neighbors import KDTree  # the released code's tree

        return "sklearn KDTree", lambda pts, q: KDTree(pts, leaf_size=10).query(q)[0].reshape(-1)
    except ImportError:
        return "scipy cKDTree", lambda pts, q: cKDTree(pts).query(q, k=1)[0]


def _inputs(cfg):
    lab = read_occ3d_labels(REAL, load_protocol())
    gt = lab.semantics
    rng = np.random.default_rng(0)
    pred = np.roll(gt, 1, axis=0)
    noisy = rng.random(gt.shape) < 0.05
    pred[noisy] = rng.integers(0, 18, int(noisy.sum()))
    mask = lab.mask_camera.astype(bool)
    # instance ids: each thing voxel's x-run of its class (made up; only the cost matters)
    gi = np.zeros(gt.shape, np.int64)
    run = np.cumsum(np.diff(gt, axis=0, prepend=255) != 0, axis=0)
    thing = np.isin(gt, [cfg.class_names.index(c) for c in cfg.panoptic_things])
    gi[thing] = (run[thing] % 200) + 1
    pi = np.roll(gi, 1, axis=0)
    return gt, pred, mask, gi, pi


def run(quick: bool = False) -> list[Comparison]:
    protocol = load_protocol()
    cfg = semantic_config(protocol)
    gt, pred, mask, gi, pi = _inputs(cfg)
    tree_name, nearest = _kd_nearest()
    repeat = 2 if quick else 10

    def fast():
        st = SemanticStats(cfg)
        st.update(gt, pred, mask, "frame")
        return st.compute()

    def ref():
        kit, fs = KitMIoU(), KitFScore(nearest=nearest)
        kit.add_batch(pred, gt, mask)
        fs.add_batch(pred, gt, mask)
        return kit.miou(), fs.fscore()

    def check(a, b):
        if abs(a["mIoU"] - b[0]) > 1e-12 or abs(a["fscore"]["F"] - b[1]) > 1e-12:
            raise AssertionError(f"guide-bench {a['mIoU']}, {a['fscore']['F']} != released {b}")

    out = [compare(f"Occ3D mIoU + geometry + F-score, one sample (reference: {tree_name})", fast, ref, check,
                   repeat=repeat)]

    def fast_pq():
        st = PanopticStats(cfg)
        st.update(gt, gi, pred, pi, mask, "frame")
        return st

    def ref_pq():
        r = SparseOccPanoptic()
        r.add_batch(pred, gt, pi, gi, mask)
        return r

    def check_pq(a, b):
        if not (np.array_equal(a.tp[:17], b.tp[:17]) and np.array_equal(a.fp[:17], b.fp[:17])
                and np.array_equal(a.fn[:17], b.fn[:17])):
            raise AssertionError("voxel PQ counts differ from the restated Metric_Panoptic")

    out.append(compare("Occ3D voxel PQ, one sample", fast_pq, ref_pq, check_pq, repeat=repeat,
                       reference_repeat=1 if quick else 3))
    return out
