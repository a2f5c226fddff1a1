"""``guide-bench evaluate-run`` below the command: each checkpoint of a training run predicted
(``predict``) and scored (``score``) on held-out scenes, one row per checkpoint in
``RUN/eval_log.csv``.

It runs those two commands through the ``run_command`` callable the command hands it
(``guide_bench.cli.run``: each with the command line's logging and one-line errors), so the
library never imports the CLI (docs/architecture.md)."""

from __future__ import annotations

import csv
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

from guide_bench.core.errors import UserError

log = logging.getLogger(__name__)

# argv -> exit code, as guide_bench.cli.run
RunCommand = Callable[[list[str]], int]

FIELDS = ("step", "voxels_from", "det_mAP", "det_NDS", "mAP_occ10", "mAP_occ10_lo", "mAP_occ10_hi",
          "car_AP_occ_0.1", "samples", "seconds")


def _checked(run_command: RunCommand, argv: list[str]) -> None:
    """One subcommand; Ctrl-C in it stops this loop too, a failure stops it with one line."""
    code = run_command(argv)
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


def evaluate(checkpoint, nusc, gt, out: Path, run_command: RunCommand, split: str = "val",
             voxels_from: str = "gaussians", bootstrap: int = 100, threads: int = 1,
             config: str = "tiny-synth") -> dict:
    """Predict + score one checkpoint (None: random weights) into ``out``; returns metrics_row."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    preds = out / "predictions.pkl"
    weights = ["--checkpoint", str(checkpoint)] if checkpoint else ["--random-weights", "--config", config]
    _checked(run_command, ["predict", *weights, "--nusc", str(nusc), "--split", split, "--out", str(preds),
                           "--voxels-from", voxels_from, "--threads", str(threads), "--no-progress"])
    _checked(run_command, ["score", str(preds), "--gt", str(gt), "--out", str(out / "score"), "--nusc",
                           str(nusc), "--split", split, "--bootstrap", str(bootstrap), "--no-progress"])
    summary = json.loads((out / "score" / "metrics_summary.json").read_text())
    row = metrics_row(summary)
    row.update(voxels_from=voxels_from, seconds=round(time.perf_counter() - t0, 1),
               samples=summary.get("n_samples"))
    return row


def done_steps(path: Path) -> set[tuple[str, str]]:
    """(step, voxels_from) of every row already in the eval log at ``path``."""
    if not path.exists():
        return set()
    with open(path, newline="") as f:
        return {(r["step"], r["voxels_from"]) for r in csv.DictReader(f)}


def append_row(path: Path, row: dict) -> None:
    """One row appended to the eval log (its header first in a new file)."""
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


def evaluate_run(run: Path, nusc, gt, run_command: RunCommand, split="val", watch=False,
                 voxels_from=("gaussians",), bootstrap=100, poll=60.0, every: int = 1) -> None:
    """Evaluate each checkpoint of ``run`` (every ``every``-th) not yet in eval_log.csv; with
    ``watch``, poll every ``poll`` s until the run's last step is evaluated."""
    from guide_bench.model import threads

    threads.prepare()  # before torch is imported: libgomp reads the wait policy once
    from guide_bench.model import checkpoint as ckpt  # noqa: PLC0415 (torch)

    log_path = run / "eval_log.csv"
    while True:
        ckpts = sorted((run / "checkpoints").glob("step_*/model.safetensors"))
        done = done_steps(log_path)
        todo = [c for c in ckpts if int(c.parent.name[5:]) % every == 0]
        for c in todo:
            step = str(int(c.parent.name[5:]))
            for vf in voxels_from:
                if (step, vf) in done:
                    continue
                (c.parent / "keep").touch()  # the trainer does not delete evaluated checkpoints
                row = evaluate(c, nusc, gt, run / "eval" / f"step_{int(step):06d}_{vf}", run_command, split,
                               vf, bootstrap)
                row["step"] = step
                append_row(log_path, row)
                log.info("step %s (%s): %s", step, vf, row)
        if not watch or _finished(run, ckpt.latest_checkpoint(run), log_path, todo, voxels_from):
            return
        time.sleep(poll)


def _finished(run: Path, latest: Path | None, log_path: Path, todo: list[Path], voxels_from) -> bool:
    """Whether ``latest`` (the run's latest checkpoint) is its last step's and every one of
    ``todo`` is in the log."""
    opts = json.loads((run / "run.json").read_text())["options"] if (run / "run.json").exists() else {}
    if latest is None or int(latest.name[5:]) < opts.get("steps", 1 << 60):
        return False
    done = done_steps(log_path)
    return all((str(int(c.parent.name[5:])), vf) in done for c in todo for vf in voxels_from)
