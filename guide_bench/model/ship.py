"""Write a training checkpoint as the shipped weights: float16 safetensors (half the bytes; the
loader casts back to the model's float32), the config, class names and provenance in the metadata.

    python -m guide_bench.model.ship RUN/checkpoints/step_N/model.safetensors OUT.safetensors
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from guide_bench.model import checkpoint as ckpt


def ship(src: Path, dst: Path, note: dict | None = None) -> int:
    sd, meta = ckpt.read_state_dict(src)
    if meta.get("format") != ckpt.FORMAT or "config" not in meta:
        raise ValueError(f"{src}: not a guide-bench model checkpoint (no embedded config)")
    half = {k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in sd.items()}
    extra = {k: json.dumps(v) for k, v in (note or {}).items()}
    meta = {**meta, "dtype": "float16", "source": src.name, **extra}
    from safetensors.torch import save  # noqa: PLC0415

    from guide_bench.core.fileio import atomic_write  # noqa: PLC0415

    with atomic_write(dst) as f:
        f.write(save(half, metadata=meta))
    return dst.stat().st_size


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m guide_bench.model.ship", description=__doc__)
    p.add_argument("src", type=Path)
    p.add_argument("dst", type=Path)
    p.add_argument("--note", default=None, help="JSON object stored in the metadata (training provenance)")
    a = p.parse_args(argv)
    size = ship(a.src, a.dst, json.loads(a.note) if a.note else None)
    print(f"wrote {a.dst} ({size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
