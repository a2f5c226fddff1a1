"""``guide-bench train``: train the reference GUIDE model (docs/model.md, section Training)."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from pathlib import Path

from guide_bench.commands.arguments import at_least, number_in
from guide_bench.core.errors import UserError

HELP = "train the reference GUIDE model on a nuScenes(-like) dataset (needs the model extra: torch)"
DESCRIPTION = """\
Trains the GUIDE reference model with the paper's losses (Hungarian matching per decoder
layer, focal classification, L1 regression, centerness, yawness, the voxel focal loss through a
differentiable splat, dense depth from the lidar), k-means anchors from the train GT, AdamW with
warm-up and cosine decay. The first run of a split builds a training cache (images decoded and
resized once, lidar depth, GT in model coordinates); later runs reuse it.

Deterministic on CPU for a seed; --resume continues from the latest checkpoint to the same
numbers as an uninterrupted run. Under torchrun it trains with DistributedDataParallel (gloo
on CPU, nccl on GPUs); the global batch is batch-size x accum x processes.

examples:
  guide-bench build-gt --nusc D --occ3d D/gts --out D/gt --split train
  guide-bench train --config tiny --nusc D --split train --gt D/gt --out runs/tiny --steps 4000
  guide-bench train --config tiny --nusc D --split train --gt D/gt --out runs/tiny --resume
  torchrun --nproc_per_node 2 -m guide_bench train --config tiny --nusc D --gt D/gt --out runs/ddp
