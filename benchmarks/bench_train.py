"""Speed of one training step of the reference model (forward, all losses, backward, AdamW):
the shipped ``tiny-synth`` config against ``tiny`` (the starting point in docs/model.md), one thread,
batch 1, on a synthetic training cache at 256 x 128 (docs/model.md, section Training).

    python -m benchmarks train [--quick]
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

from benchmarks.harness import compare
from guide_bench.core.protocol import load_protocol
from guide_bench.model import build_model
from guide_bench.model import train as T
from guide_bench.model.config import load_config
from guide_bench.model.losses import LossWeights


def _stepper(config_name, cache):
    cfg = load_config(config_name)
    torch.manual_seed(0)
    model = build_model(cfg)
    T.init_for_training(model)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    proto = load_protocol()
    state = {"i": 0}

    def step():
        terms = T.clip_loss(model, cache, [[state["i"] % len(cache)]], proto, cfg, LossWeights())
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        state["i"] += 1
        return float(terms["total"])

    return step


def run(quick: bool = False):
    from tests.train_helpers import make_cache

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        cache = make_cache(Path(tmp), 1, 3, w=256, h=128)
        repeat = 2 if quick else 5
        c = compare("training step, batch 1, 1 thread: tiny-synth (fast) vs tiny (reference)",
                    _stepper("tiny-synth", cache), _stepper("tiny", cache), repeat=repeat)
    print(f"  steps/s: tiny-synth {1 / c.fast.median_s:.2f}, tiny {1 / c.reference.median_s:.2f}")
    return [c]
