"""A training checkpoint as the shipped weights: float16 safetensors (half the bytes; the loader
casts back to the model's float32), the config, class names and provenance in the metadata
(``guide-bench ship``)."""

from __future__ import annotations

import json
from pathlib import Path

from guide_bench.core.errors import UserError
from guide_bench.model import checkpoint as ckpt


def ship(src: Path, dst: Path, note: dict | None = None) -> int:
    """Write ``src`` (own weights) as float16 ``dst``; ``note``: JSON-able provenance stored in
    the metadata. Returns the size of ``dst`` in bytes."""
    ck = ckpt.read_checkpoint(src)
    if ck.config is None:
        raise UserError(f"{src}: not a guide-bench model checkpoint (no embedded config)")
    if note is not None and not isinstance(note, dict):
        raise UserError(f"--note must be a JSON object, got {type(note).__name__}")
    half = {k: v.half() if v.is_floating_point() else v for k, v in ck.state_dict.items()}
    extra = {k: json.dumps(v) for k, v in (note or {}).items()}
    ckpt.write_safetensors(dst, half, {**ck.meta, "dtype": "float16", "source": Path(src).name, **extra})
    return Path(dst).stat().st_size
