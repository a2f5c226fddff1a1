"""``guide-bench evaluate-run``: score the checkpoints of a training run on held-out scenes
(``predict`` + ``score`` for each)."""

from __future__ import annotations

import csv
import json
import logging
import time
from pathlib import Path

from guide_bench.commands._args import at_least
from guide_bench.core.errors import UserError

HELP = "predict + score every checkpoint of a training run on held-out scenes (model extra)"
DESCRIPTION = """\
For every checkpoint of RUN_DIR/checkpoints not yet evaluated: predict on the split (val by
default), score it (mAP_occ with scene-bootstrap intervals, nuScenes detection), and append a
row to RUN_DIR/eval_log.csv (step, detection mAP / NDS, mAP_occ^10 and its interval, car AP_occ
at IoU 0.1). --watch keeps polling for new checkpoints until the run's last step. An evaluated
checkpoint gets a file named `keep`, so the trainer does not delete it.

example:
  guide-bench evaluate-run RUN --nusc D --gt D/gt --split val --watch
"""

log = logging.getLogger(__name__)

FIELDS = ("step", "voxels_from", "det_mAP", "det_NDS", "mAP_occ10", "mAP_occ10_lo", "mAP_occ10_hi",
          "car_AP_occ_0.1", "samples", "seconds")


def _cli(argv: list[str]) -> None:
    """One subcommand in this process, through the command line's logging and error handling."""
    from guide_bench.cli import run  # noqa: PLC0415

    code = run(argv)
    if code == 130:
        raise KeyboardInterrupt
    if code:
        raise UserError(f"guide-bench {argv[0]} failed with exit code {code} (its error is above)")


def metrics_row(summary: dict) -> dict:
    """The numbers we track, from a score metrics_summary.json."""
    occ = summary.get("occupancy", summary)
    row = {}
    m = occ.get("mAP_occ", {})
    key = next((k for k in ("10", "all", "det10") if k in m), next(iter(m), None))
    row["mAP_occ10"] = m.get(key) if key else None
    ci = (summary.get("bootstrap") or {}).get("ci95", {}).get(f"occupancy.mAP_occ.{key}")
    row["mAP_occ10_lo"], row["mAP_occ10_hi"] = (ci if ci else (None, None))
    ap = occ.get("AP", {}).get("car", {})
    row["car_AP_occ_0.1"] = ap.get("0.1") if isinstance(ap, dict) else None
    det = summary.get("detection") or {}
    row["det_mAP"], row["det_NDS"] = det.get("mAP"), det.get("NDS")
    return row


def evaluate(checkpoint, nusc, gt, out: Path, split: str = "val", voxels_from: str = "gaussians",
             bootstrap: int = 100, threads: int = 1, config: str = "tiny-synth") -> dict:
    """Predict + score one checkpoint (None: random weights) into ``out``; returns metrics_row."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    preds = out / "predictions.pkl"
    weights = ["--checkpoint", str(checkpoint)] if checkpoint else ["--random-weights", "--config", config]
    _cli(["predict", *weights, "--nusc", str(nusc), "--split", split, "--out", str(preds),
          "--voxels-from", voxels_from, "--threads", str(threads), "--no-progress"])
    _cli(["score", str(preds), "--gt", str(gt), "--out", str(out / "score"), "--nusc", str(nusc),
          "--split", split, "--bootstrap", str(bootstrap), "--no-progress"])
    summary = json.loads((out / "score" / "metrics_summary.json").read_text())
    row = metrics_row(summary)
    row.update(voxels_from=voxels_from, seconds=round(time.perf_counter() - t0, 1),
               samples=summary.get("n_samples"))
    return row


def _done_steps(path: Path) -> set[tuple[str, str]]:
    if not path.exists():
        return set()
    with open(path, newline="") as f:
        return {(r["step"], r["voxels_from"]) for r in csv.DictReader(f)}


def _append(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


def evaluate_run(run: Path, nusc, gt, split="val", watch=False, voxels_from=("gaussians",), bootstrap=100,
                 poll=60.0, every: int = 1) -> None:
    """Evaluate each checkpoint of ``run`` (every ``every``-th) not yet in eval_log.csv."""
    from guide_bench.model import checkpoint as ckpt  # noqa: PLC0415 (torch)

    log_path = run / "eval_log.csv"
    while True:
        ckpts = sorted((run / "checkpoints").glob("step_*/model.safetensors"))
        done = _done_steps(log_path)
        todo = [c for c in ckpts if int(c.parent.name[5:]) % every == 0]
        for c in todo:
            step = str(int(c.parent.name[5:]))
            for vf in voxels_from:
                if (step, vf) in done:
                    continue
                (c.parent / "keep").touch()  # the trainer does not delete evaluated checkpoints
                row = evaluate(c, nusc, gt, run / "eval" / f"step_{int(step):06d}_{vf}", split, vf,
                               bootstrap)
                row["step"] = step
                _append(log_path, row)
                log.info("step %s (%s): %s", step, vf, row)
        if not watch:
            return
        latest = ckpt.latest_checkpoint(run)
        opts = json.loads((run / "run.json").read_text())["options"] if (run / "run.json").exists() else {}
        if latest is not None and int(latest.name[5:]) >= opts.get("steps", 1 << 60):
            done = _done_steps(log_path)
            if all((str(int(c.parent.name[5:])), vf) in done for c in todo for vf in voxels_from):
                return
        time.sleep(poll)


def add_arguments(parser) -> None:
    parser.add_argument("run", type=Path, help="training run directory (holds checkpoints/)")
    parser.add_argument("--nusc", required=True, help="nuScenes(-like) root of the held-out scenes")
    parser.add_argument("--gt", required=True, help="build-gt output of that split")
    parser.add_argument("--split", default="val", help="split to evaluate on (default val)")
    parser.add_argument("--watch", action="store_true", help="keep polling until the run's last step")
    parser.add_argument("--boxes", action="store_true", help="also score --voxels-from boxes")
    parser.add_argument("--bootstrap", type=at_least(2, or_zero=True), default=100,
                        help="bootstrap resamples (default 100; 0: none)")
    parser.add_argument("--every", type=at_least(1), default=1,
                        help="only checkpoints whose step is a multiple of N")


def run(args) -> int:
    if not (args.run / "checkpoints").is_dir():
        raise FileNotFoundError(f"{args.run}: no checkpoints/ directory (not a training run)")
    vf = ("gaussians", "boxes") if args.boxes else ("gaussians",)
    evaluate_run(args.run, args.nusc, args.gt, args.split, args.watch, vf, args.bootstrap, every=args.every)
    print(f"evaluated {args.run}: {args.run / 'eval_log.csv'}")
    return 0
