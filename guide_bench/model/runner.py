"""The loop behind ``guide-bench predict``: scenes in timestamp order, resumable by scene."""

from __future__ import annotations

import functools
import logging
import shutil
import time
from pathlib import Path

import torch
from tqdm.contrib.logging import logging_redirect_tqdm

from guide_bench.core.errors import UserError
from guide_bench.model import build_model, data, postprocess
from guide_bench.model import checkpoint as ckpt
from guide_bench.model.config import load_config
from guide_bench.model.guide import GUIDE, QUIRKS
from guide_bench.model.threads import check_threads, default_threads, use_threads

log = logging.getLogger(__name__)


TEMPORAL_CHOICES = ("auto", "on", "off")


def resolve_temporal(temporal: str, checkpoint, checkpoint_meta: dict | None = None) -> bool:
    """``on``/``off``, or ``auto``: the temporal bank only for checkpoints trained with it (a
    single-frame checkpoint never saw cached instances: docs/model.md); random weights and
    released checkpoints use it. ``checkpoint_meta``: the file's metadata if already read."""
    if temporal not in TEMPORAL_CHOICES:
        raise UserError(f"temporal must be one of {TEMPORAL_CHOICES}, not {temporal!r}")
    if temporal != "auto":
        return temporal == "on"
    trained = ckpt.temporal_of_checkpoint(checkpoint, checkpoint_meta) if checkpoint is not None else None
    return True if trained is None else trained


def resolve_quirks(quirks: str | None, checkpoint) -> str:
    """``release`` or ``fixed``; None: ``release`` for a released ``.pth`` checkpoint (so it
    reproduces the release's outputs), ``fixed`` for own safetensors checkpoints and random weights."""
    if quirks is None:
        released = checkpoint is not None and Path(checkpoint).suffix != ".safetensors"
        return "release" if released else "fixed"
    if quirks not in QUIRKS:
        raise UserError(f"--quirks must be one of {list(QUIRKS)}, not {quirks!r}")
    return quirks


def build(config=None, checkpoint=None, device="cpu", temporal="auto", quirks=None) -> tuple[GUIDE, dict]:
    """The model in eval mode and its ``meta.model`` record (weights: random or checkpoint, the
    file read once; ``temporal``: whether frames of a scene share the instance bank, see
    resolve_temporal; ``quirks``: see resolve_quirks)."""
    ck = ckpt.read_checkpoint(checkpoint) if checkpoint is not None else None
    cfg = ck.config if ck is not None and config is None else None
    cfg = cfg or load_config(config or "tiny")
    with torch.random.fork_rng(devices=[]):  # random weights are the same in every process and run
        torch.manual_seed(0)
        model = build_model(cfg)
    meta = {"name": "GUIDE reference (guide_bench.model)", "config": cfg.name, "weights": "random weights",
            "checkpoint": None, "checkpoint_sha256": None}
    if ck is not None:
        ckpt.load_state_dict(model, ck.state_dict, str(checkpoint))
        meta.update(weights="checkpoint", checkpoint=str(Path(checkpoint).resolve()),
                    checkpoint_sha256=ck.sha256)
    meta["temporal"] = resolve_temporal(temporal, checkpoint, ck.meta if ck is not None else None)
    meta["quirks"] = resolve_quirks(quirks, checkpoint)
    model.set_quirks(meta["quirks"])
    return model.to(device).eval(), meta


def scenes_of(records):
    """[(scene_token, [records])] in the records' (timestamp) order."""
    out: list[tuple[str, list]] = []
    for r in records:
        if not out or out[-1][0] != r.scene_token:
            out.append((r.scene_token, []))
        out[-1][1].append(r)
    return out


@torch.no_grad()
def predict_scene(model: GUIDE, records, sinks, protocol, gaussians: bool, device, bar=None,
                  temporal: bool = True, occ_threshold: float = postprocess.OCC_SCORE_THRESHOLD,
                  quirks: str | None = None) -> None:
    """Run one scene into ``sinks`` [(PredictionWriter, voxels_from)] (one forward pass feeds
    every sink). The bank starts empty; on gaps > 2 s it drops the cache (quirks "fixed") or
    keeps attending to it (quirks "release"; None: the model's setting, see build); without
    ``temporal`` every frame starts empty, so track ids are fresh every frame."""
    quirks = quirks or model.quirks
    model.set_quirks(quirks)
    model.reset_temporal()
    for rec in records:
        if not temporal:
            model.reset_temporal(keep_ids=True)
        frame = data.load_frame(rec, model.cfg.image_size)
        out = model(data.to_batch([frame], device))
        dec = postprocess.decode(out, quirks=quirks)[0]
        for writer, voxels_from in sinks:
            writer.add(rec.token, **postprocess.to_prediction(dec, protocol, model.cfg.class_names, gaussians,
                                                              voxels_from, occ_threshold))
        if bar is not None:
            bar.update(1)


