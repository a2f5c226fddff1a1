"""Build the instance GT of many samples: parallel, resumable, deterministic.

Each sample is independent: read its Occ3D labels, build the grid, write
``labels.npz`` atomically (a killed run leaves no half-written file), and hand its part of
the GT store back to the main process, which writes the store once every sample is done.
A re-run rebuilds each sample in memory (cheap) and skips writing when the file already
on disk holds exactly that grid, so an interrupted run resumes and ends with the same bytes.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gt_builder.build import (
    StorePart,
    build_sample,
    check_convention,
    output_path,
    read_built,
    sparseocc_skipped_raw,
    store_part,
    write_labels,
)
from gt_builder.loaders import SampleInput
from gt_builder.store import write_store
from guide_bench import __version__
from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write, sweep_temps
from guide_bench.core.interrupt import Progress, worker_pool
from guide_bench.core.outdir import own_out_dir
from guide_bench.core.protocol import Protocol, protocol_from_dict
from guide_bench.formats.occ3d import read_occ3d_labels

log = logging.getLogger(__name__)
MANIFEST = "build_gt.json"
_USER_ERRORS = (ValueError, TypeError, OSError)  # OSError covers FileNotFoundError


@dataclass
class BuildSummary:
    built: int = 0
    skipped: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)  # (sample token, message)
    store: Path | None = None

    @property
    def ok(self) -> bool:
        return not self.failed

    def format(self, max_failures: int = 20) -> str:
        lines = [f"built {self.built}, skipped {self.skipped} (already built), failed {len(self.failed)}"]
        for token, msg in self.failed[:max_failures]:
            lines.append(f"  failed {token}: {msg}")
        if len(self.failed) > max_failures:
            lines.append(f"  ... and {len(self.failed) - max_failures} more")
        lines.append(f"GT store: {self.store}" if self.store else
                     "GT store not written: fix the failed samples and re-run (finished samples are kept)")
        return "\n".join(lines)


# ----------------------------------------------------------------------------- one sample


def process_sample(sample: SampleInput, out_dir: Path, protocol: Protocol, convention: str,
                   pass2_rule: str | None) -> tuple[str, StorePart]:
    """Build one sample; returns ("built" | "skipped", its store part)."""
    labels = read_occ3d_labels(sample.labels_path, protocol, sample=sample.token)
    built = build_sample(sample, labels, protocol, convention, pass2_rule)
    path = output_path(out_dir, sample, convention)
    status = "built"
    sweep_temps(path)  # a killed run's half-written labels.npz temp (this run owns OUT)
    if path.exists():
        try:
            old = read_built(path, convention, built.semantics.shape, sample.token)
            if all(np.array_equal(v, getattr(built, k)) for k, v in old.items()):
                status = "skipped"
            else:
                log.info("%s holds a different grid; rebuilding it", path)
        except ValueError as e:
            log.info("rebuilding %s", e)
    if status == "built":
        write_labels(path, built, convention)
    return status, store_part(sample, built, labels.semantics, protocol, convention)


_WORKER: dict = {}


def _init_worker(out_dir, protocol_dict, convention, pass2_rule):
    _WORKER.update(out_dir=Path(out_dir), protocol=protocol_from_dict(protocol_dict),
                   convention=convention, pass2_rule=pass2_rule)


def _work(sample: SampleInput):
    w = _WORKER
    return _attempt(sample, w["out_dir"], w["protocol"], w["convention"], w["pass2_rule"])


def _attempt(sample: SampleInput, out_dir: Path, protocol: Protocol, convention: str, pass2_rule):
    try:
        status, part = process_sample(sample, out_dir, protocol, convention, pass2_rule)
        return status, sample.token, part
    except _USER_ERRORS as e:
        return "failed", sample.token, str(e)


def build_scene(samples: list[SampleInput], out_dir, protocol_dict, convention, pass2_rule) -> list[tuple]:
    """One scene's samples on a cluster worker (guide_bench.core.cluster.map_scenes); results as _work's."""
    protocol = protocol_from_dict(protocol_dict)
    return [_attempt(s, Path(out_dir), protocol, convention, pass2_rule) for s in samples]


# ----------------------------------------------------------------------------- many samples


def check_manifest(out_dir: Path, convention: str, pass2_rule: str, protocol: Protocol) -> None:
    """OUT holds one convention of one protocol; refuse to mix them in one directory."""
    want = {"convention": convention, "pass2_rule": pass2_rule, "protocol": protocol.name}
    path = out_dir / MANIFEST
    if path.exists():
        try:
            have = json.loads(path.read_text())
        except json.JSONDecodeError:
            have = {}
        diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
        if diff:
            raise UserError(
                f"{out_dir} already holds GT built with other settings "
                + ", ".join(f"{k}={a!r} (now {b!r})" for k, (a, b) in diff.items())
                + "; choose another --out"
            )
        return
    with atomic_write(path, "w") as f:
        json.dump(dict(want, tool="guide-bench build-gt"), f, sort_keys=True, indent=1)


def run_build(samples: Sequence[SampleInput], out_dir: str | os.PathLike, *, split: str, source: str,
              protocol: Protocol, convention: str = "guide", pass2_rule: str | None = None,
              workers: int | None = None, progress: bool = True, inputs: dict | None = None,
              after_sample: Callable[[int], None] | None = None,
              scheduler: str | None = None, dataset: dict | None = None) -> BuildSummary:
    """Build every sample, then the GT store ``OUT/gt_store_<split>.npz`` if none failed.

    ``scheduler``: a Dask scheduler address or ``local:N`` (guide_bench.core.cluster): scenes run on
    its workers instead of ``workers`` local processes; same files, same store. ``dataset``: the
    tables' fingerprint (guide_bench.formats.dataset_id), kept in the store's meta.
    ``after_sample(k)`` is called in the main process after the k-th finished sample (tests
    use it to interrupt a run)."""
    check_convention(convention, pass2_rule)
    rule = "nearest" if convention == "sparseocc" else (pass2_rule or protocol.build_gt.pass2_rule)
    out_dir = Path(out_dir)
    tokens = [s.token for s in samples]
    if len(set(tokens)) != len(tokens):
        dup = sorted({t for t in tokens if tokens.count(t) > 1})[:5]
        raise UserError(f"duplicate sample tokens in the input: {dup}")
    with own_out_dir(out_dir, "build-gt"):  # one run per OUT; temps of a killed run are removed
        return _build(samples, out_dir, split=split, source=source, protocol=protocol,
                      convention=convention, pass2_rule=pass2_rule, rule=rule, workers=workers,
                      progress=progress, inputs=inputs, after_sample=after_sample, scheduler=scheduler,
                      dataset=dataset)


def _build(samples, out_dir: Path, *, split, source, protocol, convention, pass2_rule, rule, workers,
           progress, inputs, after_sample, scheduler, dataset) -> BuildSummary:
    check_manifest(out_dir, convention, rule, protocol)
    if convention == "sparseocc" and (raw := sparseocc_skipped_raw(samples, protocol)):
        log.warning("sparseocc convention: skipping %d boxes named by a raw nuScenes category (e.g. "
                    "vehicle.car), as SparseOcc's tool does (it only knows Occ3D's class names)", raw)
    order = sorted(samples, key=lambda s: (s.timestamp, s.token))
    workers = max(1, min(workers or os.cpu_count() or 1, len(order) or 1))
    summary, parts = BuildSummary(), []
    init = (str(out_dir), protocol.to_dict(), convention, pass2_rule)
    with _results(order, workers, init, scheduler) as results:
        bar = Progress(results, len(order), resumable=True, desc="build-gt", disable=not progress)
        for k, (status, token, payload) in enumerate(bar, 1):
            if status == "failed":
                summary.failed.append((token, payload))
            else:
                parts.append(payload)
                summary.built += status == "built"
                summary.skipped += status == "skipped"
            if after_sample is not None:
                after_sample(k)
    rank = {s.token: k for k, s in enumerate(order)}
    summary.failed.sort(key=lambda f: rank[f[0]])  # cluster scenes finish in any order
    if summary.ok:
        meta = {
            "grid_shape": list(protocol.grid.shape),
            "protocol": protocol.name,
            "protocol_config": protocol.to_dict(),
            "convention": convention,
            "pass2_rule": rule,
            "split": split,
            "source": source,
            "inputs": inputs or {},
            "toolkit": f"guide-bench {__version__}",
        }
        if dataset is not None:
            meta["dataset"] = dataset
        summary.store = write_store(out_dir, split, parts, meta)
    return summary


@contextlib.contextmanager
def _results(order, workers, init, scheduler=None):
    if scheduler is not None:
        yield _cluster_results(order, init, scheduler)
        return
    if workers == 1:
        _init_worker(*init)
        yield map(_work, order)
        return
    chunk = max(1, min(8, len(order) // (workers * 16)))
    with worker_pool(workers, _init_worker, init) as pool:  # Ctrl-C stops the workers at once
        yield pool.imap(_work, order, chunksize=chunk)


def _cluster_results(order, init, scheduler):
    from guide_bench.core.cluster import map_scenes, scene_shards  # noqa: PLC0415 (dask only with --scheduler)

    shards = scene_shards(order, lambda s: s.scene_name)
    for _, results in map_scenes(build_scene, shards, scheduler=scheduler, common=init, desc="build-gt"):
        yield from results

