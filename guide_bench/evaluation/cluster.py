"""``score --scheduler``: the walk's instance families per scene on a Dask cluster.

The client has read and checked the prediction file (as the local run does); each scene task
gets that scene's raw prediction entries (shipped with the task, so a re-run after a worker
died needs nothing the dead worker held) and reads the GT store from its path, which the
workers must see (docs/cluster.md). A task runs the same walk over its scene and returns each
accumulator's per-sample records; the client adds them to its own accumulators and puts them
in store order, which is what the local walk builds, so every number and file is the same.
"""

from __future__ import annotations

import functools
import json
import sys

from tqdm import tqdm

from guide_bench.core.cluster import Shard, map_scenes, scene_shards
from guide_bench.core.errors import UserError
from guide_bench.core.fileio import sha256_file
from guide_bench.core.protocol import protocol_from_dict
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.predictions import PredictionFile
from guide_bench.splat.fine_gt import FineGTStore, protocol_at
from metrics.sample import EvalSample

FAMILIES = ("occupancy", "analysis")  # what a worker can run (it holds the GT store only)


def _accumulator(name: str, store, protocol):
    if name == "occupancy":
        from metrics.occupancy import OccupancyAccumulator

        return OccupancyAccumulator(store, protocol)
    from metrics.analysis import AnalysisAccumulator

    return AnalysisAccumulator(store, protocol)


def walk_by_scene(inputs, names: list[str], scheduler: str, progress: bool = True) -> list:
    """The merged accumulators ``names`` of the local walk, computed one scene per task."""
    unknown = [n for n in names if n not in FAMILIES]
    if unknown:
        raise UserError(f"--scheduler runs {', '.join(FAMILIES)}; not {', '.join(unknown)}")
    o, store, preds = inputs.options, inputs.store, inputs.preds
    accs = [_accumulator(n, store, inputs.protocol) for n in names]
    shards = scene_shards(((s, t) for s, t in enumerate(inputs.tokens)), lambda item: inputs.scenes[item[0]])
    tasks = [Shard(sh.name, [(s, t, preds.results.get(t)) for s, t in sh.items]) for sh in shards]
    vs = o.voxel_size if o.fine else None
    common = (str(inputs.store_path), inputs.hashes["gt_store"], inputs.base_protocol.to_dict(), vs, o.splat,
              preds.where, preds.meta, preds.source, tuple(names))
    bar = tqdm(total=inputs.n_samples, desc="score", unit="sample", file=sys.stderr, disable=not progress)
    for i, records in map_scenes(score_scene, tasks, scheduler=scheduler, common=common, desc="score"):
        for acc, rec in zip(accs, records):
            acc.add_shard(rec)
        bar.update(len(tasks[i].items))
    bar.close()
    return [acc.in_position_order() for acc in accs]


def score_scene(items, store_path, store_sha, protocol_dict, voxel_size, splat, where, meta, source,
                names) -> list:
    """One scene on a worker: ``items`` are (store position, token, raw entry or None)."""
    store, base, scoring = _worker_store(store_path, store_sha, voxel_size, _frozen(protocol_dict))
    preds = PredictionFile({t: e for _, t, e in items if e is not None}, base, where, meta, source)
    if splat is not None and preds.carries_gaussians:  # as the client: raw Gaussians are splatted
        from guide_bench.splat import voxelizer  # noqa: PLC0415 (numba compile only when needed)

        preds.materialize(voxelizer(splat, base, scoring.grid), scoring.grid)
    accs = [_accumulator(n, store, scoring) for n in names]
    for s, t, _ in items:
        sample = EvalSample(s, t, str(store.scene_name[s]), preds.get(t))
        for acc in accs:
            acc.update(sample)
    return [acc.shard() for acc in accs]


def _frozen(d) -> str:
    """A hashable key for the worker's cache (the protocol arrives as plain JSON data)."""
    return json.dumps(d, sort_keys=True)


@functools.lru_cache(maxsize=1)
def _worker_store(store_path: str, store_sha: str, voxel_size, protocol_json: str):
    """(GT store, its protocol, the scoring protocol), read once per worker process and run;
    refused if the file is not the client's."""
    if sha256_file(store_path) != store_sha:
        raise UserError(f"{store_path}: the GT store this worker reads differs from the client's "
                         "(sha256); the workers must see the same file (docs/cluster.md)")
    store = read_gt_store(store_path)
    protocol = protocol_from_dict(json.loads(protocol_json))
    if voxel_size is None:
        return store, protocol, protocol
    fine = FineGTStore(store, protocol.grid.voxel_size, voxel_size)
    return fine, protocol, protocol_at(protocol, voxel_size)
