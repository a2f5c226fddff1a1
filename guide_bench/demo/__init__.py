"""``guide-bench demo``'s chain on the built-in synthetic dataset, below the command: ``plan``
(stage names, output layout, model rows), ``stages`` (numbered, timed, resumable stages and
their state file), ``steps`` (the stages done by library calls), ``argv`` (the commands it runs)
and ``runner`` (the chain)."""

from guide_bench.demo.plan import MODEL_RUNS, DemoOptions, stage_names
from guide_bench.demo.runner import run_demo
from guide_bench.demo.stages import STATE_FILE
from guide_bench.model.weights import has_model

__all__ = ["MODEL_RUNS", "STATE_FILE", "DemoOptions", "has_model", "run_demo", "stage_names"]
