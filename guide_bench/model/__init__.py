"""The reference GUIDE model in plain torch (the ``model`` extra; docs/model.md).

Importing this package does not import torch (only the configs); ``build_model`` and
the module files do. ``score`` and ``build-gt`` never import it.
"""

from guide_bench.model.config import ModelConfig, load_config

__all__ = ["ModelConfig", "load_config", "build_model"]


def build_model(config="tiny"):
    """The GUIDE module for a config name, path or :class:`ModelConfig`."""
    from guide_bench.model.guide import GUIDE

    return GUIDE(load_config(config))
