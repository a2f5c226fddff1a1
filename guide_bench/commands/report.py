"""``guide-bench report``: tables and plots of one or more scored runs."""

from __future__ import annotations

from pathlib import Path

from guide_bench.commands.arguments import at_least, number_in
from guide_bench.core.errors import UserError
from guide_bench.core.protocol import DEFAULT_PROTOCOL

HELP = "tables (markdown, CSV) and plots of scored runs, side by side"
DESCRIPTION = """\
Read RUN_DIR/metrics_summary.json (and metrics_details.json for PR curves and the Occ3D
confusion matrices) of each run and
write, into --out: report.md (every table and plot), tables/*.md and *.csv (raw values),
tables.json and plots/*.png. Runs are rows; --paper-rows adds the GUIDE paper's reported
figures, marked as reported. --gt and --predictions add a bird's-eye view of one sample.

Example:
  guide-bench report runs/baseline runs/mymodel --out report --paper-rows
"""


def add_arguments(parser) -> None:
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR",
                        help="directories written by `guide-bench score`")
    parser.add_argument("--out", required=True, help="output directory of the report")
    parser.add_argument("--paper-rows", action="store_true",
                        help="add the paper's reported figures as reference rows (clearly marked)")
    parser.add_argument("--gt",
                        help="GT store (gt_store_<split>.npz, or its directory: the store of the first "
                        "run's split) for the bird's-eye view")
    parser.add_argument("--predictions", help="prediction file of the first run, for the bird's-eye view")
    parser.add_argument("--sample", help="sample token of the bird's-eye view (default: the most crowded)")
    parser.add_argument("--bev-min-score", type=number_in(0, 1), default=0.3,
                        help="predictions shown in the bird's-eye view need at least this score "
                        "(default 0.3)")
    parser.add_argument("--worst", type=at_least(0), default=3, metavar="K",
                        help="the 'Worst samples' section: `guide-bench show` figures of each run's K worst "
                        "samples (default 3; 0: none)")
    parser.add_argument("--protocol", default=DEFAULT_PROTOCOL, help="protocol name or JSON path")
    parser.add_argument("--mixed-gt", action="store_true",
                        help="put runs scored on different GT stores in one report, each row marked with "
                        "its store's hash (default: refused)")


def predictions_owner(predictions, run_dirs) -> str:
    """The name of the run scored on this prediction file (by sha256), else the file's name."""
    from guide_bench.core.fileio import sha256_file
    from reports.tables import load_runs

    sha = sha256_file(predictions)
    for run in load_runs(run_dirs):
        if ((run.summary.get("inputs") or {}).get("predictions") or {}).get("sha256") == sha:
            return run.name
    return Path(predictions).name


def run(args) -> int:
    from guide_bench.core.protocol import load_protocol
    from reports.report import bev_sample_from, write_report

    protocol = load_protocol(args.protocol)
    for d in args.runs:
        if not Path(d).exists():
            raise FileNotFoundError(f"run directory {d} does not exist")
    bev, worst = None, []
    if bool(args.gt) != bool(args.predictions):
        raise UserError("--gt and --predictions go together (both are needed for the bird's-eye view)")
    if args.gt:
        from guide_bench.formats.gt_store import read_gt_store
        from guide_bench.formats.predictions import read_predictions
        from reports.analysis import worst_tokens
        from reports.show import store_of_run
        from reports.tables import load_summary

        store = read_gt_store(store_of_run(args.gt, load_summary(args.runs[0])))
        preds = read_predictions(args.predictions, protocol)
        source = predictions_owner(args.predictions, args.runs)
        bev = bev_sample_from(store, preds, protocol, args.sample, args.bev_min_score, source)
        worst = [bev_sample_from(store, preds, protocol, tok, args.bev_min_score, source)
                 for tok in worst_tokens(args.runs[0])]
    from guide_bench.core.outdir import own_out_dir

    with own_out_dir(args.out, "report"):  # one run per OUT
        path = write_report(args.runs, args.out, protocol, args.paper_rows, bev, worst,
                            mixed_gt=args.mixed_gt, worst_k=args.worst)
    print(f"report: {path}")
    return 0
