"""``guide-bench compare``: does run A beat run B? A paired bootstrap over scenes."""

from __future__ import annotations

from pathlib import Path

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol

HELP = "paired bootstrap over scenes: does run A beat run B on mAP_occ?"
DESCRIPTION = """\
Compare two runs by resampling scenes (the same draw for both runs in every replicate): a 95%
interval of the difference A - B of every headline number, and the share of resamples in which
A <= B. A and B are run directories written by `guide-bench score` (nothing is scored again:
their occupancy_stats.npz is resampled; both must be scored on the same GT store), or
prediction files, scored here on --gt. Writes OUT/comparison.json (every number, raw fractions)
and OUT/comparison.md, and prints the compared metric.

examples:
  guide-bench compare runs/mine runs/baseline --n 1000 --out runs/mine-vs-baseline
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
    from guide_bench.commands._args import at_least

    keys = metric_keys(load_protocol(DEFAULT_PROTOCOL))
    p.add_argument("a", help="run A: a run directory of `guide-bench score`, or a prediction file")
    p.add_argument("b", help="run B: a run directory of `guide-bench score`, or a prediction file")
    p.add_argument("--gt", help="GT store file, or the directory holding it (for prediction files)")
    p.add_argument("--split", default="val",
                   help="split of the GT store when --gt is a directory of several (default val)")
    p.add_argument("--out", metavar="DIR",
                   help="where comparison.json and comparison.md go (default compare_A_vs_B)")
    p.add_argument("--protocol", default=None,
                   help=f"protocol name or JSON path for prediction files (default: the runs', else "
                        f"{DEFAULT_PROTOCOL})")
    p.add_argument("--classes", default="10", help="class set of the compared mAP_occ (10, 8, general)")
    p.add_argument("--metric", metavar="KEY",
                   help="summary key to compare instead of occupancy.mAP_occ.CLASSES; one of "
                        + ", ".join(k for k in keys if not k.startswith("occupancy.AP."))
                        + ", occupancy.AP.CLASS.IOU (per-class AP, e.g. occupancy.AP.car.0.1)"
                        + f" (protocol {DEFAULT_PROTOCOL})")
    p.add_argument("--infos-a", help="infos .pkl if A is a released GUIDE dump")
    p.add_argument("--infos-b", help="infos .pkl if B is a released GUIDE dump")
    p.add_argument("--allow-missing", action="store_true",
                   help="score samples of the split that have no predictions as empty (prediction files)")
    p.add_argument("--n", type=at_least(2), default=1000, help="bootstrap replicates (default 1000)")
    p.add_argument("--seed", type=at_least(0), default=0, help="bootstrap seed (default 0)")
    p.add_argument("--splat", help="splat convention for Gaussian predictions")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args) -> int:
    from metrics import schema
    from metrics.bootstrap import paired_bootstrap_all
    from reports import comparison

    a_dir, b_dir = Path(args.a).is_dir(), Path(args.b).is_dir()
    runs = [comparison.load_scored_run(p) for p, is_dir in ((args.a, a_dir), (args.b, b_dir)) if is_dir]
    protocol = runs[0].protocol if runs else load_protocol(args.protocol or DEFAULT_PROTOCOL)
    if args.protocol is not None and protocol.to_dict() != load_protocol(args.protocol).to_dict():
        raise UserError(f"--protocol {args.protocol}: the runs were scored with protocol {protocol.name}")
    protocol.class_set(args.classes)
    keys = metric_keys(protocol)
    if args.metric is not None and args.metric not in keys:  # before anything is scored
        raise UserError(f"--metric {args.metric!r} is not a key the paired bootstrap compares; "
                         f"valid: {', '.join(keys)}")
    if not (a_dir and b_dir) and args.gt is None:
        raise UserError("--gt is needed to score a prediction file (A and B given as run directories "
                         "need none)")
    sides, it = [], iter(runs)
    for path, is_dir, infos in ((args.a, a_dir, args.infos_a), (args.b, b_dir, args.infos_b)):
        sides.append(next(it) if is_dir else _score_here(path, args, protocol, infos))
    a, b = sides
    if a.name == b.name:
        a.name, b.name = str(a.path), str(b.path)
    comparison.check_comparable(a, b)
    key = args.metric or schema.key(schema.map_occ_path(args.classes))
    results = paired_bootstrap_all(a.stats, b.stats, protocol, args.n, args.seed, not args.no_progress)
    comp = comparison.build(a, b, results, key)
    out = Path(args.out or f"compare_{_safe(Path(args.a).stem)}_vs_{_safe(Path(args.b).stem)}")
    _write(out / "comparison.json", comparison.to_json(comp))
    _write(out / "comparison.md", comparison.to_markdown(comp, [k for k in keys if ".AP." not in k]))
    print(comparison.line(key, results[key]))
    print(f"wrote {out / 'comparison.json'} and comparison.md")
    return 0


def _score_here(path, args, protocol, infos):
    """A prediction file scored on --gt: its statistics, as a side."""
    from guide_bench.evaluation import EvalOptions, evaluate
    from reports.comparison import Side

    o = EvalOptions(preds=Path(path), protocol=protocol, gt=Path(args.gt), gt_split=args.split,
                    infos=infos and Path(infos), allow_missing=args.allow_missing, splat=args.splat,
                    analysis=False, progress=not args.no_progress)
    ev = evaluate(o)
    h = ev.inputs.hashes
    return Side(Path(path).stem, Path(path), "predictions", ev.stats, protocol, h["gt_store"],
                h["predictions"])


def _write(path: Path, text: str) -> None:
    from guide_bench.core.fileio import atomic_write

    with atomic_write(path, "w") as f:
        f.write(text)


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)
