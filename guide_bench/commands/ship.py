"""``guide-bench ship``: a training checkpoint as shippable float16 weights."""

from __future__ import annotations

import json
from pathlib import Path

from guide_bench.core.errors import UserError

HELP = "write a training checkpoint as float16 weights with its config and provenance (model extra)"
DESCRIPTION = """\
Write RUN/checkpoints/step_N/model.safetensors as float16 safetensors (half the bytes; predict
casts them back to float32), keeping the embedded config and class names and adding --note (a
JSON object, e.g. the training provenance) to the metadata. The same weights give the same bytes.

example:
  guide-bench ship RUN/checkpoints/step_002000/model.safetensors guide-tiny-synth.safetensors \\
      --note '{"trained_on": "synth train preset, seed 0"}'
"""


def add_arguments(parser) -> None:
    parser.add_argument("src", type=Path, help="own checkpoint (model.safetensors of a training run)")
    parser.add_argument("dst", type=Path, help="float16 file to write")
    parser.add_argument("--note", default=None,
                        help="JSON object stored in the metadata (training provenance)")


def run(args) -> int:
    try:
        note = json.loads(args.note) if args.note else None
    except ValueError as e:
        raise UserError(f"--note: not JSON ({e})") from None
    try:
        import torch  # noqa: F401, PLC0415
    except ImportError:
        raise UserError("ship needs torch: pip install -e '.[model]' (from the clone)") from None
    from guide_bench.model.ship import ship  # noqa: PLC0415

    size = ship(args.src, args.dst, note)
    print(f"wrote {args.dst} ({size / 1e6:.1f} MB)")
    return 0
