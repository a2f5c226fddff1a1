"""Gaussian splatting engine: Gaussians -> voxel sets (numba), Gaussian fit, finer-grid GT.

- :mod:`guide_bench.splat.splatting`: the public splat API (validation, batching) re-exported here;
- :mod:`guide_bench.splat.kernels`: its private numba kernels;
- :mod:`guide_bench.splat.gaussian_fit`: K Gaussians fitted to an instance's voxels (ceiling);
- :mod:`guide_bench.splat.fine_gt`: the GT store seen at 0.2 / 0.1 m (``score --voxel-size``).
"""

from guide_bench.splat.splatting import (
    CONVENTIONS,
    box_footprint,
    guide_cuda_centre_voxel,
    guide_cuda_geometry,
    splat_instances,
    support_qcut,
    voxelizer,
)

__all__ = ["CONVENTIONS", "box_footprint", "guide_cuda_centre_voxel", "guide_cuda_geometry",
           "splat_instances", "support_qcut", "voxelizer"]
