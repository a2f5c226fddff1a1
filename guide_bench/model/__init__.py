"""The reference GUIDE model in plain torch (the ``model`` extra; docs/model.md).

Importing this package does not import torch (``threads`` must set the OpenMP policy before
torch loads); :func:`build_model` and the modules that build or run the network do. ``score``
and ``build-gt`` never import torch.
"""

from guide_bench.model.config import ModelConfig, load_config

__all__ = ["ModelConfig", "load_config", "build_model"]


def build_model(config="tiny"):
    """The GUIDE module for a config name, path or :class:`ModelConfig` (torch's default init;
    the one place the network is built: predict, train, the benchmarks)."""
    from guide_bench.model.guide import GUIDE

    return GUIDE(load_config(config))
