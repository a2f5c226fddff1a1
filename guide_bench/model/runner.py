"""The loop behind ``guide-bench predict``: scenes in timestamp order, resumable by scene."""

from __future__ import annotations

import functools
import logging
import shutil
import time
from pathlib import Path

import torch

from guide_bench.core.fileio import sha256_file
from guide_bench.model import checkpoint as ckpt
from guide_bench.model import data, postprocess
from guide_bench.model.config import load_config
from guide_bench.model.guide import GUIDE

log = logging.getLogger(__name__)


TEMPORAL_CHOICES = ("auto", "on", "off")


def resolve_temporal(temporal: str, checkpoint) -> bool:
    """``on``/``off``, or ``auto``: the temporal bank only for checkpoints trained with it (a
    single-frame checkpoint never saw cached instances; measured on guide-tiny-synth, the bank
    costs it a third of its detection mAP); random weights and released checkpoints use it."""
    if temporal not in TEMPORAL_CHOICES:
        raise ValueError(f"temporal must be one of {TEMPORAL_CHOICES}, not {temporal!r}")
    if temporal != "auto":
        return temporal == "on"
    trained = ckpt.temporal_of_checkpoint(checkpoint) if checkpoint is not None else None
    return True if trained is None else trained


def build(config=None, checkpoint=None, device="cpu", temporal="auto") -> tuple[GUIDE, dict]:
    """The model in eval mode and its ``meta.model`` record (weights: random or checkpoint;
    ``temporal``: whether frames of a scene share the instance bank, see resolve_temporal)."""
    cfg = None
    if config is None and checkpoint is not None:
        cfg = ckpt.config_of_checkpoint(checkpoint)
    cfg = cfg or load_config(config or "tiny")
    with torch.random.fork_rng(devices=[]):  # random weights are the same in every process and run
        torch.manual_seed(0)
        model = GUIDE(cfg)
    meta = {"name": "GUIDE reference (guide_bench.model)", "config": cfg.name, "weights": "random weights",
            "checkpoint": None, "checkpoint_sha256": None}
    if checkpoint is not None:
        ckpt.load_weights(model, checkpoint)
        meta.update(weights="checkpoint", checkpoint=str(Path(checkpoint).resolve()),
                    checkpoint_sha256=sha256_file(checkpoint))
    meta["temporal"] = resolve_temporal(temporal, checkpoint)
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
def predict_scene(model: GUIDE, records, writer, protocol, gaussians: bool, device, bar=None,
                  voxels_from: str = "gaussians", temporal: bool = True) -> None:
    """Run one scene (the bank starts empty; it also resets itself on gaps > 2 s; without
    ``temporal`` every frame starts empty, so track ids are fresh every frame)."""
    model.reset_temporal()
    for rec in records:
        if not temporal:
            model.reset_temporal(keep_ids=True)
        frame = data.load_frame(rec, model.cfg.image_size)
        out = model(data.to_batch([frame], device))
        dec = postprocess.decode(out)[0]
        writer.add(rec.token, **postprocess.to_prediction(dec, protocol, model.cfg.class_names, gaussians,
                                                          voxels_from))
        if bar is not None:
            bar.update(1)


