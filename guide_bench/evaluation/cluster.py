"""``score --scheduler``: the walk's families per scene on a Dask cluster, in two ways.

- Instance families only (occupancy, analysis; :func:`walk_by_scene`): the client has read and
  checked the prediction file (as the local run does); each scene task gets that scene's raw
  prediction entries (shipped with the task, so a re-run after a worker died needs nothing the
  dead worker held) and reads the GT store from its path.
- Any other family (the Occ3D semantic metrics, voxel PQ, RayIoU/RayPQ; :func:`walk_reopened`):
  these read per-sample grid files, so each worker opens the same inputs from their paths, once
  per worker process, and checks that its GT store and prediction file are the client's (sha256).
  A task walks one run of consecutive samples of one scene.

Either way the workers must see the input paths (docs/cluster.md), a task runs the same
accumulators as the local walk over its samples, and the client merges them in sample order,
which is what the local walk builds, so every number and file is the same.
"""

from __future__ import annotations

import dataclasses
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

FAMILIES = ("occupancy", "analysis")  # what a worker holding the GT store only can run


def _accumulator(name: str, store, protocol):
    if name == "occupancy":
        from metrics.occupancy import OccupancyAccumulator

        return OccupancyAccumulator(store, protocol)
    from metrics.analysis import AnalysisAccumulator

    return AnalysisAccumulator(store, protocol)


def walk_on_cluster(inputs, names: list[str], scheduler: str, progress: bool = True) -> list:
    """The merged accumulators ``names`` of the local walk, computed on the cluster."""
    if all(n in FAMILIES for n in names):
        return walk_by_scene(inputs, names, scheduler, progress)
    return walk_reopened(inputs, names, scheduler, progress)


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


# ----------------------------------------------------------------------------- workers open the inputs


def scene_runs(scenes: list[str]) -> list[Shard]:
    """The positions 0..n-1 cut where the scene changes: Shards of consecutive positions, so that
    merging the shards' accumulators in shard order is merging them in sample order."""
    out: list[Shard] = []
    for i, scene in enumerate(scenes):
        if out and out[-1].name == scene:
            out[-1].items.append(i)
        else:
            out.append(Shard(scene, [i]))
    return out


def walk_reopened(inputs, names: list[str], scheduler: str, progress: bool = True) -> list:
    """The merged accumulators ``names``, each task's worker opening the inputs itself."""
    from guide_bench.evaluation.families import families

    factories = dict(families(inputs))
    accs = [factories[n]() for n in names]
    tasks = scene_runs(inputs.scenes)
    worker_options = dataclasses.replace(inputs.options, scheduler=None, progress=False, threads=1)
    checked = {k: inputs.hashes[k] for k in ("gt_store", "predictions") if inputs.hashes.get(k)}
    parts: list = [None] * len(tasks)
    bar = tqdm(total=inputs.n_samples, desc="score", unit="sample", file=sys.stderr, disable=not progress)
    for i, shipped in map_scenes(walk_positions, tasks, scheduler=scheduler,
                                 common=(worker_options, checked, tuple(names)), desc="score"):
        parts[i] = shipped
        bar.update(len(tasks[i].items))
    bar.close()
    for shipped in parts:  # in sample order
        for k, part in enumerate(shipped):
            if hasattr(accs[k], "add_shard"):
                accs[k].add_shard(part)
            else:
                accs[k] = accs[k].merge(part)
    return [a.in_position_order() if hasattr(a, "in_position_order") else a for a in accs]


def walk_positions(positions, options, hashes: dict, names: tuple) -> list:
    """On a worker: the accumulators ``names`` over the samples at ``positions``. Families whose
    accumulator holds the GT store (occupancy, analysis) ship their per-sample records instead."""
    from guide_bench.evaluation.families import families

    inputs = _worker_inputs(options, hashes)
    factories = dict(families(inputs))
    accs = [factories[n]() for n in names]
    for i in positions:
        sample = inputs.sample(i)
        for acc in accs:
            acc.update(sample)
    return [acc.shard() if hasattr(acc, "shard") else acc for acc in accs]


_OPENED: dict = {}  # this worker process's inputs, by the options that opened them (the last run's)


def _worker_inputs(options, hashes: dict):
    from guide_bench.evaluation.inputs import open_inputs

    key = repr(options)
    if key not in _OPENED:
        _OPENED.clear()
        inputs = open_inputs(options, devkit=False)
        for name, sha in hashes.items():
            if inputs.hashes.get(name) != sha:
                path, what = ((inputs.store_path, "GT store") if name == "gt_store"
                              else (options.preds, "prediction file"))
                raise UserError(f"{path}: the {what} this worker reads differs from the client's "
                                "(sha256); the workers must see the same files (docs/cluster.md)")
        _OPENED[key] = inputs
    return _OPENED[key]