def predict(*, checkpoint=None, config=None, nusc=None, version="v1.0-trainval", split="val", infos=None,
            data_root=None, out, device="cpu", samples=None, gaussians=False, shard=(0, 1), threads=None,
            protocol, progress=True, scheduler=None, voxels_from="gaussians", temporal="auto",
            boxes_out=None, occ_threshold: float = postprocess.OCC_SCORE_THRESHOLD, quirks=None) -> dict:
    """``scheduler``: a Dask scheduler address or ``local:N`` (guide_bench.core.cluster): the
    scenes run on its workers (each writes its scene's part), merged here in scene order.
    ``boxes_out``: also write the same predictions with voxels from the boxes there (same
    forward pass, so both files hold the same detections). ``occ_threshold``: the score above
    which an instance gets voxels (the release's post-processing: 0.2). ``quirks``: release|fixed
    or None (resolve_quirks), recorded as ``meta.model.quirks``."""
    from tqdm import tqdm

    from guide_bench.formats.dataset_id import tables_fingerprint
    from guide_bench.formats.predictions import PredictionWriter, read_predictions

    check_predict_options(samples, threads, occ_threshold)
    outputs = [(Path(out), voxels_from)]
    if boxes_out is not None:
        if voxels_from == "boxes" or Path(boxes_out).resolve() == Path(out).resolve():
            raise UserError("--boxes-out needs --voxels-from gaussians and another file than --out")
        outputs.append((Path(boxes_out), "boxes"))
    parts_dirs = [o.with_name(o.name + ".parts") for o, _ in outputs]
    # cluster workers run the explicit count or 1 (what Dask gives a worker): record what they use
    n_threads = (threads or 1) if scheduler is not None else _run_threads(threads, parts_dirs[0], protocol)
    use_threads(n_threads)
    model, meta = build(config, checkpoint, device, temporal, quirks)
    meta["threads"] = n_threads
    meta["gaussians"] = bool(gaussians)
    meta["occ_threshold"] = float(occ_threshold)
    metas = [{**meta, "voxels_from": vf} for _, vf in outputs]
    if infos:
        records, dataset = data.records_from_infos(infos, data_root), {}
    else:
        records = data.records_from_nusc(nusc, version, split)
        dataset = {"dataset": tables_fingerprint(nusc, version)}  # score checks it against the GT's
    if samples is not None:
        records = records[:samples]
    scenes = scenes_of(records)[shard[0]::shard[1]]
    done = set.intersection(*[_done_parts(d, m, protocol) for d, m in zip(parts_dirs, metas)])
    todo = [(s, r) for s, r in scenes if s not in done]
    n_frames = sum(len(r) for _, r in todo)
    bar = tqdm(total=n_frames, unit="frame", desc="predict", disable=not progress)
    t0, interrupted = time.perf_counter(), False
    try:
        if scheduler is not None:
            common = ([str(d) for d in parts_dirs], config, checkpoint, device, gaussians,
                      protocol.to_dict(), threads, metas)
            _predict_on_cluster(todo, scheduler, common, bar, done)
        else:
            for scene, recs in todo:
                sinks = [(PredictionWriter(d / f"{scene}.pkl", protocol, meta={"model": m}), m["voxels_from"])
                         for d, m in zip(parts_dirs, metas)]
                with logging_redirect_tqdm():  # a warning while the bar is up is printed above it
                    predict_scene(model, recs, sinks, protocol, gaussians, device, bar, meta["temporal"],
                                  meta["occ_threshold"], meta["quirks"])
                _write_parts(sinks)
                done.add(scene)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    summary = {"interrupted": interrupted, "scenes_done": len(done), "parts": str(parts_dirs[0]),
               "scenes": len(scenes), "weights": meta["weights"], "config": meta["config"],
               "frames_per_s": n_frames / elapsed if elapsed > 0 and not interrupted else 0.0}
    if interrupted:
        return summary
    for (path, _), parts, m in zip(outputs, parts_dirs, metas):
        writer = PredictionWriter(path, protocol, meta={"model": m, **dataset})
        for scene, _ in scenes:
            writer.add_entries(read_predictions(parts / f"{scene}.pkl", protocol).results)
        writer.write()
        shutil.rmtree(parts, ignore_errors=True)
    summary["samples"] = len(writer.results)
    return summary


