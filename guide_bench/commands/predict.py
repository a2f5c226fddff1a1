"""``guide-bench predict``: run the reference GUIDE model on camera images -> prediction file."""

from __future__ import annotations

from guide_bench.commands.arguments import at_least, number_in
from guide_bench.core.errors import UserError

HELP = "run the reference GUIDE model (torch) on a nuScenes split and write a prediction file"
DESCRIPTION = """\
Run the bundled GUIDE model (docs/model.md) over the camera images of a nuScenes split, scene
by scene in timestamp order (the instance bank resets at a scene change or a gap > 2 s), and
write a guide-bench prediction file: instance voxels from the guide-cuda splat, boxes with
velocities, scores, cls_scores and track ids; with --gaussians also the raw Gaussians (then
`score --splat exact|guide-cuda --voxel-size 0.2` voxelizes those).

Without --checkpoint the shipped guide-tiny-synth weights are used (the tiny model trained on
the synthetic train scenes; docs/model.md); another --config needs --checkpoint FILE;
--random-weights runs the untrained model and the file says so (meta.model.weights); `score`
and `report` repeat it. --voxels-from boxes
voxelises the model's boxes instead of splatting its Gaussians (same weights); --boxes-out FILE
writes that file too from the same forward pass. --temporal auto (default) shares the instance
bank between frames only for checkpoints trained with it (train --clip-len > 1). --quirks
release keeps the released code's bugs (the default for a released .pth), fixed the intended
behaviour (the default otherwise). Needs the `model` extra (torch, safetensors).

Finished scenes are kept in OUT.parts/ and skipped on a re-run (resume after Ctrl-C); the
parts are merged into OUT at the end. --shard i/n runs scenes i, i+n, ... (0 <= i < n) so
several machines share a split; combine their files with --merge.

Examples:
  guide-bench predict --nusc data/mini --split val --out preds.pkl
  guide-bench predict --nusc data/mini --split val --out gs.pkl --boxes-out boxes.pkl
  guide-bench predict --random-weights --config tiny --nusc data/mini --split val --out untrained.pkl
  guide-bench predict --checkpoint guide_gs32.pth --config official --nusc /data/nuscenes \\
      --version v1.0-trainval --split val --out preds.pkl --shard 0/4
  guide-bench predict --merge preds.0.pkl preds.1.pkl preds.2.pkl preds.3.pkl --out preds.pkl
"""

