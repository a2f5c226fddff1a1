"""``guide-bench compare``: does run A beat run B on mAP_occ? A paired bootstrap over scenes."""

from __future__ import annotations

from pathlib import Path

from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol

HELP = "paired bootstrap over scenes: does run A beat run B on mAP_occ?"
DESCRIPTION = """\
Score two prediction files on the same GT store and resample scenes (the same draw for both
runs in every replicate) to get a 95% interval of the difference A - B.

example:
  guide-bench compare mine.pkl baseline.pkl --gt gt/gt_store_val.npz --n 1000
"""


def metric_keys(protocol) -> list[str]:
    """The summary keys the paired bootstrap can compare (the headline numbers it resamples)."""
    occ, cr = protocol.occupancy_map, protocol.crowding
    keys = []
    for k in occ.class_sets:
        keys += [f"occupancy.mAP_occ.{k}"] + [f"occupancy.mAP.{k}.{t:g}" for t in occ.iou_thresholds]
    keys += [f"occupancy.miou.mIoU_{len(protocol.miou.classes)}", "occupancy.miou.general"]
    keys += [f"occupancy.crowding.{lvl}.mAP_{cr.iou_threshold:g}" for lvl in ("low", "medium", "high")]
    keys += [f"occupancy.AP.{c}.{t:g}" for c in protocol.detection_classes for t in occ.iou_thresholds]
    return keys


def add_arguments(p) -> None:
    keys = metric_keys(load_protocol(DEFAULT_PROTOCOL))
    p.add_argument("a", help="prediction file of run A")
    p.add_argument("b", help="prediction file of run B")
    p.add_argument("--gt", required=True, help="GT store file, or the directory holding it")
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, help="protocol name or JSON path")
    p.add_argument("--classes", default="10", help="class set of the compared mAP_occ (10, 8, general)")
    p.add_argument("--metric", metavar="KEY",
                   help="summary key to compare instead of occupancy.mAP_occ.CLASSES; one of "
                        + ", ".join(k for k in keys if not k.startswith("occupancy.AP."))
                        + ", occupancy.AP.CLASS.IOU (per-class AP, e.g. occupancy.AP.car.0.1)"
                        + f" (protocol {DEFAULT_PROTOCOL})")
    p.add_argument("--infos-a", help="infos .pkl if A is a released GUIDE dump")
    p.add_argument("--infos-b", help="infos .pkl if B is a released GUIDE dump")
    p.add_argument("--allow-missing", action="store_true",
                   help="score samples of the split that have no predictions as empty (both runs)")
    p.add_argument("--n", type=int, default=1000, help="bootstrap replicates (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--splat", help="splat convention for Gaussian predictions")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from guide_bench.evaluation import EvalOptions, evaluate
    from metrics import schema
    from metrics.bootstrap import paired_bootstrap

    protocol = load_protocol(args.protocol)
    protocol.class_set(args.classes)
    keys = metric_keys(protocol)
    if args.metric is not None and args.metric not in keys:  # before anything is scored
        raise ValueError(f"--metric {args.metric!r} is not a key the paired bootstrap compares; "
                         f"valid: {', '.join(keys)}")
    if args.n < 2:
        raise ValueError(f"--n needs at least 2 replicates, got {args.n}")
    stats = []
    for path, infos in ((args.a, args.infos_a), (args.b, args.infos_b)):
        o = EvalOptions(preds=Path(path), protocol=protocol, gt=Path(args.gt), infos=infos and Path(infos),
                        allow_missing=args.allow_missing, splat=args.splat, analysis=False,
                        progress=not args.no_progress)
        stats.append(evaluate(o).stats)
    key = args.metric or schema.key(schema.map_occ_path(args.classes))
    r = paired_bootstrap(stats[0], stats[1], protocol, key, args.n, args.seed, not args.no_progress)
    lo, hi = r["ci95"]
    print(f"{key}: A {100 * r['a']:.2f}  B {100 * r['b']:.2f}  A-B {100 * r['diff']:+.2f} "
          f"(95% CI [{100 * lo:+.2f}, {100 * hi:+.2f}], {r['n']} resamples of {r['n_scenes']} scenes)")
    if lo > 0:
        verdict = "A beats B"
    elif hi < 0:
        verdict = "B beats A"
    else:
        verdict = "no significant difference"
    print(f"{verdict} (share of resamples with A <= B: {r['p_a_not_better']:.3f})")
    return 0