def predict(*, checkpoint=None, config=None, nusc=None, version="v1.0-trainval", split="val", infos=None,
            data_root=None, out, device="cpu", samples=None, gaussians=False, shard=(0, 1), threads=None,
            protocol=None, progress=True, scheduler=None, voxels_from="gaussians", temporal="auto") -> dict:
    """``scheduler``: a Dask scheduler address or ``local:N`` (guide_bench.core.cluster): the
    scenes run on its workers (each writes its scene's part), merged here in scene order."""
    from tqdm import tqdm

    from guide_bench.core.protocol import load_protocol
    from guide_bench.formats.predictions import PredictionWriter, read_predictions

    protocol = protocol or load_protocol()
    if threads:
        torch.set_num_threads(threads)
    model, meta = build(config, checkpoint, device, temporal)
    meta["gaussians"] = bool(gaussians)
    meta["voxels_from"] = voxels_from
    if infos:
        records = data.records_from_infos(infos, data_root)
    else:
        records = data.records_from_nusc(nusc, version, split)
    if samples is not None:
        records = records[:samples]
    scenes = scenes_of(records)[shard[0]::shard[1]]
    out = Path(out)
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    done = {p.stem for p in parts.glob("*.pkl")}
    for token in done:
        m = read_predictions(parts / f"{token}.pkl", protocol).meta.get("model") or {}
        keys = ("config", "checkpoint_sha256", "gaussians", "voxels_from", "temporal")
        if tuple(m.get(k) for k in keys) != tuple(meta[k] for k in keys):
            raise ValueError(f"{parts / (token + '.pkl')}: left by a run with another model or options; "
                             f"delete {parts} to start over")
    todo = [(s, r) for s, r in scenes if s not in done]
    n_frames = sum(len(r) for _, r in todo)
    bar = tqdm(total=n_frames, unit="frame", desc="predict", disable=not progress)
    t0, interrupted = time.perf_counter(), False
    try:
        if scheduler is not None:
            common = (str(parts), config, checkpoint, device, gaussians, protocol.to_dict(), threads, meta,
                      voxels_from)
            _predict_on_cluster(todo, scheduler, common, bar, done)
        else:
            for scene, recs in todo:
                part = PredictionWriter(parts / f"{scene}.pkl", protocol, meta={"model": meta})
                predict_scene(model, recs, part, protocol, gaussians, device, bar, voxels_from,
                              meta["temporal"])
                part.write()
                done.add(scene)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    summary = {"interrupted": interrupted, "scenes_done": len(done), "parts": str(parts),
               "scenes": len(scenes), "weights": meta["weights"], "config": meta["config"],
               "frames_per_s": n_frames / elapsed if elapsed > 0 and not interrupted else 0.0}
    if interrupted:
        return summary
    writer = PredictionWriter(out, protocol, meta={"model": meta})
    for scene, _ in scenes:
        writer.add_entries(read_predictions(parts / f"{scene}.pkl", protocol).results)
    writer.write()
    shutil.rmtree(parts, ignore_errors=True)
    summary["samples"] = len(writer.results)
    return summary


# ----------------------------------------------------------------------------- on a Dask cluster


def _predict_on_cluster(todo, scheduler: str, common: tuple, bar, done: set) -> None:
    from guide_bench.core.cluster import Shard, map_scenes  # noqa: PLC0415 (dask only with --scheduler)

    shards = [Shard(scene, recs) for scene, recs in todo]
    for i, n_frames in map_scenes(predict_scene_part, shards, scheduler=scheduler, common=common,
                                  desc="predict"):
        done.add(shards[i].name)
        bar.update(n_frames)


def predict_scene_part(records, parts_dir, config, checkpoint, device, gaussians, protocol_dict, threads,
                       meta, voxels_from="gaussians") -> int:
    """One scene on a cluster worker: write its part ``PARTS/<scene>.pkl`` (atomically) as the serial
    loop does; returns its number of frames. torch runs ``threads`` threads (default 1, what Dask
    gives a worker): its float sums depend on the thread count, so a serial run with the same
    ``--threads`` writes the same bytes."""
    from guide_bench.core.protocol import protocol_from_dict  # noqa: PLC0415
    from guide_bench.formats.predictions import PredictionWriter  # noqa: PLC0415

    torch.set_num_threads(threads or 1)
    model, own = _worker_model(config, checkpoint, device)
    if own["checkpoint_sha256"] != meta["checkpoint_sha256"] or own["config"] != meta["config"]:
        raise ValueError(f"{checkpoint}: the checkpoint or config this worker reads differs from the "
                         "client's; the workers must see the same files (docs/cluster.md)")
    protocol = protocol_from_dict(protocol_dict)
    part = PredictionWriter(Path(parts_dir) / f"{records[0].scene_token}.pkl", protocol, meta={"model": meta})
    predict_scene(model, records, part, protocol, gaussians, device, voxels_from=voxels_from,
                  temporal=meta["temporal"])
    part.write()
    return len(records)


@functools.lru_cache(maxsize=1)
def _worker_model(config, checkpoint, device):
    """The model, built once per worker process (each scene resets its instance bank)."""
    return build(config, checkpoint, device)
