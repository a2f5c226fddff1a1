"""``evaluate(options, workdir) -> Evaluation``: every requested metric family from one walk.

1. ``check`` the options and open the inputs (every refusal happens here, before any work);
2. walk the samples once (guide_bench.core.walk.py): occupancy, analysis, rays, ... each
   an accumulator, locally on threads or per scene on a Dask cluster;
3. compute each family's numbers; run the devkit on the collected boxes (its files go to
   ``workdir``, a private directory of this run);
4. return the summary, details and analysis as plain data for the run directory
   (guide_bench/formats/run_dir.py), which the caller writes when everything succeeded.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from guide_bench.core.walk import walk
from guide_bench.evaluation.families import families, threads_for
from guide_bench.evaluation.inputs import Inputs, open_inputs
from guide_bench.evaluation.options import EvalOptions, check
from guide_bench.evaluation.results import Evaluation, assemble

log = logging.getLogger(__name__)


def prepare(o: EvalOptions) -> Inputs:
    """Check ``o`` and open its inputs: every refusal that does not need the walk, nothing written."""
    check(o)
    return open_inputs(o)


def evaluate(o: EvalOptions | Inputs, workdir: str | Path | None = None) -> Evaluation:
    """Evaluate ``o`` (options, or the inputs ``prepare`` opened). The devkit's files go to
    ``workdir`` (which the caller owns; default a temporary directory, removed)."""
    if workdir is None:
        import tempfile

        with tempfile.TemporaryDirectory(prefix="guide-bench-") as tmp:
            return evaluate(o, tmp)
    t0 = time.perf_counter()
    inputs = o if isinstance(o, Inputs) else prepare(o)
    o = inputs.options
    fams = families(inputs)
    want_boxes = o.nusc is not None and o.nusc.detection_json is None and o.nusc.tracking_json is None
    names = [name for name, _ in fams]
    if o.scheduler is not None:
        from guide_bench.evaluation.cluster import walk_on_cluster

        accs = walk_on_cluster(inputs, names, o.scheduler, o.progress)
        accs += [_collect_boxes(inputs)] if want_boxes else []
    else:
        factories = [f for _, f in fams] + ([BoxesAccumulator] if want_boxes else [])
        accs = walk(inputs.n_samples, lambda i: inputs.sample(i, want_boxes), factories,
                    threads=threads_for(inputs), progress=o.progress, desc="score")
    by_name = dict(zip(names + (["boxes"] if want_boxes else []), accs))
    return assemble(inputs, by_name, Path(workdir), t0)


def save(o: EvalOptions, out: str | Path, overwrite: bool = False) -> Evaluation:
    """Evaluate ``o`` into the run directory ``out``. The inputs are opened and checked before
    OUT is touched; then, under OUT's lock, an ``out`` holding another run's results (other
    predictions or GT store) is refused unless ``overwrite``, the devkit works in a private temp
    directory, and the results replace the old ones only when everything succeeded."""
    from guide_bench.core.outdir import own_out_dir, private_temp_dir, stage_and_replace
    from guide_bench.evaluation.results import write_files
    from guide_bench.formats import run_dir

    out = Path(out)
    inputs = prepare(o)
    with own_out_dir(out, "score"):
        h = inputs.hashes
        run_dir.check_replace(out, h.get("predictions"), h.get("gt_store"), overwrite)
        with private_temp_dir(out) as tmp:
            ev = evaluate(inputs, tmp)
            with stage_and_replace(out, run_dir.RESULT_PATTERNS) as stage:
                write_files(stage, ev, Path(tmp))
        run_dir.remove_empty_result_dirs(out)
    return ev


class BoxesAccumulator:
    """The validated boxes of every sample that has some (what the devkit stage reads)."""

    name = "boxes"

    def __init__(self):
        self.boxes: dict[str, dict] = {}

    def update(self, sample) -> None:
        if sample.detections is not None:
            self.boxes[sample.token] = sample.detections

    def merge(self, other: BoxesAccumulator) -> BoxesAccumulator:
        out = BoxesAccumulator()
        out.boxes = {**self.boxes, **other.boxes}
        return out

    def result(self) -> dict:
        return self.boxes


def _collect_boxes(inputs: Inputs) -> BoxesAccumulator:
    """The boxes of a run whose occupancy was scored on a cluster (read on the client)."""
    acc = BoxesAccumulator()
    for t in inputs.tokens:
        det = inputs.preds.detections(t)
        if det is not None:
            acc.boxes[t] = det
    return acc