def check_predict_options(samples, threads, occ_threshold) -> None:
    """One line for a numeric option out of range (before any work)."""
    if samples is not None and (isinstance(samples, bool) or not isinstance(samples, int) or samples < 1):
        raise UserError(f"--samples must be an integer >= 1, got {samples!r}")
    check_threads(threads)
    if not 0.0 <= float(occ_threshold) < 1.0:
        raise UserError(f"--occ-threshold must be in [0, 1), got {occ_threshold}")


def _run_threads(threads, parts: Path, protocol) -> int:
    """The explicit count, else the one the finished parts were written with (a resumed file
    has one count throughout: torch's float sums depend on it), else the free CPUs."""
    if threads:
        return threads
    from guide_bench.formats.predictions import read_predictions  # noqa: PLC0415

    for part in sorted(parts.glob("*.pkl")) if parts.is_dir() else []:
        recorded = (read_predictions(part, protocol).meta.get("model") or {}).get("threads")
        if isinstance(recorded, int) and recorded >= 1:
            return recorded
        break
    return default_threads()


def _write_parts(sinks) -> None:
    """Write a scene's parts without the writer's INFO line (one per scene would break the
    progress bar; the merged file is announced)."""
    writer_log = logging.getLogger("guide_bench.formats.predictions")
    level = writer_log.level
    writer_log.setLevel(max(level, logging.WARNING))
    try:
        for part, _ in sinks:
            part.write()
    finally:
        writer_log.setLevel(level)


RESUME_KEYS = ("config", "checkpoint_sha256", "gaussians", "voxels_from", "temporal", "occ_threshold",
               "quirks")


def _done_parts(parts: Path, meta: dict, protocol) -> set[str]:
    """Scenes already written to ``parts`` (made if missing) by a run with the same model and options."""
    from guide_bench.formats.predictions import read_predictions  # noqa: PLC0415

    parts.mkdir(parents=True, exist_ok=True)
    done = {p.stem for p in parts.glob("*.pkl")}
    for token in done:
        m = read_predictions(parts / f"{token}.pkl", protocol).meta.get("model") or {}
        if tuple(m.get(k) for k in RESUME_KEYS) != tuple(meta[k] for k in RESUME_KEYS):
            raise UserError(f"{parts / (token + '.pkl')}: left by a run with another model or options; "
                             f"delete {parts} to start over")
    return done


# ----------------------------------------------------------------------------- on a Dask cluster


def _predict_on_cluster(todo, scheduler: str, common: tuple, bar, done: set) -> None:
    from guide_bench.core.cluster import Shard, map_scenes  # noqa: PLC0415 (dask only with --scheduler)

    shards = [Shard(scene, recs) for scene, recs in todo]
    for i, n_frames in map_scenes(predict_scene_part, shards, scheduler=scheduler, common=common,
                                  desc="predict"):
        done.add(shards[i].name)
        bar.update(n_frames)


def predict_scene_part(records, parts_dirs, config, checkpoint, device, gaussians, protocol_dict, threads,
                       metas) -> int:
    """One scene on a cluster worker: write its part ``PARTS/<scene>.pkl`` of every output
    (atomically) as the serial loop does; returns its number of frames. torch runs ``threads``
    threads (default 1, what Dask gives a worker): its float sums depend on the thread count, so a
    serial run with the same ``--threads`` writes the same bytes."""
    from guide_bench.core.protocol import protocol_from_dict  # noqa: PLC0415
    from guide_bench.formats.predictions import PredictionWriter  # noqa: PLC0415

    use_threads(threads or 1)
    model, own = _worker_model(config, checkpoint, device)
    meta = metas[0]
    if own["checkpoint_sha256"] != meta["checkpoint_sha256"] or own["config"] != meta["config"]:
        raise UserError(f"{checkpoint}: the checkpoint or config this worker reads differs from the "
                         "client's; the workers must see the same files (docs/cluster.md)")
    protocol = protocol_from_dict(protocol_dict)
    scene = records[0].scene_token
    sinks = [(PredictionWriter(Path(d) / f"{scene}.pkl", protocol, meta={"model": m}), m["voxels_from"])
             for d, m in zip(parts_dirs, metas)]
    predict_scene(model, records, sinks, protocol, gaussians, device, temporal=meta["temporal"],
                  occ_threshold=meta["occ_threshold"], quirks=meta["quirks"])
    _write_parts(sinks)
    return len(records)


@functools.lru_cache(maxsize=1)
def _worker_model(config, checkpoint, device):
    """The model, built once per worker process (each scene resets its instance bank)."""
    return build(config, checkpoint, device)