"""


def add_arguments(parser) -> None:
    parser.add_argument("--config", default="tiny", help="model config name or JSON path (default tiny)")
    parser.add_argument("--nusc", required=True, help="nuScenes(-like) root (tables, samples/, sweeps/)")
    parser.add_argument("--split", default="train", help="split to train on (default train)")
    parser.add_argument("--infos", default=None,
                        help="mmdet3d infos .pkl of the split (default NUSC/nuscenes_infos_SPLIT.pkl)")
    parser.add_argument("--gt", default=None,
                        help="build-gt output (dir or gt_store_SPLIT.npz) for the voxel loss; "
                        "without it the voxel loss is off")
    parser.add_argument("--out", required=True, help="run directory (log, curves, checkpoints)")
    parser.add_argument("--cache", default=None, help="training cache directory (default OUT/cache)")
    parser.add_argument("--steps", type=at_least(1), default=4000, help="optimizer steps (default 4000)")
    parser.add_argument("--lr", type=number_in(0, lo_open=True), default=2e-4,
                        help="peak learning rate (default 2e-4)")
    parser.add_argument("--warmup", type=at_least(0), default=200, help="warm-up steps (default 200)")
    parser.add_argument("--weight-decay", type=number_in(0), default=0.01)
    parser.add_argument("--grad-clip", type=number_in(0, lo_open=True), default=10.0)
    parser.add_argument("--batch-size", type=at_least(1), default=1, help="clips per micro-batch (default 1)")
    parser.add_argument("--accum", type=at_least(1), default=1, help="micro-batches per process per step")
    parser.add_argument("--clip-len", type=at_least(1), default=1,
                        help="frames per clip; > 1 trains the temporal instance bank (default 1)")
    parser.add_argument("--voxel-loss-from", type=at_least(0), default=0,
                        help="step the voxel loss starts at")
    parser.add_argument("--no-depth-loss", action="store_true", help="no dense depth supervision")
    parser.add_argument("--seed", type=at_least(0), default=0)
    parser.add_argument("--ckpt-every", type=at_least(1), default=100, help="checkpoint every N steps")
    parser.add_argument("--keep-ckpts", type=at_least(0), default=5,
                        help="checkpoints kept (default 5; 0: all)")
    parser.add_argument("--threads", type=at_least(1), default=None, metavar="N",
                        help="CPU threads per process (default: the free CPUs shared among the local "
                             "processes; --resume keeps the run's count; docs/model.md)")
    parser.add_argument("--init-from", default=None, help="start from these weights (a checkpoint)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT's latest checkpoint")
    parser.add_argument("--samples", type=at_least(1), default=None,
                        help="train on the first N samples only (scene order), e.g. an overfit check")
    parser.add_argument("--cache-only", action="store_true", help="build the training cache and stop")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from guide_bench.model import threads  # noqa: PLC0415

    threads.prepare()  # before torch loads its OpenMP runtime
    try:
        import torch  # noqa: F401, PLC0415
    except ImportError:
        raise UserError("train needs torch: pip install -e '.[model]' (from the clone)") from None
    from guide_bench.core.outdir import own_out_dir  # noqa: PLC0415
    from guide_bench.model.config import load_config  # noqa: PLC0415
    from guide_bench.model.distributed import rank_world  # noqa: PLC0415

    rank, _ = rank_world()
    config = load_config(args.config)
    if not Path(args.nusc).is_dir():
        raise FileNotFoundError(f"--nusc {args.nusc}: not a directory")
    # one training run per run directory (rank 0 writes it; a second run is refused in one line)
    with own_out_dir(args.out, "train") if rank == 0 else contextlib.nullcontext():
        return _train(args, config, rank)


def _train(args, config, rank: int) -> int:
    from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol  # noqa: PLC0415
    from guide_bench.formats.gt_store import resolve_store_path  # noqa: PLC0415
    from guide_bench.model import train as T  # noqa: PLC0415
    from guide_bench.model.distributed import wait_for_file  # noqa: PLC0415
    from guide_bench.model.train_data import ensure_cache  # noqa: PLC0415

    protocol = load_protocol(DEFAULT_PROTOCOL)  # the model's classes and grid
    out, nusc = Path(args.out), Path(args.nusc)
    cache_dir = Path(args.cache) if args.cache else out / "cache"
    infos = Path(args.infos) if args.infos else nusc / f"nuscenes_infos_{args.split}.pkl"
    gt = resolve_store_path(args.gt, args.split) if args.gt else None
    if rank == 0:
        ensure_cache(cache_dir, nusc, infos, args.split, gt, config, protocol, progress=not args.no_progress)
    wait_for_file(cache_dir / "manifest.json")
    if args.cache_only:
        print(f"training cache: {cache_dir}")
        return 0
    if args.gt is None and rank == 0:
        logging.getLogger(__name__).warning("no --gt: training without the voxel loss")
    opts = T.TrainOptions(
        cache=str(cache_dir), out=str(out), config=args.config, steps=args.steps, lr=args.lr,
        weight_decay=args.weight_decay, warmup=args.warmup, grad_clip=args.grad_clip,
        batch_size=args.batch_size, accum=args.accum, clip_len=args.clip_len, seed=args.seed,
        ckpt_every=args.ckpt_every, keep_ckpts=args.keep_ckpts,
        voxel_loss_from=args.voxel_loss_from if args.gt else 10**12, depth_loss=not args.no_depth_loss,
        threads=args.threads, progress=not args.no_progress, init_from=args.init_from,
        samples=args.samples, extra={"resume": args.resume})
    try:
        summary = T.train(opts, protocol, config=config)
    except T.TrainingDiverged as e:
        print(f"guide-bench train: stopped: {e}")
        return 3
    except KeyboardInterrupt:
        try:
            ck = T.latest_checkpoint(out)
        except ValueError:
            ck = None
        print(f"guide-bench train: interrupted; latest checkpoint {ck} (continue with --resume)")
        return 130
    if rank == 0:
        # the run is complete: a Ctrl-C now must not turn the report into "interrupted" (exit 130)
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
        try:
            print(f"trained steps {summary['start_step']}..{summary['end_step']}: {out}")
            print(f"  log {out / 'train_log.csv'}, curve {out / 'loss_curve.png'}, "
                  f"checkpoint {T.latest_checkpoint(out)}")
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
    return 0


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()
