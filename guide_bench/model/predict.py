"""``guide-bench predict`` below the command: the weights a run uses (the shipped checkpoint by
default), torch loaded only after the thread policy is set, then the scene loop
(:func:`guide_bench.model.runner.predict`).

Importing this module does not import torch: ``threads.prepare`` must run first (libgomp reads
its wait policy when torch loads; guide_bench/model/threads.py)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from guide_bench.core.errors import UserError
from guide_bench.core.outdir import own_out_file, sweep_stale


@contextlib.contextmanager
def own_outputs(paths) -> Iterator[None]:
    """One run per output file (each path once) and its ``FILE.parts/``: a killed run's
    half-written parts are removed, its finished parts kept for the resume."""
    with contextlib.ExitStack() as owned:
        for out in sorted({Path(p).absolute() for p in paths}):
            owned.enter_context(own_out_file(out, "predict"))
            parts = out.with_name(out.name + ".parts")
            if parts.is_dir():
                sweep_stale(parts)
        yield


def predict_with_weights(*, checkpoint=None, random_weights: bool = False, seed: int = 0, config=None,
                         protocol, **options) -> dict:
    """Run the model over a split into a prediction file: ``checkpoint`` (None: the shipped
    weights, with their own config) or ``random_weights`` (torch seeded with ``seed``);
    ``options``: the rest of runner.predict's keywords. Returns runner.predict's summary."""
    from guide_bench.model import threads

    threads.prepare()  # before torch loads its OpenMP runtime
    try:
        import torch
    except ImportError:
        raise UserError("predict needs torch: pip install -e '.[model]' (from the clone)") from None
    from guide_bench.model import runner

    torch.manual_seed(seed)  # the random weights (--random-weights) are reproducible
    chosen = choose_checkpoint(checkpoint, random_weights, config)
    # the shipped checkpoint runs with the config it embeds
    run_config = None if checkpoint is None and chosen else config
    return runner.predict(checkpoint=chosen, config=run_config, protocol=protocol, **options)


def choose_checkpoint(checkpoint, random_weights: bool, config):
    """The checkpoint to run: ``checkpoint``, None for random weights, else the shipped one
    (which only ``config`` None or the shipped config may use). Refuses every other combination
    before anything is said about weights."""
    from guide_bench.model.config import load_config
    from guide_bench.model.weights import SHIPPED_CONFIG, default_checkpoint

    if random_weights and checkpoint:
        raise UserError("give --checkpoint FILE or --random-weights, not both")
    if config is not None:
        load_config(config)  # a typo fails here, before anything is said about weights
    if checkpoint is not None or random_weights:
        return checkpoint
    if config not in (None, SHIPPED_CONFIG):
        # the shipped weights are tiny-synth's: another config without a checkpoint is untrained
        raise UserError(f"no weights for config {config} (the shipped checkpoint is "
                         f"{SHIPPED_CONFIG}'s): give --checkpoint FILE, or --random-weights to run "
                         "it untrained")
    shipped = default_checkpoint()
    if shipped is None:
        raise UserError("the shipped checkpoint is not installed: give --checkpoint FILE, or "
                         "--random-weights to run the model untrained")
    return shipped