def add_arguments(parser) -> None:
    parser.add_argument("--checkpoint", metavar="FILE",
                        help=".pth (released, mmcv) or .safetensors (own); default the shipped "
                             "guide-tiny-synth weights (trained on the synthetic train scenes); another "
                             "--config needs a checkpoint or --random-weights")
    parser.add_argument("--random-weights", action="store_true",
                        help="no checkpoint: the untrained model (random weights), as a reference row")
    parser.add_argument("--seed", type=at_least(0), default=0,
                        help="torch seed of the random weights (default 0)")
    parser.add_argument("--voxels-from", choices=("gaussians", "boxes"), default="gaussians",
                        help="instance voxels from the model's Gaussians (guide-cuda splat, default) or "
                             "from its boxes (voxel centres inside the box): same weights, two shapes")
    parser.add_argument("--boxes-out", metavar="FILE",
                        help="also write the same predictions with voxels from the model's boxes to FILE "
                             "(one forward pass for both files: the same detections, two shapes)")
    parser.add_argument("--occ-threshold", type=number_in(0, 1, hi_open=True), default=0.2, metavar="T",
                        help="instances with a score above T get voxels (default 0.2, the released "
                             "post-processing; a predictor setting, not the metric's)")
    parser.add_argument("--temporal", choices=("auto", "on", "off"), default="auto",
                        help="share the instance bank between the frames of a scene (tracking): auto "
                             "(default) = only for checkpoints trained with it (--clip-len > 1); the "
                             "shipped single-frame checkpoint runs each frame on its own")
    parser.add_argument("--quirks", choices=("release", "fixed"), default=None,
                        help="the released code's bugs (stale cache attended after a gap > 2 s, "
                             "cls_scores in the top-k order) kept or fixed; default release for a "
                             "released .pth checkpoint, fixed otherwise (docs/model.md); recorded in "
                             "the file's meta.model.quirks")
    parser.add_argument("--config", default=None,
                        help="official, tiny or a JSON file (default: the checkpoint's embedded config, "
                             "else tiny)")
    src = parser.add_argument_group("data (one of)")
    src.add_argument("--nusc", metavar="DIR", help="nuScenes root (tables + samples/)")
    src.add_argument("--version", default="v1.0-trainval", help="nuScenes version (default v1.0-trainval)")
    src.add_argument("--split", default="val", help="split name (default val)")
    src.add_argument("--infos", metavar="PKL", help="mmdet3d infos .pkl instead of the tables")
    src.add_argument("--data-root", metavar="DIR", help="with --infos: root of the image paths")
    parser.add_argument("--out", metavar="FILE", required=True, help="prediction file to write (.pkl)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    parser.add_argument("--samples", type=at_least(1), metavar="N",
                        help="only the first N samples (in order)")
    parser.add_argument("--gaussians", action="store_true", help="also store the raw Gaussians")
    parser.add_argument("--shard", metavar="I/N", help="run only every N-th scene starting at I")
    parser.add_argument("--merge", nargs="+", metavar="FILE", help="merge shard files into --out and exit")
    parser.add_argument("--threads", type=at_least(1), metavar="N",
                        help="CPU threads (default: the CPUs this process may use that the load leaves "
                             "free; a resumed run keeps its first count; docs/model.md)")
    parser.add_argument("--protocol", default=None, help="evaluation protocol (default guide-occ-v1)")
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="run the scenes on a Dask cluster: tcp://HOST:PORT, a scheduler file .json, "
                        "or local:N worker processes (docs/cluster.md)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _parse_shard(text):
    if text is None:
        return 0, 1
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise UserError(f"--shard {text!r}: expected I/N, e.g. 0/4") from None
    if not (n >= 1 and 0 <= i < n):
        raise UserError(f"--shard {text!r}: need 0 <= I < N")
    return i, n


def run(args) -> int:
    from guide_bench.core.protocol import load_protocol
    from guide_bench.model.predict import own_outputs

    protocol = load_protocol(args.protocol) if args.protocol else load_protocol()
    # one run per output file (and its FILE.parts/); --merge writes --out only
    with own_outputs([args.out, *([args.boxes_out] if args.boxes_out and not args.merge else [])]):
        return _run(args, protocol)


def _run(args, protocol) -> int:
    if args.merge:
        from guide_bench.formats.predictions import merge_prediction_files

        n = merge_prediction_files(args.merge, args.out, protocol)
        print(f"merged {len(args.merge)} files, {n} samples -> {args.out}")
        return 0
    if bool(args.nusc) == bool(args.infos):
        raise UserError("give exactly one of --nusc DIR or --infos PKL (with --data-root DIR)")
    if args.infos and not args.data_root:
        raise UserError("--infos needs --data-root DIR (where the image paths start)")
    shard = _parse_shard(args.shard)
    if args.scheduler is not None:
        from guide_bench.core.cluster import parse_scheduler

        parse_scheduler(args.scheduler)  # fail before loading the model
    from guide_bench.model.predict import predict_with_weights

    summary = predict_with_weights(
        checkpoint=args.checkpoint, random_weights=args.random_weights, seed=args.seed, config=args.config,
        protocol=protocol, nusc=args.nusc, version=args.version, split=args.split, infos=args.infos,
        data_root=args.data_root, out=args.out, device=args.device, samples=args.samples,
        gaussians=args.gaussians, shard=shard, threads=args.threads, progress=not args.no_progress,
        scheduler=args.scheduler, voxels_from=args.voxels_from, temporal=args.temporal,
        boxes_out=args.boxes_out, occ_threshold=args.occ_threshold, quirks=args.quirks)
    if summary["interrupted"]:
        print(f"interrupted: {summary['scenes_done']} finished scene(s) kept in {summary['parts']}; "
              "run the same command again to resume")
        return 130
    also = f" and {args.boxes_out} (voxels from boxes)" if args.boxes_out else ""
    print(f"wrote {summary['samples']} samples of {summary['scenes']} scenes to {args.out}{also} "
          f"({summary['weights']}, config {summary['config']}, {summary['frames_per_s']:.2f} frames/s)")
    return 0
