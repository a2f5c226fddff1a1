"""``guide-bench demo``: the whole chain on the built-in synthetic dataset, in one command."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from guide_bench.baseline import NAME as RUN_NAME
from guide_bench.baseline_semantic import NAME as SEMANTIC_RUN
from guide_bench.commands.arguments import at_least
from guide_bench.core.errors import UserError
from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol

HELP = "the whole chain on the built-in synthetic dataset: synth, build-gt, baselines, score, report"
DESCRIPTION = """\
Runs every stage in this process, as a user would run the commands one by one:

  1. synth      a synthetic nuScenes + Occ3D dataset (version v1.0-trainval, val split)
  2. build-gt   the instance occupancy GT store of the val split
  3. baseline   predictions of the "degraded-gt" baseline (the GT degraded like a detector:
                misses, false positives, box noise, shapes from boxes or perturbed GT voxels,
                quality-correlated scores, velocities and track ids); NOT a model
  4. score      mAP_occ, mIoU, crowding (with scene-bootstrap 95% intervals), nuScenes
                detection and tracking (devkit), and the Occ3D semantic numbers of its
                instances painted over free space (--occ3d)
  5. baseline   the "degraded-gt-semantic" baseline: a directory of Occ3D semantic grids (the
                GT's stuff classes thinned, the degraded-gt instances painted over them)
  6. score      its Occ3D semantic numbers only (--occ3d, no instance GT)
  with the model extra (torch and the shipped checkpoint), the GUIDE rows:
  7. predict    the shipped checkpoint on the val camera images (its Gaussians, and from the
                same pass its boxes voxelised); the longest stage with the next predict
  8-9. score    both
  10. predict   the same network with random weights
  11. score     it
  12. report    tables (markdown, CSV) and plots (stage 7 without the model extra)

A stage whose outputs exist (same preset and seed) is skipped; --force redoes everything.
The numbers measure the baseline on synthetic data: they say nothing about any method.

example:
  guide-bench demo --preset mini --out guide-bench-demo
"""

STATE_FILE = "demo_state.json"
BOOTSTRAP = 100  # scene resamples for the 95% intervals of the occupancy numbers


def add_arguments(parser) -> None:
    parser.add_argument("--preset", default="mini", choices=("tiny", "mini"),
                        help="synthetic dataset size: tiny (12 val samples, 1-2 min) or mini "
                        "(160; on 2 cores ~5 min with the model rows, 45-80 s without torch)")
    parser.add_argument("--out", default="guide-bench-demo",
                        help="output directory (default guide-bench-demo)")
    parser.add_argument("--seed", type=at_least(0), default=0, help="seed of the dataset and the baseline")
    parser.add_argument("--workers", type=at_least(1), default=None,
                        help="processes for synth (default 2, or 1 on a 1-core machine; the dataset's "
                             "bytes do not depend on it) and build-gt (default 1)")
    parser.add_argument("--force", action="store_true", help="redo every stage")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


class _Stages:
    """Numbered stages with timing; a finished stage is recorded so a rerun skips it."""

    def __init__(self, out: Path, params: dict, force: bool, total: int):
        self.out, self.params, self.total, self.k = out, params, total, 0
        self.path = out / STATE_FILE
        state = json.loads(self.path.read_text()) if self.path.exists() and not force else {}
        self.done = state.get("done", {}) if state.get("params") == params else {}
        self.redone = False  # once a stage reruns, every later stage reruns too (its inputs changed)
        from guide_bench.core.interrupt import Counter

        self.counter = Counter(total, "stages", resumable=True).start()  # for Ctrl-C's message

    def run(self, name: str, what: str, outputs: list[Path], fn) -> None:
        self.k += 1
        head = f"[{self.k}/{self.total}] {name:<9} {what}"
        if not self.redone and self.done.get(name) and all(p.exists() for p in outputs):
            print(f"{head}: done before, skipped", flush=True)
            self.counter.advance()
            return
        print(f"{head} ...", flush=True)
        self.redone = True
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        print(f"[{self.k}/{self.total}] {name:<9} done in {dt:.1f} s", flush=True)
        self.done[name] = round(dt, 2)
        from guide_bench.core.fileio import atomic_write

        with atomic_write(self.path, "w") as f:
            json.dump({"params": self.params, "done": self.done}, f, indent=1)
        self.counter.advance()


# The demo's camera images: the shipped checkpoint's input scale (it resizes to 256 wide and crops
# to 128 rows; its training images were 320x180, resized the same way), for a shorter synth.
CAMERA_SIZE = (256, 144)


def has_model() -> bool:
    try:
        import torch  # noqa: F401, PLC0415
    except ImportError:
        return False
    from guide_bench.model.weights import default_checkpoint  # noqa: PLC0415

    return default_checkpoint() is not None


# the model rows: (run, run of the same pass voxelised from its boxes or None)
MODEL_RUNS = (("guide-tiny-synth", "guide-tiny-synth-boxes"), ("guide-untrained", None))


def stage_names(model: bool) -> list[str]:
    """The demo's stages in order (with the model rows when ``model``)."""
    names = ["synth", "build-gt", "baseline", "score", f"baseline:{SEMANTIC_RUN}", f"score:{SEMANTIC_RUN}"]
    for run, boxes in MODEL_RUNS if model else ():
        names += [f"predict:{run}", f"score:{run}", *([f"score:{boxes}"] if boxes else [])]
    return [*names, "report"]


def _model_runs(out: Path) -> list[tuple[Path, list[str], Path | None]]:
    """(run dir, predict weights arguments, run dir of the same pass voxelised from its boxes or
    None) of the model rows: the shipped checkpoint with its Gaussians and, from the same forward
    pass, its boxes; the untrained network (same config)."""
    from guide_bench.model.weights import SHIPPED_CONFIG, default_checkpoint  # noqa: PLC0415

    ck = str(default_checkpoint())
    runs = out / "runs"
    weights = (["--checkpoint", ck], ["--random-weights", "--config", SHIPPED_CONFIG])
    return [(runs / run, w, runs / boxes if boxes else None) for (run, boxes), w in zip(MODEL_RUNS, weights)]


def run(args) -> int:
    from guide_bench.cli import call
    from guide_bench.core.outdir import own_out_dir

    out = Path(args.out).resolve()
    with own_out_dir(out, "demo"):  # one demo per OUT; each stage also owns its own directory
        return _run(args, out, call)


def _run(args, out: Path, call) -> int:
    data, gt, run_dir, report_dir = out / "dataset", out / "gt", out / "runs" / RUN_NAME, out / "report"
    preds = run_dir / "predictions.pkl"
    sem_dir = out / "runs" / SEMANTIC_RUN
    sem_preds = sem_dir / "predictions"
    gts = data / "gts"  # the Occ3D gts tree: every score gets the semantic numbers from it
    store_path = gt / "gt_store_val.npz"
    version, split = "v1.0-trainval", "val"
    t0 = time.perf_counter()
    print(f"guide-bench demo: preset {args.preset}, seed {args.seed}, output {out}", flush=True)
    model = has_model()
    model_runs = _model_runs(out) if model else []
    # "occ3d": the scores read the Occ3D tree (a state written before they did is redone)
    st = _Stages(out, {"preset": args.preset, "seed": args.seed, "model": model, "occ3d": True}, args.force,
                 len(stage_names(model)))
    progress = [] if not args.no_progress else ["--no-progress"]
    workers = [] if args.workers is None else ["--workers", str(args.workers)]
    def command(argv: list[str]) -> None:
        # the user's own command, in this process (same checks, outputs and messages)
        code = call(argv)
        if code:
            raise UserError(f"`guide-bench {' '.join(argv)}` failed with exit code {code}")

    def dataset():
        from guide_bench.synth import generate

        # camera images (at the size the shipped model was trained on) only for the model rows;
        # without them the chain scores occupancy labels only (no images or sweeps: short)
        sensors = {"camera_size": CAMERA_SIZE} if model else {"sensor_files": False}
        n_workers = args.workers or min(2, os.cpu_count() or 1)
        generate(data, load_protocol(DEFAULT_PROTOCOL), args.preset, seed=args.seed, workers=n_workers,
                 progress=not args.no_progress, **sensors)

    def baseline():
        from guide_bench.baseline import write_baseline
        from guide_bench.formats.gt_store import read_gt_store

        write_baseline(read_gt_store(store_path), preds, load_protocol(DEFAULT_PROTOCOL), seed=args.seed)

    def semantic_baseline():
        import shutil

        from guide_bench.baseline_semantic import write_semantic_baseline
        from guide_bench.formats.gt_store import read_gt_store

        if sem_preds.exists():  # no grid of an earlier seed may stay among the new ones
            shutil.rmtree(sem_preds)
        write_semantic_baseline(read_gt_store(store_path), gts, sem_preds, load_protocol(DEFAULT_PROTOCOL),
                                seed=args.seed)

    def report():
        from guide_bench.core.protocol import DEFAULT_PROTOCOL, load_protocol
        from guide_bench.formats.gt_store import read_gt_store
        from guide_bench.formats.predictions import read_predictions
        from reports.analysis import worst_tokens
        from reports.report import bev_sample_from, write_report

        protocol = load_protocol(DEFAULT_PROTOCOL)
        store, predictions = read_gt_store(store_path), read_predictions(preds, protocol)
        bev = bev_sample_from(store, predictions, protocol, source=RUN_NAME)
        worst = [bev_sample_from(store, predictions, protocol, tok, source=RUN_NAME)
                 for tok in worst_tokens(run_dir)]
        model_dirs = [r for d, _, b in model_runs for r in (d, b) if r is not None]
        write_report([run_dir, sem_dir, *model_dirs], report_dir, protocol, paper_rows=True, bev=bev,
                     worst_bevs=worst)

    st.run("synth", f"synthetic dataset ({args.preset}) -> {data}", [data / version / "sample.json"], dataset)
    st.run("build-gt", f"instance GT of the {split} split -> {gt}", [store_path],
           lambda: command(["build-gt", "--nusc", str(data), "--version", version,
                            "--occ3d", str(data / "gts"), "--split", split, "--out", str(gt),
                            *workers, *progress]))
    st.run("baseline", f"'{RUN_NAME}' baseline predictions -> {preds}", [preds], baseline)
    st.run("score", f"occupancy + nuScenes detection/tracking + Occ3D semantic -> {run_dir}",
           [run_dir / "metrics_summary.json"],
           lambda: command(["score", str(preds), "--gt", str(store_path), "--occ3d", str(gts),
                            "--out", str(run_dir), "--nusc", str(data), "--version", version,
                            "--split", split, "--bootstrap", str(BOOTSTRAP), "--seed", str(args.seed),
                            "--overwrite", *progress]))
    st.run(f"baseline:{SEMANTIC_RUN}", f"'{SEMANTIC_RUN}' semantic grids -> {sem_preds}",
           [sem_preds], semantic_baseline)
    st.run(f"score:{SEMANTIC_RUN}", f"Occ3D semantic only -> {sem_dir}", [sem_dir / "metrics_summary.json"],
           lambda: command(["score", str(sem_preds), "--gt", str(store_path), "--occ3d", str(gts),
                            "--out", str(sem_dir),
                            "--overwrite", *progress]))
    for d, weights, boxes in model_runs:
        also = ["--boxes-out", str(boxes / "predictions.pkl")] if boxes else []

        def predict(d=d, weights=weights, also=also):
            command(["predict", *weights, "--nusc", str(data), "--version", version, "--split", split,
                     "--out", str(d / "predictions.pkl"), *also, *progress])

        def score(d=d):
            command(["score", str(d / "predictions.pkl"), "--gt", str(store_path), "--occ3d", str(gts),
                     "--out", str(d), "--nusc", str(data), "--version", version, "--split", split,
                     "--bootstrap", str(BOOTSTRAP), "--seed", str(args.seed), "--overwrite",
                     *progress])

        where = f"{d} and {boxes}" if boxes else str(d)
        st.run(f"predict:{d.name}", f"GUIDE on the {split} camera images -> {where}",
               [d / "predictions.pkl", *([boxes / "predictions.pkl"] if boxes else [])], predict)
        for run in [d, *([boxes] if boxes else [])]:
            st.run(f"score:{run.name}", f"occupancy + detection/tracking + Occ3D semantic -> {run}",
                   [run / "metrics_summary.json"], lambda run=run: score(run))
    if not model_runs:
        print("(no torch or no shipped checkpoint: the GUIDE rows are skipped; "
              "pip install -e '.[model]' in the guide-bench clone)", flush=True)
    st.run("report", f"tables and plots -> {report_dir}", [report_dir / "report.md"], report)
    st.counter.finish()
    main_md, semantic_md = ((report_dir / "tables" / f"{t}.md").read_text() for t in ("main", "semantic"))
    print(f"\n{main_md}\n{semantic_md}\ndemo finished in {time.perf_counter() - t0:.1f} s", flush=True)
    print(f"report: {report_dir / 'report.md'}")
    return 0
