"""Which metric families an evaluation runs: (name, accumulator factory) pairs, in update order.

The local walk, the cluster's client and each cluster worker build their accumulators here, so
the three run the same families with the same settings.
"""

from __future__ import annotations

import numba

from guide_bench.evaluation.inputs import Inputs


def families(inputs: Inputs) -> list[tuple[str, object]]:
    """(name, factory) of every accumulator this evaluation runs, in the order they update."""
    o, out = inputs.options, []
    if inputs.store is not None and inputs.preds is not None:
        from metrics.occupancy import OccupancyAccumulator

        out.append(("occupancy", lambda: OccupancyAccumulator(inputs.store, inputs.protocol)))
        if o.analysis and not o.fine:
            from metrics.analysis import AnalysisAccumulator

            out.append(("analysis", lambda: AnalysisAccumulator(inputs.store, inputs.protocol)))
    if o.occ3d is not None:
        from metrics.occ3d_semantic import SemanticAccumulator, semantic_config

        sem_cfg = semantic_config(inputs.protocol, o.mask)
        out.append(("semantic", lambda: SemanticAccumulator(sem_cfg)))
        if inputs.panoptic_gt is not None:
            from metrics.occ3d_panoptic import PanopticAccumulator

            out.append(("panoptic", lambda: PanopticAccumulator(sem_cfg)))
    if o.ray is not None:
        from metrics.ray_eval import RayAccumulator, ray_config

        cfg = ray_config(inputs.protocol)
        parallel = threads_for(inputs) == 1  # one sample at a time: cast its rays on numba's threads
        out.append(("ray", lambda: RayAccumulator(cfg, inputs.poses, parallel)))
    return out


def threads_for(inputs: Inputs) -> int:
    """Samples on numba's threads, unless a Gaussian file splats each sample on them already."""
    o = inputs.options
    if o.threads is not None:
        return o.threads
    return 1 if inputs.has_gaussians else numba.get_num_threads()
