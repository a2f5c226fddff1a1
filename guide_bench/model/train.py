"""Training loop of the GUIDE reference model (``guide-bench train``; docs/model.md).

Deterministic on CPU for a given seed, whatever the number of processes: step s uses the
global micro-batches ``[s * G, (s + 1) * G)`` of a per-epoch seeded permutation of the
clips (G = micro-batches per step), micro-batch j runs on rank ``j % world`` with the torch RNG
seeded from ``(seed, s, j)``, and every loss term is normalised within its micro-batch, so the
averaged gradient of ``world`` DDP processes equals that of one process accumulating the
same G micro-batches. ``--resume`` restores weights, optimizer, scheduler and RNG from the
latest checkpoint and truncates the CSV log to it: a resumed run logs the same numbers as an
uninterrupted one.

Run directory: ``train_log.csv`` (one row per step: lr, grad norm, every loss term),
``loss_curve.png``, ``checkpoints/step_NNNNNN/{model.safetensors, state.pt, meta.json}``,
``checkpoints/latest.json``, ``run.json`` (the options).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import signal
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write
from guide_bench.core.protocol import Protocol
from guide_bench.model import build_model
from guide_bench.model.checkpoint import (
    latest_checkpoint,
    load_weights,
    read_training_state,
    remove_stale_temps,
    save_run_checkpoint,
)
from guide_bench.model.data import to_batch
from guide_bench.model.distributed import all_mean, barrier, init_distributed, rank_world
from guide_bench.model.losses import LossWeights, guide_loss
from guide_bench.model.threads import check_threads, default_threads, local_processes, use_threads
from guide_bench.model.train_data import TrainCache, clips, kmeans_anchors
from guide_bench.model.train_log import CsvLog, plot_curve

__all__ = ["TrainOptions", "TrainingDiverged", "train", "latest_checkpoint", "build_model", "clip_loss",
           "init_for_training"]

log = logging.getLogger(__name__)


class TrainingDiverged(RuntimeError):
    """A non-finite loss: names the step and the term."""


@dataclass
class TrainOptions:
    cache: str
    out: str
    config: str = "tiny"
    steps: int = 1000
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup: int = 100
    min_lr_ratio: float = 0.05
    grad_clip: float = 10.0
    batch_size: int = 1  # clips per micro-batch
    accum: int = 1  # micro-batches per rank per step
    clip_len: int = 1  # frames per clip (> 1: temporal bank)
    seed: int = 0
    ckpt_every: int = 100
    keep_ckpts: int = 3
    voxel_loss_from: int = 0  # step from which the voxel loss is on
    depth_loss: bool = True
    threads: int | None = None  # CPU threads (None: a resumed run's count, else threads.default_threads)
    progress: bool = True
    init_from: str | None = None  # a checkpoint to start the weights from
    samples: int | None = None  # only the first N samples of the cache (scene order): overfit runs
    extra: dict = field(default_factory=dict)


def check_options(opts: TrainOptions) -> None:
    """One line for a numeric option out of range (the command's argparse checks the same)."""
    at_least = {"steps": 1, "warmup": 0, "batch_size": 1, "accum": 1, "clip_len": 1, "seed": 0,
                "ckpt_every": 1, "keep_ckpts": 0, "voxel_loss_from": 0}
    for name, lo in at_least.items():
        v = getattr(opts, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise UserError(f"--{name.replace('_', '-')} must be an integer >= {lo}, got {v!r}")
    if opts.samples is not None and (not isinstance(opts.samples, int) or opts.samples < 1):
        raise UserError(f"--samples must be an integer >= 1, got {opts.samples!r}")
    for name in ("lr", "grad_clip", "weight_decay", "min_lr_ratio"):
        v = float(getattr(opts, name))
        if not math.isfinite(v) or v < 0 or (v == 0 and name in ("lr", "grad_clip")):
            raise UserError(f"--{name.replace('_', '-')} must be a finite number "
                             f"{'>= 0' if name in ('weight_decay', 'min_lr_ratio') else '> 0'}, got {v!r}")
    check_threads(opts.threads or None)


def recorded_threads(checkpoint_dir: Path | None) -> int | None:
    """The thread count a checkpoint's run trained with (its meta.json options), else None."""
    if checkpoint_dir is None:
        return None
    try:
        n = json.loads((checkpoint_dir / "meta.json").read_text())["options"]["threads"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return n if isinstance(n, int) and not isinstance(n, bool) and n >= 1 else None


# ---------------------------------------------------------------- model plumbing


def init_for_training(model) -> None:
    """The init of docs/model.md, "What a step computes" (the network's constructors keep torch
    defaults): xavier_uniform
    on every >1-d parameter of the head's non-refine layers (not the sparse conv, whose 5-d
    kernel has its own fan), DFG ``weights_fc`` zero, classifier biases -log(99) (p = 0.01)."""
    head = getattr(getattr(model, "head", None), "det_head", None)
    if head is None:
        return
    for op, layer in zip(head.operation_order, head.layers):
        if layer is None or op.startswith("refine") or op == "sparse_conv":
            continue
        for p in layer.parameters():
            if p.dim() > 1 and p.requires_grad:
                torch.nn.init.xavier_uniform_(p)
    for name, mod in model.named_modules():
        if name.endswith("weights_fc") and isinstance(mod, torch.nn.Linear):
            torch.nn.init.zeros_(mod.weight)
            torch.nn.init.zeros_(mod.bias)
        if name.endswith("cls_layers") and isinstance(mod, torch.nn.Sequential):
            last = [m for m in mod if isinstance(m, torch.nn.Linear)][-1]
            torch.nn.init.constant_(last.bias, -math.log(99.0))


def set_anchors(model, anchors: np.ndarray) -> bool:
    """Copy k-means anchors into the instance bank's ``anchor`` parameter (first match)."""
    a = torch.as_tensor(anchors, dtype=torch.float32)
    for name, p in model.named_parameters():
        if name.split(".")[-1] == "anchor" and tuple(p.shape) == tuple(a.shape):
            with torch.no_grad():
                p.copy_(a)
            return True
    return False


def reset_bank(model) -> None:
    m = model.module if hasattr(model, "module") else model
    if hasattr(m, "reset_temporal"):
        m.reset_temporal()


def gt_tensors(frame: dict) -> dict:
    g = frame["gt"]
    return {"labels": torch.as_tensor(g.labels, dtype=torch.long),
            "targets": torch.as_tensor(g.targets, dtype=torch.float32),
            "vox_origin": torch.as_tensor(g.vox_origin), "vox_target": torch.as_tensor(g.vox_target),
            "vox_mask": torch.as_tensor(g.vox_mask)}


# ---------------------------------------------------------------- schedule and data order


def lr_lambda(step: int, opts: TrainOptions) -> float:
    """Linear warm-up to 1, then cosine to min_lr_ratio at opts.steps."""
    if step < opts.warmup:
        return (step + 1) / opts.warmup
    t = min((step - opts.warmup) / max(opts.steps - opts.warmup, 1), 1.0)
    return opts.min_lr_ratio + (1 - opts.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))


class ClipOrder:
    """Global micro-batch j of step s: clips of a seeded permutation per epoch."""

    def __init__(self, all_clips: list[list[int]], batch_size: int, seed: int):
        if not all_clips:
            raise UserError("no training clips (is the cache empty?)")
        self.clips, self.bs, self.seed = all_clips, batch_size, seed
        self._perm: dict[int, np.ndarray] = {}

    def _epoch(self, e: int) -> np.ndarray:
        if e not in self._perm:
            self._perm = {e: np.random.default_rng([self.seed, e]).permutation(len(self.clips))}
        return self._perm[e]

    def micro_batch(self, index: int) -> list[list[int]]:
        out = []
        for t in range(index * self.bs, (index + 1) * self.bs):
            e, k = divmod(t, len(self.clips))
            out.append(self.clips[int(self._epoch(e)[k])])
        return out


# ---------------------------------------------------------------- the loop


def train(opts: TrainOptions, protocol: Protocol, model_factory=None, on_step=None, config=None) -> dict:
    """Run (or resume, when ``opts.extra['resume']``) a training run; returns a summary."""
    from tqdm import tqdm  # noqa: PLC0415

    check_options(opts)
    distributed = init_distributed()
    rank, world = rank_world()
    run = Path(opts.out)
    run.mkdir(parents=True, exist_ok=True)
    if rank == 0:
        for p in remove_stale_temps(run):
            log.info("removed %s (left by a killed run)", p)
    resume = bool(opts.extra.get("resume"))
    ck = latest_checkpoint(run) if resume else None
    opts = replace(opts, threads=opts.threads or recorded_threads(ck) or default_threads(local_processes()))
    use_threads(opts.threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    if config is None:
        from guide_bench.model.config import load_config  # noqa: PLC0415

        config = load_config(opts.config)
    cache = TrainCache(opts.cache)
    all_clips = clips(cache.scene, cache.meta["timestamp"], opts.clip_len)
    if opts.samples:
        first = set(np.lexsort((cache.meta["timestamp"], cache.scene))[:opts.samples].tolist())
        all_clips = [c for c in all_clips if set(c) <= first]
    if opts.clip_len > 1:
        all_clips = [c for c in all_clips if len(c) == opts.clip_len] or all_clips
    order = ClipOrder(all_clips, opts.batch_size, opts.seed)
    micro_per_step = opts.accum * world

    torch.manual_seed(opts.seed)
    model = (model_factory or build_model)(config)
    init_for_training(model)
    centres = cache.meta["gt_targets"][:, :3]
    n_anchor = getattr(config, "num_queries", None)
    if n_anchor and len(centres):
        set_anchors(model, kmeans_anchors(centres, n_anchor, seed=opts.seed))
    if opts.init_from:
        load_weights(model, Path(opts.init_from) / "model.safetensors"
                     if Path(opts.init_from).is_dir() else Path(opts.init_from))
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=opts.lr, weight_decay=opts.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_lambda(s, opts))
    start = 0
    if ck is not None:
        start = _resume(ck, model, opt, sched, opts.steps)
        if rank == 0:
            log.info("resumed from %s (step %d)", ck, start)
    elif resume and rank == 0:
        log.info("no checkpoint in %s: starting from step 0", run)
    # find_unused_parameters: a single-frame step leaves the temporal-only parameters without a gradient
    ddp_model = (torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
                 if distributed else model)
    csv_log = CsvLog(run / "train_log.csv", start if ck is not None else None) if rank == 0 else None
    if rank == 0:
        with atomic_write(run / "run.json", "w") as f:
            json.dump({"options": asdict(opts), "world_size": world, "n_clips": len(all_clips),
                       "n_samples": len(cache)}, f, indent=1)
    if rank == 0 and start == opts.steps:  # resumed after the final checkpoint: its plot may be missing
        plot_curve(run / "train_log.csv", run / "loss_curve.png")
    w = LossWeights()
    bar = tqdm(total=opts.steps, initial=start, desc="train", unit="step",
               disable=not (opts.progress and rank == 0), dynamic_ncols=True)
    t_last, last_good = time.perf_counter(), start
    summary = {"start_step": start}
    try:
        for step in range(start, opts.steps):
            opt.zero_grad(set_to_none=True)
            mine = [j for j in range(micro_per_step) if j % world == rank]
            sums: dict[str, float] = {}
            for n_done, j in enumerate(mine):
                torch.manual_seed(hash_seed(opts.seed, step, j))
                mb = order.micro_batch(step * micro_per_step + j)
                last = n_done == len(mine) - 1
                ctx = ddp_model.no_sync() if distributed and not last else _null()
                with ctx:
                    terms = clip_loss(ddp_model, cache, mb, protocol, config, w,
                                      use_voxel=step >= opts.voxel_loss_from, use_depth=opts.depth_loss,
                                      tag=f"#{step}.{j}")
                    bad = [k for k, v in terms.items() if not torch.isfinite(v).all()]
                    if bad:
                        raise TrainingDiverged(f"step {step + 1}: loss term {bad[0]} is "
                                               f"{terms[bad[0]].item()} (micro-batch {j}); the last good "
                                               f"checkpoint is step {last_good}")
                    (terms["total"] / micro_per_step * world).backward()
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach()) / len(mine)
            gnorm = float(torch.nn.utils.clip_grad_norm_(params, opts.grad_clip))
            if not math.isfinite(gnorm):
                raise TrainingDiverged(f"step {step + 1}: gradient norm is {gnorm}; the last good "
                                       f"checkpoint is step {last_good}")
            lr = opt.param_groups[0]["lr"]
            opt.step()
            sched.step()
            keys = sorted(sums)
            vals = all_mean(np.array([sums[k] for k in keys]))
            row_terms = dict(zip(keys, vals.tolist()))
            now = time.perf_counter()
            sps = 1.0 / max(now - t_last, 1e-9)
            t_last = now
            if rank == 0:
                row = {"step": step + 1, "lr": lr, "grad_norm": gnorm, "steps_per_s": sps,
                       **{k: row_terms[k] for k in keys if k != "total"}, "total": row_terms["total"]}
                csv_log.add(row)
                bar.set_postfix(loss=f"{row_terms['total']:.3f}", sps=f"{sps:.2f}")
                bar.update(1)
            if on_step is not None:
                on_step(step + 1, row_terms)
            if (step + 1) % opts.ckpt_every == 0 or step + 1 == opts.steps:
                with _sigint_deferred(final=step + 1 == opts.steps):  # a checkpoint is written whole
                    if rank == 0:
                        _save(run, step + 1, model, opt, sched, opts, config)
                        plot_curve(run / "train_log.csv", run / "loss_curve.png")
                    last_good = step + 1
                    barrier()
    finally:
        bar.close()
    summary.update({"end_step": opts.steps, "run": str(run)})
    return summary


def _resume(ck: Path, model, opt, sched, steps: int) -> int:
    """Load a run checkpoint's weights, optimizer, scheduler and RNG; returns its step."""
    state = read_training_state(ck)
    start = state["step"]
    if start > steps:
        raise UserError(f"{ck}: the run is at step {start}, beyond --steps {steps}")
    load_weights(model, ck / "model.safetensors")
    try:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        raise UserError(f"{ck / 'state.pt'}: does not fit this model and optimizer ({e})") from None
    return start


def _save(run: Path, step: int, model, opt, sched, opts: TrainOptions, config) -> Path:
    # clip_len tells predict whether the temporal bank was trained (checkpoint.temporal_of_checkpoint)
    training = {"step": step, "config": opts.config, "clip_len": opts.clip_len,
                "class_names": list(getattr(config, "class_names", []))}
    state = {"optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "step": step,
             "torch_rng": torch.get_rng_state()}
    return save_run_checkpoint(run, step, model, state, {"training": training,
                                                         "record": {**training, "options": _record(opts)}},
                               opts.keep_ckpts)


def _record(opts: TrainOptions) -> dict:
    """The options as meta.json records them: without ``resume``, so a resumed run's checkpoints
    are byte for byte an uninterrupted run's."""
    d = asdict(opts)
    d["extra"] = {k: v for k, v in d["extra"].items() if k != "resume"}
    return d


@contextlib.contextmanager
def _sigint_deferred(final: bool):
    """Ctrl-C inside the block takes effect at its end, so a checkpoint is never cut short;
    after the final checkpoint the run is complete, and the interrupt is only logged."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    previous = signal.signal(signal.SIGINT, lambda *_: got.append(True))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if got and not final:
        raise KeyboardInterrupt
    if got:
        log.info("Ctrl-C after the final checkpoint was written: the run is complete")


def hash_seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint32)[0])


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def clip_loss(model, cache: TrainCache, micro_batch: list[list[int]], protocol, config, w: LossWeights,
              use_voxel: bool = True, use_depth: bool = True, tag: str = "") -> dict:
    """Loss terms of one micro-batch of clips (B clips in lockstep, frame by frame; the bank
    is reset at the start of each clip), averaged over the clip's frames."""
    reset_bank(model)
    n_frames = min(len(c) for c in micro_batch)
    total: dict[str, torch.Tensor] = {}
    for t in range(n_frames):
        frames = [cache.frame(c[t]) for c in micro_batch]
        batch = to_batch(frames, scene_suffix=tag)
        out = model(batch)
        gts = [gt_tensors(f) for f in frames]
        depth_target = torch.from_numpy(np.stack([f["depth"] for f in frames])) if use_depth else None
        terms = guide_loss(out, gts, protocol, depth_target, w, use_voxel=use_voxel)
        for k, v in terms.items():
            total[k] = total.get(k, 0.0) + v / n_frames
    return total
