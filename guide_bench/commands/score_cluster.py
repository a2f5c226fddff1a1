"""``score --scheduler``: occupancy statistics per scene on a Dask cluster, merged into the serial run's.

The client has read and checked the prediction file (as the serial run does); each scene task
gets that scene's raw prediction entries (shipped with the task, so a re-run after a worker
died needs nothing the dead worker held) and reads the GT store from its path, which the
workers must see (docs/cluster.md). Each task returns ``metrics.accumulate`` of its scene;
the shards merge (``OccupancyStats.merge``) and are put back in store order, which makes them
the very arrays the serial ``accumulate`` builds, so every number and file is the same.
"""

from __future__ import annotations

import functools
import json
import math
import sys

import numpy as np
from tqdm import tqdm

from guide_bench.core.cluster import Shard, map_scenes, scene_shards
from guide_bench.core.fileio import sha256_file
from guide_bench.core.protocol import Protocol, protocol_from_dict
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.predictions import PredictionFile
from guide_bench.splat.fine_gt import FineGTStore, protocol_at
from metrics import OccupancyStats, accumulate


def accumulate_by_scene(store, protocol: Protocol, preds: PredictionFile, store_path, base_protocol: Protocol,
                        voxel_size: float | None, splat: str | None, scheduler: str,
                        progress: bool = True) -> OccupancyStats:
    """What ``accumulate(store, preds, protocol)`` returns, computed one scene per task.

    ``store``/``protocol`` are the scoring ones (at ``voxel_size`` for score --voxel-size);
    the workers rebuild them from the store file and ``base_protocol``, the GT store's."""
    if voxel_size is not None and math.isclose(voxel_size, base_protocol.grid.voxel_size):
        voxel_size = None
    shards = scene_shards(((s, str(store.sample_token[s])) for s in range(store.n_samples)),
                          lambda item: str(store.scene_name[item[0]]))
    if not shards:
        return accumulate(store, preds, protocol)  # an empty store: nothing to distribute
    tasks = [Shard(sh.name, [(s, t, preds.results.get(t)) for s, t in sh.items]) for sh in shards]
    common = (str(store_path), sha256_file(store_path), base_protocol.to_dict(), voxel_size, splat,
              preds.where, preds.meta, preds.source)
    parts: list = [None] * len(tasks)
    bar = tqdm(total=store.n_samples, desc="score", unit="sample", file=sys.stderr, disable=not progress)
    for i, stats in map_scenes(score_scene, tasks, scheduler=scheduler, common=common, desc="score"):
        parts[i] = stats
        bar.update(len(tasks[i].items))
    bar.close()
    return in_store_order(parts[0].merge(*parts[1:]))


def score_scene(items, store_path, store_sha, protocol_dict, voxel_size, splat, where, meta,
                source) -> OccupancyStats:
    """One scene on a worker: ``items`` are (store position, token, raw entry or None)."""
    store, base, scoring = _worker_store(store_path, store_sha, voxel_size, _frozen(protocol_dict))
    preds = PredictionFile({t: e for _, t, e in items if e is not None}, base, where, meta, source)
    if splat is not None and preds.carries_gaussians:  # as load_run: raw Gaussians are splatted
        from guide_bench.splat import voxelizer  # noqa: PLC0415 (numba compile only when needed)

        preds.materialize(voxelizer(splat, base, scoring.grid), scoring.grid)
    return accumulate(store, preds, scoring, [s for s, _, _ in items])


def _frozen(d) -> str:
    """A hashable key for the worker's cache (the protocol arrives as plain JSON data)."""
    return json.dumps(d, sort_keys=True)


@functools.lru_cache(maxsize=1)
def _worker_store(store_path: str, store_sha: str, voxel_size, protocol_json: str):
    """(GT store, its protocol, the scoring protocol), read once per worker process and run;
    refused if the file is not the client's."""
    if sha256_file(store_path) != store_sha:
        raise ValueError(f"{store_path}: the GT store this worker reads differs from the client's "
                         "(sha256); the workers must see the same file (docs/cluster.md)")
    store = read_gt_store(store_path)
    protocol = protocol_from_dict(json.loads(protocol_json))
    if voxel_size is None:
        return store, protocol, protocol
    fine = FineGTStore(store, protocol.grid.voxel_size, voxel_size)
    return fine, protocol, protocol_at(protocol, voxel_size)


def in_store_order(stats: OccupancyStats) -> OccupancyStats:
    """Rows in store order, predictions by (sample, instance): the serial ``accumulate`` layout."""
    rows = np.argsort(stats.sample_index, kind="stable")
    pred = np.lexsort((stats.pred_inst, stats.pred_sample))
    by_row = ("sample_index", "sample_scene", "n_gt", "miou_tp", "miou_pred", "miou_gt")
    by_pred = ("pred_sample", "pred_inst", "pred_label", "pred_score", "pred_tp", "pred_iou")
    arrays = {name: getattr(stats, name)[rows] for name in by_row}
    arrays.update({name: getattr(stats, name)[pred] for name in by_pred})
    return OccupancyStats(stats.class_names, stats.thresholds, stats.miou_classes, **arrays)
