"""The reference GUIDE model in plain torch (the ``model`` extra; docs/model.md).

Importing this package imports torch; ``score`` and ``build-gt`` never do.
"""

from guide_bench.model.config import ModelConfig, load_config

__all__ = ["ModelConfig", "load_config", "build_model"]


def build_model(config="tiny"):
    """The GUIDE module for a config name, path or :class:`ModelConfig`."""
    from guide_bench.model.guide import GUIDE

    return GUIDE(load_config(config))
