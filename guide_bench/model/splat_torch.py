"""Differentiable Gaussian splat in torch, on a per-instance voxel crop (for the voxel loss).

The probabilities equal those of the numba ``guide_bench.splat.splat_instances`` on the same
inputs (docs/splat.md, tested against it with ``return_probs``):

- ``exact``: ``Sigma = R S^2 R^T`` at true voxel centres ``lo + (i + 0.5) * vs``; Gaussian k
  counts where ``q_k <= 2 ln(K / tolerance)`` (K = the instance's valid Gaussians);
- ``guide-cuda``: ``Sigma = R^T S^2 R``; box-relative float32 evaluation points and local
  means clamped to the crop; cube support of ``max(1, ceil(max_scale / vs))`` cells around the
  Gaussian's crop cell; p only inside the box footprint AND the crop window; footprint of the
  0.8-scaled box set to p = 1 for the fill classes.

``p = 1 - prod_k (1 - p_k)`` with ``p_k = exp(-q_k / 2)``. Every instance is evaluated on a
crop of ``size`` voxels starting at grid voxel ``origin`` (may stick out of the grid: such
voxels come back with ``inside`` False), so memory is N x K x crop, never a grid per instance.
The integer parts (cells, supports, footprints) are not differentiable and come from the
numba module's own helpers, so both sides agree on them bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import Grid, Protocol


def quat_to_rot(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions w, x, y, z (normalised here) -> (..., 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, -1).reshape(*q.shape[:-1], 3, 3)


def _mahalanobis(d: torch.Tensor, scales: torch.Tensor, rot: torch.Tensor, conjugate: bool) -> torch.Tensor:
    """q = d^T Sigma^-1 d. d (N, K, V, 3), scales (N, K, 3), rot (N, K, 3, 3).
    exact: Sigma^-1 = R S^-2 R^T -> q = |S^-1 R^T d|^2; conjugate: R^T <-> R."""
    r = rot if conjugate else rot.transpose(-1, -2)
    local = torch.einsum("nkab,nkvb->nkva", r, d)
    return ((local / scales[:, :, None, :]) ** 2).sum(-1)


def _crop_index(origin: np.ndarray, size) -> np.ndarray:
    """(N, V, 3) grid voxel indices of every crop voxel, C order over the crop."""
    sx, sy, sz = size
    ii, jj, kk = np.meshgrid(np.arange(sx), np.arange(sy), np.arange(sz), indexing="ij")
    rel = np.stack([ii, jj, kk], -1).reshape(-1, 3)
    return np.asarray(origin, dtype=np.int64)[:, None, :] + rel[None]


def splat_probs(means, scales, rotations, grid: Grid, origin, size, convention: str = "exact",
                valid=None, tolerance: float | None = None, labels=None, boxes=None, *,
                protocol: Protocol):
    """Instance probabilities on crops.

    means, scales (N, K, 3), rotations (N, K, 4) torch tensors (any float dtype; gradients
    flow to them); origin (N, 3) int grid voxel of each crop's first voxel; size (sx, sy, sz).
    valid (N, K) bool (None: all). guide-cuda also needs labels (N,) and boxes (N, 7) ego
    ``[x, y, z, l, w, h, yaw]`` (numpy or torch; used as constants).
    Returns ``probs`` (N, sx, sy, sz) and ``inside`` (N, sx, sy, sz) bool: the crop voxels
    where the numba splat defines p (inside the grid; for guide-cuda also inside the box
    footprint). Outside ``inside`` probs are 0.
    """
    n, k = means.shape[:2]
    size = tuple(int(s) for s in size)
    dev, dt = means.device, means.dtype
    if valid is None:
        valid = torch.ones(n, k, dtype=torch.bool, device=dev)
    else:
        valid = torch.as_tensor(valid, dtype=torch.bool, device=dev)
    origin = np.asarray(origin, dtype=np.int64).reshape(n, 3)
    idx = _crop_index(origin, size)  # (N, V, 3)
    shape = np.asarray(grid.shape)
    in_grid = ((idx >= 0) & (idx < shape)).all(-1)
    # Padding may hold anything (NaN): neutral values, then masked out.
    safe_means = torch.where(valid[..., None], means, torch.zeros((), dtype=dt, device=dev))
    safe_scales = torch.where(valid[..., None], scales, torch.ones((), dtype=dt, device=dev))
    safe_rot = torch.where(valid[..., None], rotations,
                           torch.tensor([1.0, 0, 0, 0], dtype=dt, device=dev))
    rot = quat_to_rot(safe_rot)
    if convention == "exact":
        tol = protocol.splat.exact_tolerance if tolerance is None else float(tolerance)
        lo = torch.tensor(grid.range_min, dtype=dt, device=dev)
        centres = lo + (torch.as_tensor(idx, device=dev).to(dt) + 0.5) * float(grid.voxel_size)
        d = centres[:, None] - safe_means[:, :, None, :]
        q = _mahalanobis(d, safe_scales, rot, conjugate=False)
        n_valid = valid.sum(1).clamp_min(1).to(dt)
        qcut = 2.0 * torch.log(n_valid / tol)  # support_qcut per instance
        use = valid[:, :, None] & (q <= qcut[:, None, None])
        inside = in_grid
        fill = np.zeros_like(in_grid)
    elif convention == "guide-cuda":
        if labels is None or boxes is None:
            raise UserError("splat_probs: convention 'guide-cuda' needs labels and boxes")
        q, use, inside, fill = _guide_cuda_terms(safe_means, safe_scales, rot, valid, grid, idx, in_grid,
                                                 labels, boxes, protocol)
    else:
        raise UserError(f"splat_probs: unknown convention {convention!r}")
    pk = torch.where(use, torch.exp(-0.5 * q), torch.zeros((), dtype=dt, device=dev))
    p = 1.0 - torch.prod(1.0 - pk, dim=1)  # (N, V)
    inside_t = torch.as_tensor(inside, device=dev)
    p = torch.where(torch.as_tensor(fill, device=dev), torch.ones((), dtype=dt, device=dev), p)
    p = torch.where(inside_t, p, torch.zeros((), dtype=dt, device=dev))
    return p.reshape(n, *size), inside_t.reshape(n, *size)


def _guide_cuda_terms(means, scales, rot, valid, grid, idx, in_grid, labels, boxes, protocol):
    """q, support mask (N, K, V), defined mask and fill mask (N, V) of the released kernel."""
    from guide_bench.splat import box_footprint, guide_cuda_centre_voxel, guide_cuda_geometry  # noqa: PLC0415

    dev, dt = means.device, means.dtype
    f32 = np.float32
    sp = protocol.splat
    vs = float(grid.voxel_size)
    inv = f32(1.0) / f32(vs)
    boxes = np.asarray(boxes.detach().cpu() if torch.is_tensor(boxes) else boxes, dtype=np.float64)
    labels = np.asarray(labels.cpu() if torch.is_tensor(labels) else labels, dtype=np.int64)
    nc, half, half_m, pts, lut = guide_cuda_geometry(grid, protocol)
    win = guide_cuda_centre_voxel(boxes[:, :3], grid, protocol) - half  # (N, 3)
    rel = idx - win[:, None, :]  # crop cell of every voxel
    in_win = ((rel >= 0) & (rel < nc)).all(-1)
    relc = np.clip(rel, 0, nc - 1)
    point = np.stack([pts[a][relc[..., a]] for a in range(3)], -1)  # float32 values, box-relative
    cell = np.stack([lut[a][relc[..., a]] for a in range(3)], -1)
    reg = box_footprint(boxes, grid)
    in_fp = np.ones_like(in_grid)
    for a in range(3):
        in_fp &= (idx[..., a] >= reg[:, None, 2 * a]) & (idx[..., a] < reg[:, None, 2 * a + 1])
    fill_cls = np.array([c in sp.guide_cuda_fill_classes for c in protocol.detection_classes])
    fb = box_footprint(boxes, grid, sp.guide_cuda_fill_scale)
    fill = np.ones_like(in_grid)
    for a in range(3):
        fill &= (idx[..., a] >= fb[:, None, 2 * a]) & (idx[..., a] < fb[:, None, 2 * a + 1])
    fill &= fill_cls[labels][:, None] & in_fp
    # Local means clamped inside the crop (float32 as the kernel), their cells and radii.
    clamp = torch.as_tensor((half_m - sp.guide_cuda_mean_clamp_margin).astype(f32), device=dev)
    centre = torch.as_tensor(boxes[:, :3], device=dev)  # float64, as the numba side subtracts
    local32 = (means.double() - centre[:, None, :]).float().clamp(-clamp, clamp)
    # The kernel's float32 local mean as the value, gradients through the working dtype.
    local = torch.maximum(torch.minimum(means - centre[:, None, :].to(dt), clamp.to(dt)), -clamp.to(dt))
    local = local + (local32.to(dt) - local).detach()
    with torch.no_grad():
        l32 = local32.cpu().numpy().astype(f32)
        gvox = ((l32 - (-half_m).astype(f32)) * inv).astype(np.int64)  # (N, K, 3)
        max_scale = scales.max(-1).values.float().cpu().numpy().astype(f32)
        radius = np.maximum(np.ceil(max_scale * inv).astype(np.int64), 1)  # (N, K)
    near = (np.abs(cell[:, None, :, :] - gvox[:, :, None, :]) <= radius[:, :, None, None]).all(-1)
    d = torch.as_tensor(point.astype(np.float64), device=dev).to(dt)[:, None] - local[:, :, None, :]
    q = _mahalanobis(d, scales, rot, conjugate=True)
    ev = in_grid & in_fp & in_win
    use = valid[:, :, None] & torch.as_tensor(near & ev[:, None, :], device=dev)
    return q, use, in_grid & in_fp, fill & in_grid


def crop_around(centres, grid: Grid, size) -> np.ndarray:
    """(N, 3) crop origins so that a crop of ``size`` voxels is centred on each point."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    lo = np.asarray(grid.range_min)
    cell = np.floor((c - lo) / float(grid.voxel_size)).astype(np.int64)
    return cell - np.asarray(size, dtype=np.int64) // 2


def crop_targets(voxel_lists, origin, size, grid: Grid) -> np.ndarray:
    """Dense (N, sx, sy, sz) bool crops of sparse linear voxel index arrays (GT instances)."""
    n = len(voxel_lists)
    out = np.zeros((n, *size), dtype=bool)
    ny, nz = grid.shape[1], grid.shape[2]
    for i, vox in enumerate(voxel_lists):
        if len(vox) == 0:
            continue
        vox = np.asarray(vox, dtype=np.int64)
        ijk = np.stack([vox // (ny * nz), (vox // nz) % ny, vox % nz], -1) - origin[i]
        ok = ((ijk >= 0) & (ijk < np.asarray(size))).all(-1)
        ijk = ijk[ok]
        out[i, ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    return out


def support_qcut(k: int, tolerance: float) -> float:
    return 2.0 * math.log(max(k, 1) / tolerance)
