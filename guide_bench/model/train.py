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

import csv
import json
import logging
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from guide_bench.core.fileio import atomic_write
from guide_bench.core.protocol import load_protocol
from guide_bench.model.losses import LossWeights, guide_loss
from guide_bench.model.threads import check_threads, default_threads, local_processes, use_threads
from guide_bench.model.train_data import TrainCache, clips, kmeans_anchors

log = logging.getLogger(__name__)

IMAGENET_MEAN = (123.675, 116.28, 103.53)
IMAGENET_STD = (58.395, 57.12, 57.375)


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
            raise ValueError(f"--{name.replace('_', '-')} must be a whole number >= {lo}, got {v!r}")
    if opts.samples is not None and (not isinstance(opts.samples, int) or opts.samples < 1):
        raise ValueError(f"--samples must be a whole number >= 1, got {opts.samples!r}")
    for name in ("lr", "grad_clip", "weight_decay", "min_lr_ratio"):
        v = float(getattr(opts, name))
        if not math.isfinite(v) or v < 0 or (v == 0 and name in ("lr", "grad_clip")):
            raise ValueError(f"--{name.replace('_', '-')} must be a finite number "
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


def build_model(config):
    from guide_bench.model.guide import GUIDE  # noqa: PLC0415

    return GUIDE(config)


def init_for_training(model) -> None:
    """MODEL.md section 4's init (the network's constructors keep torch defaults): xavier_uniform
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


def to_batch(frames: list[dict], scene_suffix: str = "") -> dict:
    """Model batch (MODEL_CONTRACT.md) from cache frames; images normalised here."""
    img = torch.from_numpy(np.stack([f["img"] for f in frames])).float()  # B, 6, H, W, 3
    mean = torch.tensor(IMAGENET_MEAN).view(1, 1, 1, 1, 3)
    std = torch.tensor(IMAGENET_STD).view(1, 1, 1, 1, 3)
    img = ((img - mean) / std).permute(0, 1, 4, 2, 3).contiguous()
    tg64 = torch.from_numpy(np.stack([f["T_global"] for f in frames]).astype(np.float64))
    return {"img": img,
            "projection_mat": torch.from_numpy(np.stack([f["projection_mat"] for f in frames])).float(),
            "image_wh": torch.from_numpy(np.stack([f["image_wh"] for f in frames])).float(),
            "T_global": tg64.float(), "T_global_inv": torch.linalg.inv(tg64).float(),
            "timestamp": torch.from_numpy(np.array([f["timestamp"] for f in frames], dtype=np.float64)),
            "scene": [f["scene_token"] + scene_suffix for f in frames]}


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
            raise ValueError("no training clips (is the cache empty?)")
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


# ---------------------------------------------------------------- distributed


def dist_info() -> tuple[int, int]:
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def init_distributed() -> bool:
    """Join the torchrun group when WORLD_SIZE > 1 (gloo on CPU, nccl on GPUs)."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return False
    if not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    return True


def all_mean(values: np.ndarray) -> np.ndarray:
    rank, world = dist_info()
    if world == 1:
        return values
    t = torch.as_tensor(values, dtype=torch.float64)
    torch.distributed.all_reduce(t)
    return (t / world).numpy()


# ---------------------------------------------------------------- checkpoints


def save_checkpoint(run: Path, step: int, model, opt, sched, opts: TrainOptions, config_name: str,
                    extra_meta: dict | None = None) -> Path:
    """checkpoints/step_NNNNNN (weights + state), written in a temp dir and renamed, then
    latest.json updated atomically; keeps the last ``keep_ckpts``."""
    from safetensors.torch import save_file  # noqa: PLC0415

    m = model.module if hasattr(model, "module") else model
    root = run / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    name = f"step_{step:06d}"
    tmp = root / f".tmp_{name}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    # clip_len tells predict whether the temporal bank was trained (checkpoint.temporal_of_checkpoint)
    meta = {"step": step, "config": config_name, "clip_len": opts.clip_len, **(extra_meta or {})}
    save_file({k: v.detach().contiguous() for k, v in m.state_dict().items()}, str(tmp / "model.safetensors"),
              metadata=weights_metadata(m, meta))
    torch.save({"optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "step": step,
                "torch_rng": torch.get_rng_state()}, tmp / "state.pt")
    (tmp / "meta.json").write_text(json.dumps({**meta, "options": asdict(opts)}, indent=1))
    final = root / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    with atomic_write(root / "latest.json", "w") as f:
        json.dump({"step": step, "dir": name}, f)
    kept = sorted(p for p in root.glob("step_*") if p.is_dir())
    for old in kept[:-opts.keep_ckpts] if opts.keep_ckpts > 0 else []:
        if old.name != name and not (old / "keep").exists():
            shutil.rmtree(old, ignore_errors=True)
    return final


def weights_metadata(model, extra: dict) -> dict:
    """safetensors metadata as ``guide_bench.model.checkpoint`` writes it (format, config, class
    names), so ``predict --checkpoint RUN/checkpoints/step_N/model.safetensors`` reads the config."""
    meta = {"training": json.dumps(extra)}
    cfg = getattr(model, "cfg", None)
    if cfg is not None and hasattr(cfg, "to_dict"):
        meta.update({"format": "guide-bench-model", "config": json.dumps(cfg.to_dict()),
                     "class_names": json.dumps(list(cfg.class_names))})
    return meta


def latest_checkpoint(run: Path) -> Path | None:
    p = run / "checkpoints" / "latest.json"
    if not p.exists():
        return None
    d = run / "checkpoints" / json.loads(p.read_text())["dir"]
    return d if (d / "model.safetensors").exists() else None


def load_weights(model, path: Path, strict: bool = True) -> None:
    from safetensors.torch import load_file  # noqa: PLC0415

    sd = load_file(str(path))
    m = model.module if hasattr(model, "module") else model
    m.load_state_dict(sd, strict=strict)


# ---------------------------------------------------------------- the loop


class CsvLog:
    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        self.rows: list[dict] = []
        if resume_step is not None and path.exists():
            with open(path, newline="") as f:
                self.rows = [r for r in csv.DictReader(f) if int(r["step"]) <= resume_step]
        self.fields: list[str] | None = list(self.rows[0].keys()) if self.rows else None
        self._rewrite()

    def _rewrite(self):
        with atomic_write(self.path, "w") as f:
            if self.fields:
                w = csv.DictWriter(f, fieldnames=self.fields)
                w.writeheader()
                w.writerows(self.rows)

    def add(self, row: dict) -> None:
        row = {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
        if self.fields is None:
            self.fields = list(row.keys())
            self.rows.append(row)
            self._rewrite()
            return
        self.rows.append(row)
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)


def plot_curve(csv_path: Path, png: Path) -> None:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = np.array([int(r["step"]) for r in rows])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    groups = {}
    for k in rows[0]:
        if k in ("step", "lr", "grad_norm", "time", "steps_per_s"):
            continue
        base = k.rsplit("_", 1)[0] if k[-1].isdigit() else k
        groups.setdefault(base, []).append(k)
    for base, keys in groups.items():
        v = np.array([[float(r[k]) for k in keys] for r in rows]).sum(1)
        win = max(1, len(v) // 50)
        sm = np.convolve(v, np.ones(win) / win, mode="valid")
        (ax[0] if base == "total" else ax[1]).plot(steps[win - 1:], sm, label=base)
    ax[0].set_title("total loss (moving mean)")
    ax[1].set_title("terms (summed over layers)")
    ax[1].set_yscale("log")
    for a in ax:
        a.set_xlabel("step")
        a.legend(fontsize=7)
    fig.tight_layout()
    with atomic_write(png, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)


def train(opts: TrainOptions, model_factory=None, on_step=None, config=None) -> dict:
    """Run (or resume, when ``opts.extra['resume']``) a training run; returns a summary."""
    from tqdm import tqdm  # noqa: PLC0415

    check_options(opts)
    distributed = init_distributed()
    rank, world = dist_info()
    run = Path(opts.out)
    run.mkdir(parents=True, exist_ok=True)
    resume = bool(opts.extra.get("resume"))
    ck = latest_checkpoint(run) if resume else None
    opts = replace(opts, threads=opts.threads or recorded_threads(ck) or default_threads(local_processes()))
    use_threads(opts.threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    if config is None:
        from guide_bench.model.config import load_config  # noqa: PLC0415

        config = load_config(opts.config)
    cache = TrainCache(opts.cache)
    protocol = load_protocol()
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
        load_weights(model, ck / "model.safetensors")
        state = torch.load(ck / "state.pt", weights_only=True)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        start = int(state["step"])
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
                if rank == 0:
                    save_checkpoint(run, step + 1, model, opt, sched, opts, opts.config,
                                    {"class_names": list(getattr(config, "class_names", []))})
                    plot_curve(run / "train_log.csv", run / "loss_curve.png")
                last_good = step + 1
                if distributed:
                    torch.distributed.barrier()
    finally:
        bar.close()
    summary.update({"end_step": opts.steps, "run": str(run)})
    return summary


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
        terms = guide_loss(out, gts, protocol.grid, len(protocol.detection_classes), depth_target, w,
                           use_voxel=use_voxel)
        for k, v in terms.items():
            total[k] = total.get(k, 0.0) + v / n_frames
    return total
