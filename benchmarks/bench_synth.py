"""The synthetic world's kernels against numpy references, and one whole sample render.

    python -m benchmarks synth [--quick]
"""

from __future__ import annotations

import numpy as np

from benchmarks.harness import compare
from guide_bench.core.protocol import load_protocol
from guide_bench.synth import sensors, voxel
from guide_bench.synth.render import render
from guide_bench.synth.world import build_scene


def run(quick: bool = False):
    from benchmarks.reference.synth import cast_rays_reference, fill_reference  # bench-only import

    grid = load_protocol().grid
    scene = build_scene("bench", 4, np.random.default_rng(0), 1.5, load_protocol())
    frame = render(scene, 1)
    occupied = frame.semantics != load_protocol().occ3d_index("free")
    origin = np.array(sensors.LIDAR_TRANSLATION)
    dirs = sensors.lidar_rays()
    if quick:
        dirs = dirs[::8]

    def check_mask(fast, ref):
        if not np.array_equal(fast, ref):
            raise AssertionError(f"ray masks differ in {(fast != ref).sum()} voxels")

    out = [compare(f"cast {len(dirs)} lidar rays (numba vs numpy lock-step)",
                   lambda: voxel.cast_rays(occupied, origin, dirs, grid)[0],
                   lambda: cast_rays_reference(occupied, origin, dirs, grid), check_mask,
                   repeat=5, reference_repeat=2)]
    rng = np.random.default_rng(1)
    n = 20 if quick else 100
    boxes = np.column_stack([rng.uniform(-38, 38, (n, 2)), rng.uniform(-0.5, 2.0, n),
                             rng.uniform(0.3, 5.0, (n, 3)), rng.uniform(-np.pi, np.pi, n)])

    def fill():
        sem = np.full(grid.shape, 255, np.uint8)
        voxel.fill_boxes(sem, np.zeros(grid.shape, np.int32), boxes, np.arange(n), np.arange(n), grid)
        return sem

    def check_fill(fast, ref):
        if not np.array_equal(fast, ref):
            raise AssertionError("box fills differ")

    out.append(compare(f"fill {n} oriented boxes (numba vs numpy)", fill,
                       lambda: fill_reference(boxes, grid, overlap=False), check_fill,
                       repeat=5, reference_repeat=2))
    out.append(compare("render one sample (ground, shapes, lidar + 6 camera masks, sweep)",
                       lambda: render(scene, 2), repeat=3 if quick else 5))
    return out
