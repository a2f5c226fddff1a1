"""Box geometry of build-gt: a sample's boxes in the ego frame, ready for the kernels.

:func:`ego_box_geometry` takes a sample's LIDAR-frame boxes into the ego frame the way the
released GUIDE tool does (a devkit ``Box`` of size ``(l, w, h)`` turned by ``yaw + pi/2``,
rotated and shifted by lidar2ego), as closed-form float64 arithmetic over all boxes at once.
The points_in_box parameters, the voxel centres and the voxels of an ego box
(:func:`guide_bench.core.geometry.box_voxels`, what ``ceiling --repr box`` and the model use)
are in the core geometry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from guide_bench.core.geometry import (
    box_index_ranges,
    points_in_box_edges,
    quat_mul,
    quat_to_matrix,
    rows_times,
)
from guide_bench.core.protocol import Grid

if TYPE_CHECKING:
    from gt_builder.loaders import SampleInput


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
        return points_in_box_edges(self.centre, self.rotation, self._half(enlarge))

    def index_ranges(self, g: Grid, enlarge: float = 0.0) -> np.ndarray:
        """(N, 3, 2) inclusive voxel index range per axis of grid ``g`` that holds every voxel a
        box can contain (its axis-aligned hull, padded by one voxel against rounding), clipped."""
        return box_index_ranges(self.centre, self.rotation, self._half(enlarge), g)

    def _half(self, enlarge: float) -> np.ndarray:
        return self.half + enlarge / 2.0 if enlarge else self.half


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
