"""The demo's chain, stage by stage: synth, build-gt, the baselines, their scores, the model rows
(with the model extra) and the report."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from guide_bench.baseline import NAME as RUN_NAME
from guide_bench.baseline_semantic import NAME as SEMANTIC_RUN
from guide_bench.core.errors import UserError
from guide_bench.demo import argv, steps
from guide_bench.demo.plan import SPLIT, VERSION, DemoOptions, Layout, ModelRun, model_runs, stage_names
from guide_bench.demo.stages import Stages
from guide_bench.model.weights import has_model

NO_MODEL = ("(no torch or no shipped checkpoint: the GUIDE rows are skipped; "
            "pip install -e '.[model]' in the guide-bench clone)")
SUMMARY = "metrics_summary.json"  # what a finished score wrote


def run_demo(out: Path, opts: DemoOptions, protocol, call: Callable[[list[str]], int],
             say: Callable[[str], None]) -> Path:
    """Every stage not done before into ``out`` (its lock held by the caller); ``call`` runs a
    guide-bench command in this process (``guide_bench.cli.call``: the CLI layer's, passed down),
    ``say`` gets each progress line. Returns the report directory."""
    lay, model = Layout.under(out), has_model()
    models = model_runs(out) if model else []
    # "occ3d": the scores read the Occ3D tree (a state written before they did is redone)
    params = {"preset": opts.preset, "seed": opts.seed, "model": model, "occ3d": True}
    st = Stages(out, params, opts.force, len(stage_names(model)), say)

    def command(args: list[str]) -> None:
        # the user's own command, in this process (same checks, outputs and messages)
        code = call(args)
        if code:
            raise UserError(f"`guide-bench {' '.join(args)}` failed with exit code {code}")

    st.run("synth", f"synthetic dataset ({opts.preset}) -> {lay.data}", [lay.data / VERSION / "sample.json"],
           lambda: steps.make_dataset(lay, protocol, opts.preset, opts.seed, opts.workers, opts.progress,
                                      model))
    st.run("build-gt", f"instance GT of the {SPLIT} split -> {lay.gt}", [lay.store],
           lambda: command(argv.build_gt(lay, opts)))
    st.run("baseline", f"'{RUN_NAME}' baseline predictions -> {lay.preds}", [lay.preds],
           lambda: steps.make_baseline(lay, protocol, opts.seed))
    st.run("score", f"occupancy + nuScenes detection/tracking + Occ3D semantic -> {lay.run_dir}",
           [lay.run_dir / SUMMARY], lambda: command(argv.score(lay, opts, lay.preds, lay.run_dir)))
    st.run(f"baseline:{SEMANTIC_RUN}", f"'{SEMANTIC_RUN}' semantic grids -> {lay.sem_preds}",
           [lay.sem_preds], lambda: steps.make_semantic_baseline(lay, protocol, opts.seed))
    st.run(f"score:{SEMANTIC_RUN}", f"Occ3D semantic only -> {lay.sem_dir}", [lay.sem_dir / SUMMARY],
           lambda: command(argv.score_semantic(lay, opts)))
    for run in models:
        _model_stages(st, lay, opts, run, command)
    if not models:
        say(NO_MODEL)
    model_dirs = [d for run in models for d in (run.dir, run.boxes) if d is not None]
    st.run("report", f"tables and plots -> {lay.report}", [lay.report / "report.md"],
           lambda: steps.make_report(lay, protocol, model_dirs))
    st.finish()
    return lay.report


def _model_stages(st: Stages, lay: Layout, opts: DemoOptions, run: ModelRun,
                  command: Callable[[list[str]], None]) -> None:
    """A model row's predict (its boxes voxelised from the same pass) and a score of each."""
    dirs = [run.dir, *([run.boxes] if run.boxes else [])]
    where = f"{run.dir} and {run.boxes}" if run.boxes else str(run.dir)
    st.run(f"predict:{run.dir.name}", f"GUIDE on the {SPLIT} camera images -> {where}",
           [d / "predictions.pkl" for d in dirs], lambda: command(argv.predict(lay, opts, run)))
    for d in dirs:
        st.run(f"score:{d.name}", f"occupancy + detection/tracking + Occ3D semantic -> {d}", [d / SUMMARY],
               lambda d=d: command(argv.score(lay, opts, d / "predictions.pkl", d)))
