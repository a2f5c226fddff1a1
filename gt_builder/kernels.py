"""Numba kernels of build-gt: points in rotated boxes over candidate voxels, the two passes.

Grids are flat C-order ``[x, y, z]`` arrays; a box visits only the voxels of its index range
(its axis-aligned hull, see ``EgoBoxes.index_ranges``). The inside test is nuScenes'
``points_in_box``: with p1 a corner and i, j, k the edges from it, a point p is inside when
``0 <= i.(p - p1) <= i.i`` and the same for j and k, inclusive, in float64 on the float32
voxel centres. Dot products are plain left-to-right sums of products (no FMA).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _inside(geo, b, px, py, pz):
    v0 = px - geo[b, 0]
    v1 = py - geo[b, 1]
    v2 = pz - geo[b, 2]
    iv = geo[b, 3] * v0 + geo[b, 4] * v1 + geo[b, 5] * v2
    if iv < 0.0 or iv > geo[b, 12]:
        return False
    jv = geo[b, 6] * v0 + geo[b, 7] * v1 + geo[b, 8] * v2
    if jv < 0.0 or jv > geo[b, 13]:
        return False
    kv = geo[b, 9] * v0 + geo[b, 10] * v1 + geo[b, 11] * v2
    return 0.0 <= kv <= geo[b, 14]


@njit(cache=True)
def pass1(sem, inst, open_, cx, cy, cz, geo, rng, box_cls, box_code, box_id, none_id, next_id, out_id):
    """Pass 1, boxes in order: an open voxel (a candidate not yet taken) inside box b, of the
    box's class, gets the box's id (``box_id[b]``, or the running ``next_id`` when it is >= 0)
    and is closed; a general object (``box_code[b] >= 0``) also relabels it. ``out_id[b]``
    gets the id of a box that took a voxel, else ``none_id``. Returns the next running id.
    On return ``open_`` holds the voxels pass 2 may still give an id."""
    ny = cy.shape[0]
    nz = cz.shape[0]
    for b in range(geo.shape[0]):
        ident = box_id[b] if next_id < 0 else next_id
        cls = box_cls[b]
        code = box_code[b]
        taken = 0
        for x in range(rng[b, 0, 0], rng[b, 0, 1] + 1):
            px = np.float64(cx[x])
            for y in range(rng[b, 1, 0], rng[b, 1, 1] + 1):
                py = np.float64(cy[y])
                base = (x * ny + y) * nz
                for z in range(rng[b, 2, 0], rng[b, 2, 1] + 1):
                    f = base + z
                    if not open_[f] or sem[f] != cls:
                        continue
                    if _inside(geo, b, px, py, np.float64(cz[z])):
                        inst[f] = ident
                        open_[f] = False
                        if code >= 0:
                            sem[f] = code
                        taken += 1
        if taken > 0:
            out_id[b] = ident
            if next_id >= 0:
                next_id += 1
        else:
            out_id[b] = none_id
    return next_id


@njit(cache=True)
def _pass2(sem, inst, open_, cx, cy, cz, geo, rng, centre, box_cls, box_code, box_id, nearest, best):
    """Pass 2 over the voxels still open after pass 1, for each recorded (enlarged) box in
    order: an open voxel inside it whose current semantics equal the box's class gets its id
    (later boxes overwrite: last wins) unless ``nearest``, where it goes to the box whose centre
    is strictly closest (ties: the earlier box). General objects relabel what they take.
    The squared distance is float64; ``best`` keeps it in its own dtype (float32 for SparseOcc,
    whose tool stores the best distance in a float32 array), and the next box compares its
    float64 distance with ``>=`` against that stored value."""
    ny = cy.shape[0]
    nz = cz.shape[0]
    for b in range(geo.shape[0]):
        cls = box_cls[b]
        code = box_code[b]
        for x in range(rng[b, 0, 0], rng[b, 0, 1] + 1):
            px = np.float64(cx[x])
            for y in range(rng[b, 1, 0], rng[b, 1, 1] + 1):
                py = np.float64(cy[y])
                base = (x * ny + y) * nz
                for z in range(rng[b, 2, 0], rng[b, 2, 1] + 1):
                    f = base + z
                    if not open_[f] or sem[f] != cls:
                        continue
                    pz = np.float64(cz[z])
                    if not _inside(geo, b, px, py, pz):
                        continue
                    if nearest:
                        d0 = centre[b, 0] - px
                        d1 = centre[b, 1] - py
                        d2 = centre[b, 2] - pz
                        d = (d0 * d0 + d1 * d1) + d2 * d2
                        if d >= best[f]:
                            continue
                        best[f] = d
                    inst[f] = box_id[b]
                    if code >= 0:
                        sem[f] = code


def run_passes(sem, cand, centres, geo1, rng1, geo2, rng2, centre, box_cls, box_code, box_id,
               none_id: int, sequential: bool, nearest: bool, best_dtype=np.float64):
    """Both passes on a flat copy of the semantics and a flat candidate mask (both modified);
    returns (semantics, instances, ids of the boxes (none_id: took no voxel), next running id).
    ``best_dtype``: what the nearest rule stores its best distance in (float32: SparseOcc)."""
    n = sem.shape[0]
    inst = np.full(n, none_id, np.int64)
    out_id = np.empty(len(box_cls), np.int64)
    cx, cy, cz = centres
    open_ = cand
    next_id = pass1(sem, inst, open_, cx, cy, cz, geo1, rng1, box_cls, box_code, box_id,
                     none_id, 1 if sequential else -1, out_id)
    rec = np.flatnonzero(out_id != none_id)
    best = np.full(n if nearest else 1, 1e8, best_dtype)
    if len(rec):
        _pass2(sem, inst, open_, cx, cy, cz, np.ascontiguousarray(geo2[rec]), np.ascontiguousarray(rng2[rec]),
               np.ascontiguousarray(centre[rec]), np.ascontiguousarray(box_cls[rec]),
               np.ascontiguousarray(box_code[rec]), np.ascontiguousarray(out_id[rec]), nearest, best)
    return sem, inst, out_id, next_id
