"""The evaluation pipeline as a library: one walk over the samples, every metric an accumulator.

    from guide_bench.evaluation import EvalOptions, evaluate, save
    ev = evaluate(EvalOptions(preds=Path("preds.pkl"), gt=Path("gt/gt_store_val.npz"),
                              protocol=load_protocol()))
    ev.summary["occupancy"]["mAP_occ"]["10"]

``evaluate`` checks the options and opens every input before the first sample (a refused run
does no work), walks the samples once (each read, validated and splatted once, handed to every
family: occupancy, analysis, rays, ...), computes, and returns plain data. ``save`` writes it
as a run directory (guide_bench/formats/run_dir.py) under OUT's lock, replacing the old results
only when everything succeeded. Commands parse arguments into ``EvalOptions`` and print.
"""

from guide_bench.evaluation.evaluate import Evaluation, evaluate, prepare, save
from guide_bench.evaluation.options import EvalOptions, NuscOptions, RayOptions, check

__all__ = ["EvalOptions", "Evaluation", "NuscOptions", "RayOptions", "check", "evaluate", "prepare", "save"]
