"""Weights shipped with guide-bench (package data): ``guide-tiny-synth.safetensors``, the tiny
GUIDE trained on the synthetic ``train`` preset only (docs/model.md, section Training)."""

from __future__ import annotations

from pathlib import Path

SHIPPED = "guide-tiny-synth.safetensors"
SHIPPED_CONFIG = "tiny-synth"  # its architecture (guide_bench/model/configs/tiny-synth.json)


def default_checkpoint() -> Path | None:
    """Path of the shipped checkpoint, or None when it is not installed."""
    p = Path(__file__).with_name(SHIPPED)
    return p if p.is_file() else None


def has_model() -> bool:
    """True when the shipped model can run here: torch imports and its checkpoint is installed
    (the ``model`` extra; what decides the demo's GUIDE rows)."""
    try:
        import torch  # noqa: F401, PLC0415
    except ImportError:
        return False
    return default_checkpoint() is not None
