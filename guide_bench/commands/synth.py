"""``guide-bench synth``: write (or check) a synthetic nuScenes + Occ3D dataset."""

from __future__ import annotations

import json

from guide_bench.commands._args import at_least, number_in
from guide_bench.core.errors import UserError

HELP = "write a synthetic nuScenes + Occ3D dataset (or --check one)"
DESCRIPTION = """\
Write a synthetic dataset that the real tools read as nuScenes + Occ3D:
  DIR/v1.0-trainval/*.json     the 13 nuScenes tables (+ splits.json); with --version v1.0-mini
                               DIR/v1.0-mini/*.json, the mini release's scene names and splits
  DIR/gts/<scene>/<sample>/labels.npz   Occ3D semantics, mask_lidar, mask_camera
  DIR/nuscenes_infos_{train,val}.pkl    mmdet3d-style infos
  DIR/maps/*.png               map masks

  DIR/samples/CAM_*/*.jpg, DIR/samples/LIDAR_TOP/*.pcd.bin   camera images and lidar sweeps

Presets: tiny (2 val scenes x 6 samples, 320x180 images, for tests), mini (2 train + 8 val
scenes x 20 samples, 1600x900 images), val (150 val scenes x 40 samples, no sensor files),
train (60 train scenes x 20 samples, 320x180 images). Same preset and seed give the same bytes.

With --check DIR: load DIR with the nuScenes devkit, run DetectionEval and TrackingEval on
results copied from the ground truth (mAP, NDS, AMOTA must be 1.0) and print the dataset's
statistics next to those of a real Occ3D frame.

Examples:
  guide-bench synth --out data/mini --preset mini
  guide-bench synth --out data/val --preset val --workers 2
  guide-bench synth --check data/mini
  guide-bench synth --out data/v1-mini --preset tiny --version v1.0-mini
  guide-bench synth --preview data/mini --sample 40 --out sample40.png
"""


def add_arguments(parser) -> None:
    parser.add_argument("--out", metavar="DIR", help="output directory to write")
    parser.add_argument("--check", metavar="DIR", help="validate an existing synthetic dataset")
    parser.add_argument("--preset", default="mini", choices=["tiny", "mini", "val", "train"],
                        help="dataset size (default: mini)")
    parser.add_argument("--camera-size", metavar="WxH", default=None,
                        help="camera image size, intrinsics scaled (default: the preset's; "
                             "tiny and train 320x180, mini 1600x900)")
    parser.add_argument("--no-sensor-files", action="store_true",
                        help="write no camera images and lidar sweeps (the val preset writes none)")
    parser.add_argument("--version", default="v1.0-trainval", choices=["v1.0-trainval", "v1.0-mini"],
                        help="layout: the full dataset's (default) or the mini release's (its 8 mini_train "
                             "and 2 mini_val scene names; presets with more scenes are refused)")
    parser.add_argument("--seed", type=at_least(0), default=0, help="random seed (default: 0)")
    parser.add_argument("--density", type=number_in(0, lo_open=True), default=1.0,
                        help="multiplies the number of objects per scene (default: 1.0)")
    parser.add_argument("--workers", type=at_least(1), default=1,
                        help="processes generating scenes (default: 1)")
    parser.add_argument("--preview", metavar="DIR",
                        help="write a contact sheet of one sample's six cameras (--out FILE.png) and a "
                             "bird's-eye view of its lidar sweep (FILE_lidar.png), GT boxes drawn")
    parser.add_argument("--sample", default="0",
                        help="with --preview: sample token or index by timestamp (default: 0)")
    parser.add_argument("--no-devkit", action="store_true",
                        help="with --check: statistics only, skip the devkit detection/tracking runs")
    parser.add_argument("--json", metavar="FILE", help="with --check: also write the statistics as JSON")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from guide_bench import synth

    if args.preview:
        if not args.out:
            raise UserError("--preview DIR needs --out FILE.png")
        from guide_bench.synth.preview import preview

        sheet, bev = preview(args.preview, args.sample, args.out)
        print(f"wrote {sheet} and {bev}")
        return 0
    if bool(args.out) == bool(args.check):
        raise UserError("give exactly one of --out DIR (generate) or --check DIR (validate)")
    from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol

    protocol = load_protocol(DEFAULT_PROTOCOL)  # the world is labelled in the default protocol's classes
    if args.out:
        summary = synth.generate(args.out, protocol, preset=args.preset, seed=args.seed, workers=args.workers,
                                 density=args.density, progress=not args.no_progress,
                                 camera_size=args.camera_size,
                                 sensor_files=False if args.no_sensor_files else None,
                                 version=args.version)
        print(f"wrote {summary['preset']} dataset to {summary['out_dir']}: {summary['scenes']} scenes, "
              f"{summary['samples']} samples, {summary['annotations']} annotations, "
              f"{summary['instances']} instances ({summary['seconds']} s)")
        return 0
    report = synth.check(args.check, protocol, devkit=not args.no_devkit, progress=not args.no_progress)
    from guide_bench.synth.validate import format_report

    print(format_report(report))
    if args.json:
        from guide_bench.core.fileio import atomic_write

        with atomic_write(args.json, "w") as f:
            json.dump(report, f, indent=1)
    return 0 if report.get("ok", True) else 1
