"""Ground truth at voxel sizes finer than the GT store's (for scoring splatted Gaussians).

The GT of a finer grid (0.2 m, 0.1 m over the same range) is the 0.4 m GT with each voxel
split into its f^3 sub-voxels (f = 0.4 / voxel size): an instance's voxels, the camera mask
and the foreground voxels alike. So a prediction that reproduces the 0.4 m GT exactly scores
the same at every size, and what a finer size measures is how well the prediction follows
the 0.4 m voxels' faces. Numbers computed this way are labelled with their voxel size
(``voxel_size`` in metrics_summary.json); they are not comparable with 0.4 m numbers.

:class:`FineGTStore` is lazy: a sample's arrays are split when scoring reads them, so a
0.1 m GT (64 times the voxels) is never held for the whole split.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import Protocol
from guide_bench.formats.gt_store import GTStore


def protocol_at(protocol: Protocol, voxel_size: float) -> Protocol:
    """The protocol with its grid at ``voxel_size`` (same range); every other rule unchanged."""
    return dataclasses.replace(protocol, grid=protocol.grid.scaled(voxel_size))


def split_factor(coarse: float, fine: float) -> int:
    f = coarse / fine
    if fine <= 0 or abs(f - round(f)) > 1e-9 or round(f) < 1:
        raise UserError(f"voxel size {fine} m must divide the GT's {coarse} m (e.g. 0.2, 0.1)")
    return int(round(f))


def sub_voxels(index: np.ndarray, coarse_shape, f: int) -> np.ndarray:
    """Fine linear indices of the f^3 sub-voxels of each coarse voxel of ``index``, grouped
    per coarse voxel in its order (f^3 consecutive entries each)."""
    x, y, z = np.unravel_index(np.asarray(index, dtype=np.int64), coarse_shape)
    a = np.arange(f)
    fx = (x[:, None] * f + a)[:, :, None, None]
    fy = (y[:, None] * f + a)[:, None, :, None]
    fz = (z[:, None] * f + a)[:, None, None, :]
    return ((fx * (coarse_shape[1] * f) + fy) * (coarse_shape[2] * f) + fz).reshape(-1)


def split_voxels(index: np.ndarray, coarse_shape, f: int) -> np.ndarray:
    """Sorted fine linear indices of the sub-voxels of the coarse voxels ``index``."""
    return np.sort(sub_voxels(index, coarse_shape, f))


def split_mask(mask: np.ndarray, coarse_shape, f: int) -> np.ndarray:
    """A flat coarse boolean mask as the flat fine mask (each voxel repeated f times per axis)."""
    m = np.asarray(mask, dtype=bool).reshape(coarse_shape)
    return np.repeat(np.repeat(np.repeat(m, f, 0), f, 1), f, 2).reshape(-1)


class _SplitIndex:
    """``store.vox_index`` of the fine grid, split on slicing. Every coarse voxel becomes f^3
    fine ones, so fine offsets are coarse offsets times f^3; each instance's segment of a
    slice comes back sorted (as the GT store's are)."""

    def __init__(self, coarse: np.ndarray, fine_offsets: np.ndarray, coarse_shape, f: int):
        self.coarse, self.shape, self.f, self.f3 = coarse, coarse_shape, f, f**3
        self.bounds = fine_offsets  # the instances' offsets into the fine index

    def __len__(self) -> int:
        return len(self.coarse) * self.f3

    def __getitem__(self, sl):
        if not isinstance(sl, slice) or sl.step not in (None, 1):
            raise UserError("the fine GT index supports contiguous slices only")
        a, b, _ = sl.indices(len(self))
        ca, cb = a // self.f3, -(-b // self.f3)
        fine = sub_voxels(self.coarse[ca:cb], self.shape, self.f)[a - ca * self.f3 : b - ca * self.f3]
        cuts = self.bounds[(self.bounds > a) & (self.bounds < b)] - a
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(fine)]):
            fine[lo:hi].sort()
        return fine


class _SplitCamera:
    """``store.camera_bits`` of the fine grid: ``[s]`` unpacks, splits and repacks one sample."""

    def __init__(self, store: GTStore, f: int):
        self.store, self.f = store, f

    def __len__(self) -> int:
        return self.store.n_samples

    def __getitem__(self, s):
        return np.packbits(split_mask(self.store.camera_mask(int(s)), self.store.grid_shape, self.f))


class FineGTStore:
    """A GT store seen at a finer voxel size; offers what scoring reads (metrics.accumulate)."""

    def __init__(self, store: GTStore, coarse_voxel: float, voxel_size: float):
        self.base = store
        self.f = split_factor(coarse_voxel, voxel_size)
        f, f3 = self.f, self.f**3
        cs = tuple(store.grid_shape)
        self.meta = dict(store.meta, grid_shape=[n * f for n in cs], voxel_size=voxel_size,
                         fine_gt=fine_gt_label(voxel_size, coarse_voxel))
        for name in ("sample_token", "scene_name", "scene_token", "lidar_token", "timestamp",
                     "ego2global_translation", "ego2global_rotation", "inst_offsets", "inst_label",
                     "inst_id", "inst_ann_token", "inst_box", "inst_num_lidar_pts"):
            setattr(self, name, getattr(store, name))
        self.vox_offsets = store.vox_offsets * f3
        self.vox_index = _SplitIndex(store.vox_index, self.vox_offsets, cs, f)
        self.camera_bits = _SplitCamera(store, f)

    @property
    def n_samples(self) -> int:
        return self.base.n_samples

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        return tuple(self.meta["grid_shape"])

    def instances(self, s: int) -> slice:
        return self.base.instances(s)

    def voxels(self, n: int) -> np.ndarray:
        return split_voxels(self.base.voxels(n), self.base.grid_shape, self.f)

    def camera_mask(self, s: int) -> np.ndarray:
        return split_mask(self.base.camera_mask(s), self.base.grid_shape, self.f)

    def foreground(self, s: int) -> tuple[np.ndarray, np.ndarray]:
        idx, cls = self.base.foreground(s)
        fine = sub_voxels(idx, self.base.grid_shape, self.f)
        order = np.argsort(fine, kind="stable")
        return fine[order], np.repeat(cls, self.f**3)[order]

    def n_instances_per_sample(self) -> np.ndarray:
        return self.base.n_instances_per_sample()


def fine_gt_label(voxel_size: float, coarse: float) -> str:
    f = split_factor(coarse, voxel_size)
    return f"GT at {voxel_size:g} m: each {coarse:g} m GT voxel split into its {f**3} sub-voxels"


def at_voxel_size(preds, store: GTStore, protocol: Protocol, voxel_size: float):
    """(protocol, store) for scoring Gaussian ``preds`` (a PredictionFile materialized on the grid
    at ``voxel_size``) at ``voxel_size``: the GT is split (score --voxel-size)."""
    if not preds.has_gaussians:
        raise UserError(f"--voxel-size {voxel_size}: only Gaussian predictions can be scored at a "
                         f"voxel size other than the GT's {protocol.grid.voxel_size} m (voxel sets are "
                         "on its grid)")
    fine = protocol_at(protocol, voxel_size)
    fine_store = FineGTStore(store, protocol.grid.voxel_size, voxel_size)
    return fine, fine_store
