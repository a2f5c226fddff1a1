"""Box geometry of build-gt: boxes in the ego frame and which voxel centres they hold.

:func:`ego_box_geometry` takes a sample's LIDAR-frame boxes into the ego frame the way the
released GUIDE tool does (a devkit ``Box`` of size ``(l, w, h)`` turned by ``yaw + pi/2``,
rotated and shifted by lidar2ego), as closed-form float64 arithmetic over all boxes at once;
:func:`box_voxels` is the same points_in_box test for ego boxes, voxel set by voxel set
(what ``guide-bench ceiling`` predicts for the box representation).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from guide_bench.core.geometry import quat_mul, quat_to_matrix, rows_times
from guide_bench.core.protocol import Grid

if TYPE_CHECKING:
    from gt_builder.loaders import SampleInput


def voxel_centres(g: Grid, centres_dtype: str = "float32") -> tuple[np.ndarray, ...]:
    """Voxel centres per axis as the released tool computes them: ``(i + 0.5) / n * size + lo``
    with every term float32 (torch.linspace then float32 arithmetic)."""
    if centres_dtype != "float32":
        raise ValueError(f"build_gt.centres_dtype {centres_dtype!r}: only float32 centres are implemented")
    f = np.float32
    out = []
    for lo, hi, n in zip(g.range_min, g.range_max, g.shape):
        t = (np.arange(n, dtype=f) + f(0.5)) / f(n)
        out.append(np.ascontiguousarray(t * f(hi - lo) + f(lo), dtype=f))
    return tuple(out)


@dataclass(frozen=True)
class EgoBoxes:
    """Boxes in the ego frame, ready for the kernels.

    ``geo[b]`` = ``p1 (3), i (3), j (3), k (3), i.i, j.j, k.k`` of the nuScenes points_in_box
    test (p1 the corner the edges i, j, k start from); ``box7`` = ``[x, y, z, l, w, h, yaw]``.
    """

    centre: np.ndarray  # (N, 3)
    rotation: np.ndarray  # (N, 3, 3) of the devkit Box (yaw + pi/2, then lidar2ego)
    half: np.ndarray  # (N, 3) half extents along the Box's own x, y, z
    box7: np.ndarray  # (N, 7)

    def geometry(self, enlarge: float = 0.0) -> np.ndarray:
        """(N, 15) float64 points_in_box parameters; ``enlarge`` is added to each of w, l, h."""
        half = self.half + enlarge / 2.0 if enlarge else self.half
        R, c = self.rotation, self.centre
        hx, hy, hz = half[:, 0:1], half[:, 1:2], half[:, 2:3]

        def corner(sx, sy, sz):  # R @ (sx hx, sy hy, sz hz) + c, written out
            return (R[:, :, 0] * (sx * hx) + R[:, :, 1] * (sy * hy) + R[:, :, 2] * (sz * hz)) + c

        p1 = corner(1, 1, 1)
        i = corner(-1, 1, 1) - p1
        j = corner(1, -1, 1) - p1
        k = corner(1, 1, -1) - p1
        dots = [(e * e).sum(axis=1, keepdims=True) for e in (i, j, k)]
        return np.ascontiguousarray(np.concatenate([p1, i, j, k, *dots], axis=1), dtype=np.float64)

    def index_ranges(self, g: Grid, enlarge: float = 0.0) -> np.ndarray:
        """(N, 3, 2) inclusive voxel index range per axis of grid ``g`` that holds every voxel a
        box can contain (its axis-aligned hull, padded by one voxel against rounding), clipped."""
        half = self.half + enlarge / 2.0 if enlarge else self.half
        ext = np.einsum("nij,nj->ni", np.abs(self.rotation), half)
        lo, vs = np.asarray(g.range_min), g.voxel_size
        shape = np.asarray(g.shape)
        first = np.floor((self.centre - ext - lo) / vs - 0.5).astype(np.int64) - 1
        last = np.ceil((self.centre + ext - lo) / vs - 0.5).astype(np.int64) + 1
        first = np.clip(first, 0, shape - 1)
        last = np.clip(last, -1, shape - 1)
        bad = ~np.isfinite(self.centre).all(axis=1)
        last[bad] = -1  # a non-finite box visits nothing (and is rejected earlier anyway)
        return np.ascontiguousarray(np.stack([first, last], axis=2))


def ego_box_geometry(sample: SampleInput) -> EgoBoxes:
    """Boxes of ``sample`` (LIDAR frame, infos layout) in the ego frame of its LIDAR_TOP keyframe."""
    gt = np.asarray(sample.gt_boxes, dtype=np.float64).reshape(-1, 7)
    n = len(gt)
    # The released tool builds Box(centre, size=(l, w, h), Quaternion(z, -yaw - pi/2).inverse):
    # its own x axis points at yaw + pi/2 and carries the box width.
    theta = -gt[:, 6] - np.pi / 2
    q_box = np.stack([np.cos(theta / 2), np.zeros(n), np.zeros(n), -np.sin(theta / 2)], axis=1)
    q_l2e = np.broadcast_to(np.asarray(sample.lidar2ego_rotation, np.float64), (n, 4))
    R_l2e = quat_to_matrix(np.asarray(sample.lidar2ego_rotation, np.float64))
    centre = rows_times(gt[:, :3], R_l2e.T) + np.asarray(sample.lidar2ego_translation, np.float64)
    rotation = quat_to_matrix(quat_mul(q_l2e, q_box))
    half = np.stack([gt[:, 4], gt[:, 3], gt[:, 5]], axis=1) / 2.0
    heading = rows_times(np.stack([np.cos(gt[:, 6]), np.sin(gt[:, 6]), np.zeros(n)], axis=1), R_l2e.T)
    yaw = np.arctan2(heading[:, 1], heading[:, 0])
    box7 = np.concatenate([centre, gt[:, 3:6], yaw[:, None]], axis=1)
    return EgoBoxes(centre.reshape(n, 3), rotation.reshape(n, 3, 3), half.reshape(n, 3), box7.reshape(n, 7))


def box_voxels(boxes: np.ndarray, grid: Grid, centres: tuple | None = None) -> list[np.ndarray]:
    """Sorted linear indices of the voxels whose float32 centres are inside each box
    ``[x, y, z, l, w, h, yaw]`` (points_in_box: 0 <= i.(p - p1) <= i.i for the three edges
    i, j, k from a corner p1, inclusive), as build-gt tests voxels."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    centres = centres or voxel_centres(grid)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rot = np.zeros((len(boxes), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    eb = EgoBoxes(boxes[:, :3], rot, boxes[:, 3:6] / 2.0, boxes)
    geo, ranges = eb.geometry(), eb.index_ranges(grid)  # ranges: inclusive, per axis
    out = []
    for b in range(len(boxes)):
        ax = [np.arange(ranges[b, a, 0], ranges[b, a, 1] + 1) for a in range(3)]
        if any(len(a) == 0 for a in ax):
            out.append(np.zeros(0, dtype=np.int64))
            continue
        ix, iy, iz = np.meshgrid(*ax, indexing="ij")
        p = [centres[0][ix].astype(np.float64), centres[1][iy].astype(np.float64),
             centres[2][iz].astype(np.float64)]
        v = [p[a] - geo[b, a] for a in range(3)]
        inside = np.ones(ix.shape, dtype=bool)
        for e in range(3):  # edges i, j, k: columns 3..11, squared lengths 12..14
            d = geo[b, 3 + 3 * e] * v[0] + geo[b, 4 + 3 * e] * v[1] + geo[b, 5 + 3 * e] * v[2]
            inside &= (d >= 0.0) & (d <= geo[b, 12 + e])
        out.append(np.ravel_multi_index((ix[inside], iy[inside], iz[inside]), grid.shape).astype(np.int64))
    return out
