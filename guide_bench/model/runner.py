"""The loop behind ``guide-bench predict``: scenes in timestamp order, resumable by scene."""

from __future__ import annotations

import logging
import shutil
import time
from pathlib import Path

import torch

from guide_bench.fileio import sha256_file
from guide_bench.model import checkpoint as ckpt
from guide_bench.model import data, postprocess
from guide_bench.model.config import load_config
from guide_bench.model.guide import GUIDE

log = logging.getLogger(__name__)


def build(config=None, checkpoint=None, device="cpu") -> tuple[GUIDE, dict]:
    """The model in eval mode and its ``meta.model`` record (weights: random or checkpoint)."""
    cfg = None
    if config is None and checkpoint is not None:
        cfg = ckpt.config_of_checkpoint(checkpoint)
    cfg = cfg or load_config(config or "tiny")
    model = GUIDE(cfg)
    meta = {"name": "GUIDE reference (guide_bench.model)", "config": cfg.name, "weights": "random weights",
            "checkpoint": None, "checkpoint_sha256": None}
    if checkpoint is not None:
        ckpt.load_weights(model, checkpoint)
        meta.update(weights="checkpoint", checkpoint=str(Path(checkpoint).resolve()),
                    checkpoint_sha256=sha256_file(checkpoint))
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
                  voxels_from: str = "gaussians") -> None:
    """Run one scene (the bank starts empty; it also resets itself on gaps > 2 s)."""
    model.reset_temporal()
    for rec in records:
        frame = data.load_frame(rec, model.cfg.image_size)
        out = model(data.to_batch([frame], device))
        dec = postprocess.decode(out)[0]
        writer.add(rec.token, **postprocess.to_prediction(dec, protocol, model.cfg.class_names, gaussians,
                                                          voxels_from))
        if bar is not None:
            bar.update(1)


def predict(*, checkpoint=None, config=None, nusc=None, version="v1.0-trainval", split="val", infos=None,
            data_root=None, out, device="cpu", samples=None, gaussians=False, shard=(0, 1), threads=None,
            protocol=None, progress=True, voxels_from="gaussians") -> dict:
    from tqdm import tqdm

    from guide_bench.predictions import PredictionWriter, read_predictions
    from guide_bench.protocol import load_protocol

    protocol = protocol or load_protocol()
    if threads:
        torch.set_num_threads(threads)
    model, meta = build(config, checkpoint, device)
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
        if (m.get("config"), m.get("checkpoint_sha256"), m.get("gaussians"), m.get("voxels_from")) != \
                (meta["config"], meta["checkpoint_sha256"], meta["gaussians"], meta["voxels_from"]):
            raise ValueError(f"{parts / (token + '.pkl')}: left by a run with another model or options; "
                             f"delete {parts} to start over")
    todo = [(s, r) for s, r in scenes if s not in done]
    n_frames = sum(len(r) for _, r in todo)
    bar = tqdm(total=n_frames, unit="frame", desc="predict", disable=not progress)
    t0, interrupted = time.perf_counter(), False
    try:
        for scene, recs in todo:
            part = PredictionWriter(parts / f"{scene}.pkl", protocol, meta={"model": meta})
            extra = {} if voxels_from == "gaussians" else {"voxels_from": voxels_from}
            predict_scene(model, recs, part, protocol, gaussians, device, bar, **extra)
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
