"""``guide-bench compare``: does run A beat run B on mAP_occ? A paired bootstrap over scenes."""

from __future__ import annotations

from guide_bench.commands.score import load_run
from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol
from guide_bench.formats.gt_store import read_gt_store, resolve_store_path

HELP = "paired bootstrap over scenes: does run A beat run B on mAP_occ?"
DESCRIPTION = """\
Score two prediction files on the same GT store and resample scenes (the same draw for both
runs in every replicate) to get a 95% interval of the difference A - B.

example:
  guide-bench compare mine.pkl baseline.pkl --gt gt/gt_store_val.npz --n 1000
"""


def add_arguments(p) -> None:
    p.add_argument("a", help="prediction file of run A")
    p.add_argument("b", help="prediction file of run B")
    p.add_argument("--gt", required=True, help="GT store file, or the directory holding it")
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL)
    p.add_argument("--classes", default="10", help="class set of the compared mAP_occ (10, 8, general)")
    p.add_argument("--metric", help="dotted summary key to compare instead, e.g. occupancy.miou.mIoU_10")
    p.add_argument("--infos-a", help="infos .pkl if A is a released GUIDE dump")
    p.add_argument("--infos-b", help="infos .pkl if B is a released GUIDE dump")
    p.add_argument("--allow-missing", action="store_true")
    p.add_argument("--n", type=int, default=1000, help="bootstrap replicates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--splat", help="splat convention for Gaussian predictions")
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    from metrics import accumulate, schema
    from metrics.bootstrap import paired_bootstrap

    protocol = load_protocol(args.protocol)
    protocol.class_set(args.classes)
    store = read_gt_store(resolve_store_path(args.gt))
    stats = []
    for path, infos in ((args.a, args.infos_a), (args.b, args.infos_b)):
        preds, _ = load_run(path, store, protocol, infos, args.allow_missing, args.splat)
        stats.append(accumulate(store, preds, protocol, progress=not args.no_progress))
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
