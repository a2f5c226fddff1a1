"""What every accumulator is handed: one sample, read, validated and (for Gaussians) splatted once.

An accumulator (one file per metric family: metrics/occupancy.py, analysis.py, ray_eval.py,
occ3d_semantic.py, ...) has the shape torchmetrics and TrackEval use, without a framework:

    acc.update(sample)      add one sample's sufficient statistics
    acc.merge(other)        the statistics of both (disjoint) shards; merged shards == one pass
    acc.result()            the statistics (computed into numbers by the family's ``compute``)

The evaluation pipeline (guide_bench/evaluation/) builds one ``EvalSample`` per sample and hands
it to every active accumulator in turn, so a prediction file is decoded once per sample and
grids that several families read (the Occ3D GT, the painted prediction) are loaded once: the
first accumulator that asks for a grid loads it, the others get the same array.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from guide_bench.formats.predictions import SamplePrediction


@dataclass(eq=False)
class EvalSample:
    """One evaluated sample.

    ``position``: the sample's index in the evaluated split (its GT store position when the run
    has a GT store). ``pred``: its instance predictions (None: the run has none for it, or the
    predictions are semantic grids only). ``detections``: its validated boxes (None: none).
    ``grid(name)`` returns a named grid tuple (e.g. ``"occ3d_gt"`` -> semantics, masks) from
    the loaders the pipeline registered, loading each at most once.
    """

    position: int
    token: str
    scene: str
    pred: SamplePrediction | None = None
    detections: dict | None = None
    loaders: dict[str, Callable[[EvalSample], tuple] | str] = field(default_factory=dict, repr=False)
    _grids: dict[str, tuple] = field(default_factory=dict, repr=False)

    def grid(self, name: str) -> tuple:
        """The grids ``name`` (loaded on first use, then shared by every accumulator)."""
        if name not in self._grids:
            try:
                load = self.loaders[name]
            except KeyError:
                raise KeyError(f"sample {self.token}: no grid source {name!r} in this evaluation") from None
            # a loader may be the name of another grid: both names share one load
            self._grids[name] = self.grid(load) if isinstance(load, str) else load(self)
        return self._grids[name]

    def has_grid(self, name: str) -> bool:
        return name in self.loaders
