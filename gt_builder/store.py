"""Assemble the compact GT store (guide_bench.formats.gt_store, docs/formats.md) from per-sample parts."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gt_builder.build import StorePart
from guide_bench.formats.gt_store import GTStore, write_gt_store


def store_path(out_dir: str | os.PathLike, split: str) -> Path:
    return Path(out_dir) / f"gt_store_{split}.npz"


def _offsets(counts) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(np.asarray(counts, np.int64))]).astype(np.int64)


def _cat(arrays, dtype, tail=()) -> np.ndarray:
    arrays = [np.asarray(a).reshape(-1, *tail) for a in arrays]
    if not arrays:
        return np.zeros((0, *tail), dtype)
    return np.concatenate(arrays).astype(dtype)


def _str(values) -> np.ndarray:
    """A str array; an empty list still gives a 1-d str array (dtype kind U)."""
    return np.array(list(values), dtype=str) if len(values) else np.zeros(0, dtype="<U1")


def _n_bytes(grid_shape) -> int:
    return (int(np.prod(grid_shape)) + 7) // 8


def assemble_store(parts: Sequence[StorePart], meta: dict) -> GTStore:
    """Samples in evaluation order (timestamp, then token so equal timestamps stay deterministic)."""
    parts = sorted(parts, key=lambda p: (p.timestamp, p.token))
    n_vox = [int(c) for p in parts for c in p.vox_counts]
    return GTStore(
        meta=dict(meta),
        sample_token=_str([p.token for p in parts]),
        scene_name=_str([p.scene_name for p in parts]),
        scene_token=_str([p.scene_token for p in parts]),
        lidar_token=_str([p.lidar_token for p in parts]),
        timestamp=np.array([p.timestamp for p in parts], np.int64),
        ego2global_translation=_cat([p.ego2global_translation for p in parts], np.float64, (3,)),
        ego2global_rotation=_cat([p.ego2global_rotation for p in parts], np.float64, (4,)),
        inst_offsets=_offsets([len(p.inst_label) for p in parts]),
        inst_label=_cat([p.inst_label for p in parts], np.int64),
        inst_id=_cat([p.inst_id for p in parts], np.int64),
        inst_ann_token=_str([t for p in parts for t in p.inst_ann_token.tolist()]),
        inst_box=_cat([p.inst_box for p in parts], np.float64, (7,)),
        inst_num_lidar_pts=_cat([p.inst_num_lidar_pts for p in parts], np.int64),
        vox_offsets=_offsets(n_vox),
        vox_index=_cat([p.vox_index for p in parts], np.int32),  # grid indices fit int32: half the memory
        camera_bits=_cat([p.camera_bits for p in parts], np.uint8, (_n_bytes(meta["grid_shape"]),)),
        fg_offsets=_offsets([len(p.fg_index) for p in parts]),
        fg_index=_cat([p.fg_index for p in parts], np.int32),
        fg_class=_cat([p.fg_class for p in parts], np.uint8),
    )


def write_store(out_dir: str | os.PathLike, split: str, parts: Sequence[StorePart], meta: dict) -> Path:
    path = store_path(out_dir, split)
    write_gt_store(path, assemble_store(parts, meta))
    return path
