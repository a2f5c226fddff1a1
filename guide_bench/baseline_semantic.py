"""A semantic baseline for the Occ3D metrics: the degraded-gt baseline painted over degraded GT stuff.

Per sample, from the Occ3D GT semantics and the degraded-gt baseline's instances
(guide_bench.baseline, same seed, same degradation):

- background: the GT's non-object classes (0 others, 11..16 the surfaces, manmade, vegetation),
  with a fraction ``voxel_drop`` of their voxels cleared to free (the baseline's own thinning
  rate); the GT's object voxels (classes 1..10) are cleared to free;
- objects: the baseline's instances painted by descending score (equal scores: the protocol's
  tie order), each voxel taking the Occ3D class of the best instance covering it, its instance
  id the instance's rank + 1 (0 elsewhere).

Written as a directory of ``<sample_token>.npz`` with ``pred`` (uint8 semantics) and
``pano_inst`` (int32 ids), the layout SparseOcc writes, so every Occ3D metric (mIoU, geometry,
F-score, voxel PQ, RayIoU, RayPQ) can be shown on the synthetic world. Like the degraded-gt
baseline, it tests the plumbing; its numbers say nothing about any method.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from guide_bench.baseline import BaselineConfig, degraded_gt_predictions
from guide_bench.core.errors import UserError
from guide_bench.core.fileio import write_npz
from guide_bench.core.protocol import Protocol
from guide_bench.formats.gt_store import GTStore
from guide_bench.formats.occ3d import Occ3DTree

log = logging.getLogger(__name__)

NAME = "degraded-gt-semantic"


def paint(background: np.ndarray, labels, scores, voxels, protocol: Protocol):
    """Flat (semantics, instance ids) of ``background`` with the instances painted: the best
    ranked instance covering a voxel gives it its Occ3D class and its rank + 1."""
    sem = np.asarray(background, np.uint8).reshape(-1).copy()
    inst = np.zeros(sem.size, np.int32)
    n = len(labels)
    if n == 0:
        return sem, inst
    k = np.arange(n)
    later_first = protocol.occupancy_map.tie_order == "later_first"
    order = np.lexsort((-k if later_first else k, -np.asarray(scores, np.float64)))  # best first
    to_occ3d = np.array([protocol.occ3d_index(c) for c in protocol.detection_classes], np.uint8)
    for rank in range(n - 1, -1, -1):  # worst first, so the best is painted last
        i = order[rank]
        v = np.asarray(voxels[i], np.int64)
        sem[v] = to_occ3d[int(labels[i])]
        inst[v] = rank + 1
    return sem, inst


def semantic_background(semantics: np.ndarray, rng, cfg: BaselineConfig, protocol: Protocol) -> np.ndarray:
    """The GT with its object voxels (the detection classes' Occ3D ids) cleared to free and a
    fraction ``cfg.voxel_drop`` of the remaining occupied voxels cleared too."""
    free = protocol.occ3d_index("free")
    objects = np.array([protocol.occ3d_index(c) for c in protocol.detection_classes])
    sem = np.asarray(semantics, np.uint8).copy()
    sem[np.isin(sem, objects)] = free
    drop = (sem != free) & (rng.random(sem.shape) < cfg.voxel_drop)
    sem[drop] = free
    return sem


def write_semantic_baseline(store: GTStore, gts_dir, out_dir, protocol: Protocol, seed: int = 0,
                            config: BaselineConfig | None = None) -> list[str]:
    """Write the baseline's ``<token>.npz`` per sample of ``store`` into ``out_dir``, from the
    Occ3D gts tree ``gts_dir``; returns the tokens written."""
    cfg = config or BaselineConfig()
    p = protocol
    tree = Occ3DTree(gts_dir, p)
    preds = degraded_gt_predictions(store, p, seed, cfg)
    rng = np.random.default_rng([seed, 1])  # its own stream: the instances stay the degraded-gt ones
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tokens = []
    for s in range(store.n_samples):
        token = str(store.sample_token[s])
        scene = tree.scene_of(token)
        if scene is None:
            raise UserError(f"{gts_dir}: no labels.npz for sample {token} of the GT store")
        background = semantic_background(tree.get(scene, token).semantics, rng, cfg, p)
        e = preds[token]
        sem, inst = paint(background, e["labels"], e["scores"], e["voxels"], p)
        shape = p.grid.shape
        write_npz(out / f"{token}.npz", {"pred": sem.reshape(shape), "pano_inst": inst.reshape(shape)})
        tokens.append(token)
    log.info("%s baseline (seed %d): %d samples -> %s", NAME, seed, len(tokens), out)
    return tokens
