"""metrics_summary.json / metrics_details.json: the layout the report stage reads (metrics.schema).

Values are raw fractions; NaN (undefined, e.g. a class without GT) is written as JSON null.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from guide_bench import __version__
from guide_bench.core.fileio import atomic_write
from metrics.data_classes import OccupancyResult
from metrics.schema import DETAILS_SCHEMA, SCHEMA_VERSION, SUMMARY_SCHEMA


def build_summary(result: OccupancyResult | None, protocol, inputs: dict, bootstrap: dict | None = None,
                  n_samples: int | None = None, **extra) -> dict:
    """The summary dict; ``inputs``: {"predictions": {"path", "sha256"}, "gt_store": {...}}.
    ``result`` None: a run without instance metrics (``occupancy`` null, ``n_samples`` given)."""
    return {
        "schema": SUMMARY_SCHEMA, "schema_version": SCHEMA_VERSION, "toolkit_version": __version__,
        "protocol": protocol.to_dict(), "inputs": inputs, "voxel_size": protocol.grid.voxel_size,
        "n_samples": result.n_samples if result is not None else n_samples,
        "occupancy": result.summary() if result is not None else None,
        "detection": None, "tracking": None, "bootstrap": bootstrap, **extra,
    }


def build_details(result: OccupancyResult | None, protocol, sample_tokens=None,
                  n_samples: int | None = None) -> dict:
    return {"schema": DETAILS_SCHEMA, "schema_version": SCHEMA_VERSION, "toolkit_version": __version__,
            "protocol": protocol.name, "n_samples": result.n_samples if result is not None else n_samples,
            "occupancy": result.details(sample_tokens) if result is not None else None}


def nan_to_null(x):
    """NaN -> None and numpy scalars -> Python numbers, recursively through dicts, lists and tuples.

    Infinity is left as it is, so the strict ``json.dumps(..., allow_nan=False)`` of
    :func:`write_json` still refuses it rather than writing it as null.
    """
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return None if math.isnan(x) else x
    if isinstance(x, dict):
        return {k: nan_to_null(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [nan_to_null(v) for v in x]
    return x


def write_json(path: str | Path, data: dict) -> None:
    """Atomic, strict JSON (a NaN that slipped through becomes null, never the invalid token NaN)."""
    text = json.dumps(nan_to_null(data), indent=1, allow_nan=False)
    with atomic_write(path, "w") as f:
        f.write(text + "\n")
