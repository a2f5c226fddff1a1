"""``occupancy_stats.npz``: a scored run's :class:`OccupancyStats`, so that ``compare`` can resample
two finished runs without reading their predictions or the GT again.

metrics_summary.json holds the numbers and metrics_details.json the pooled PR curves; neither
keeps what a scene bootstrap re-weights (every prediction's sample, score and TP flags, every
sample's GT counts and mIoU voxel counts). This file does, exactly: the arrays of the statistics
unchanged (dtypes kept, so ties sort as in the run), plus ``meta.json`` with the axes' names,
the samples' tokens and the hashes of the inputs, so a reader can tell whose statistics they are.
A zip of ``.npy`` members (no pickle), written atomically and byte-for-byte deterministic.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write, read_npy_member, zip_add_array, zip_add_bytes
from metrics.data_classes import _ARRAY_FIELDS, OccupancyStats

FILENAME = "occupancy_stats.npz"
FORMAT = "guide-bench-occupancy-stats"
VERSION = 1

# field -> (dtype kinds accepted, axes); S samples, P predictions, C classes, T thresholds, K mIoU classes
_LAYOUT = {
    "sample_index": ("iu", ("S",)), "sample_scene": ("U", ("S",)), "n_gt": ("iu", ("S", "C")),
    "pred_sample": ("iu", ("P",)), "pred_inst": ("iu", ("P",)), "pred_label": ("iu", ("P",)),
    "pred_score": ("f", ("P",)), "pred_tp": ("b", ("P", "T")), "pred_iou": ("f", ("P", "T")),
    "miou_tp": ("iu", ("S", "K")), "miou_pred": ("iu", ("S", "K")), "miou_gt": ("iu", ("S", "K")),
}


def write_occupancy_stats(path: str | os.PathLike, stats: OccupancyStats, sample_tokens,
                          inputs: dict | None = None) -> None:
    """Write ``stats`` (not re-weighted) to ``path``. ``sample_tokens``: the GT store's tokens by
    position (``store.sample_token``); ``inputs``: hashes to record, e.g.
    ``{"gt_store_sha256": ..., "predictions_sha256": ...}``."""
    if stats.sample_weight is not None:
        raise UserError("occupancy_stats: re-weighted statistics are not a run's")
    tokens = np.asarray(sample_tokens)
    meta = {"format": FORMAT, "version": VERSION, "class_names": list(stats.class_names),
            "thresholds": [float(t) for t in stats.thresholds], "miou_classes": list(stats.miou_classes),
            "sample_tokens": [str(tokens[i]) for i in stats.sample_index], "inputs": dict(inputs or {})}
    with atomic_write(path) as f, zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zip_add_bytes(zf, "meta.json", json.dumps(meta, sort_keys=True).encode())
        for name in _ARRAY_FIELDS:
            zip_add_array(zf, f"{name}.npy", getattr(stats, name))


def read_occupancy_stats(path: str | os.PathLike) -> tuple[OccupancyStats, dict]:
    """The statistics and the meta dict (``sample_tokens``, ``inputs``, ...) of a stats file;
    ValueError naming the file and the field if it is not one, or inconsistent."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        with zipfile.ZipFile(path) as zf:
            meta = json.loads(zf.read("meta.json"))
            if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                raise UserError(f"{path}: not a guide-bench occupancy statistics file")
            if meta.get("version") != VERSION:
                raise UserError(f"{path}: occupancy statistics version {meta.get('version')!r}, this "
                                 f"guide-bench reads version {VERSION}; score the run again")
            names = set(zf.namelist())
            missing = [f"{n}.npy" for n in _ARRAY_FIELDS if f"{n}.npy" not in names]
            if missing:
                raise UserError(f"{path}: lacks {missing}")
            arrays = {n: read_npy_member(zf, f"{n}.npy") for n in _ARRAY_FIELDS}
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, EOFError, zlib.error) as e:
        raise UserError(f"{path}: corrupt occupancy statistics ({e})") from None
    try:
        axes = {"C": len(meta["class_names"]), "T": len(meta["thresholds"]), "K": len(meta["miou_classes"]),
                "S": len(meta["sample_tokens"]), "P": len(arrays["pred_sample"])}
    except (KeyError, TypeError):
        raise UserError(f"{path}: meta.json lacks class_names, thresholds, miou_classes or "
                         "sample_tokens") from None
    _check(path, arrays, axes)
    stats = OccupancyStats(tuple(meta["class_names"]), tuple(float(t) for t in meta["thresholds"]),
                           tuple(meta["miou_classes"]), **arrays)
    return stats, meta


def _check(path: Path, arrays: dict, axes: dict) -> None:
    for name, (kinds, dims) in _LAYOUT.items():
        a, want = arrays[name], tuple(axes[d] for d in dims)
        if a.dtype.kind not in kinds or a.shape != want:
            raise UserError(f"{path}: field {name} is {a.dtype}{a.shape}, expected kind {kinds!r} of "
                             f"shape {want}")
    if not np.isin(arrays["pred_sample"], arrays["sample_index"]).all():
        raise UserError(f"{path}: field pred_sample names samples that are not in sample_index")
    if len(np.unique(arrays["sample_index"])) != axes["S"]:
        raise UserError(f"{path}: field sample_index has duplicates")
    labels = arrays["pred_label"]
    if labels.size and (labels.min() < 0 or labels.max() >= axes["C"]):
        raise UserError(f"{path}: field pred_label outside 0..{axes['C'] - 1}")
