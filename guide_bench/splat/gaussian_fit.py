"""A deterministic fit of K Gaussians to an instance's voxels (the representation ceiling).

``fit_gaussians(points, k, voxel_size)`` models the union of the voxels (cubes of side
``voxel_size`` centred at ``points``) as a mixture of K Gaussians:

1. initialisation: farthest-point sampling, starting from the point nearest the centroid
   (ties: lowest index), then ``n_kmeans`` Lloyd iterations (ties: lowest centre index; an
   empty cluster keeps its centre);
2. ``n_em`` EM steps of a full-covariance Gaussian mixture started from the k-means
   clusters, every covariance plus ``voxel_size^2 / 12`` on the diagonal (the covariance of
   a point uniform in one voxel, so a cluster of one voxel is a Gaussian of that voxel's size);
3. each covariance as scales (square roots of its eigenvalues, per-axis standard deviation)
   and a rotation (its eigenvectors, right-handed) as a quaternion w, x, y, z with w >= 0,
   in the ``exact`` convention Sigma = R S^2 R^T.

With fewer points than K, one Gaussian per point and the rest NaN (padding that
``splat_instances`` ignores). Everything is plain float64 numpy: no randomness.
"""

from __future__ import annotations

import numpy as np

from guide_bench.core.errors import UserError

N_KMEANS = 10
N_EM = 5


def fit_gaussians(points, k: int, voxel_size: float, n_kmeans: int = N_KMEANS, n_em: int = N_EM):
    """Means (k, 3), scales (k, 3), rotations (k, 4) for the voxel centres ``points`` (M, 3)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise UserError(f"fit_gaussians: points must have shape (M, 3), got {pts.shape}")
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise UserError(f"fit_gaussians: k must be a positive integer, got {k!r}")
    if not voxel_size > 0:
        raise UserError(f"fit_gaussians: voxel_size must be > 0, got {voxel_size}")
    means = np.full((k, 3), np.nan)
    scales = np.full((k, 3), np.nan)
    rots = np.full((k, 4), np.nan)
    m = len(pts)
    if m == 0:
        return means, scales, rots
    kk = min(k, m)
    centres = kmeans(pts, farthest_points(pts, kk), n_kmeans)
    mu, cov = gmm_em(pts, centres, voxel_size**2 / 12.0, n_em)
    s, q = covariance_to_scale_rotation(cov)
    means[:kk], scales[:kk], rots[:kk] = mu, s, q
    return means, scales, rots


def farthest_points(pts: np.ndarray, k: int) -> np.ndarray:
    """k of the points: first the one nearest the centroid, then each time the one farthest
    from those chosen (np.argmin / np.argmax: ties go to the lowest index)."""
    first = int(np.argmin(((pts - pts.mean(0)) ** 2).sum(1)))
    chosen = [first]
    d2 = ((pts - pts[first]) ** 2).sum(1)
    for _ in range(k - 1):
        nxt = int(np.argmax(d2))
        chosen.append(nxt)
        d2 = np.minimum(d2, ((pts - pts[nxt]) ** 2).sum(1))
    return pts[chosen].copy()


def kmeans(pts: np.ndarray, centres: np.ndarray, n_iter: int) -> np.ndarray:
    """Lloyd iterations from ``centres``; an empty cluster keeps its centre."""
    c = centres.copy()
    for _ in range(n_iter):
        assign = np.argmin(_sq_dist(pts, c), axis=1)
        counts = np.bincount(assign, minlength=len(c))
        sums = np.stack([np.bincount(assign, pts[:, a], minlength=len(c)) for a in range(3)], 1)
        full = counts > 0
        new = c.copy()
        new[full] = sums[full] / counts[full, None]
        if np.array_equal(new, c):
            break
        c = new
    return c


def gmm_em(pts: np.ndarray, centres: np.ndarray, reg: float, n_iter: int):
    """Full-covariance Gaussian mixture: hard k-means clusters, then ``n_iter`` EM steps.
    Returns means (k, 3) and covariances (k, 3, 3), each with ``reg`` added on the diagonal."""
    k = len(centres)
    resp = np.zeros((len(pts), k))
    resp[np.arange(len(pts)), np.argmin(_sq_dist(pts, centres), axis=1)] = 1.0
    mu, cov, w = _m_step(pts, resp, centres, reg)
    for _ in range(n_iter):
        resp = _e_step(pts, mu, cov, w)
        mu, cov, w = _m_step(pts, resp, mu, reg)
    return mu, cov


def _m_step(pts, resp, prev_mu, reg):
    nk = resp.sum(0)
    empty = nk < 1e-12
    safe = np.where(empty, 1.0, nk)
    mu = np.where(empty[:, None], prev_mu, resp.T @ pts / safe[:, None])
    d = pts[None, :, :] - mu[:, None, :]  # (k, M, 3)
    cov = np.einsum("km,kma,kmb->kab", resp.T, d, d) / safe[:, None, None]
    cov[empty] = 0.0
    cov += reg * np.eye(3)
    return mu, cov, nk / nk.sum()


def _e_step(pts, mu, cov, w):
    prec = np.linalg.inv(cov)
    _, logdet = np.linalg.slogdet(cov)
    d = pts[None, :, :] - mu[:, None, :]
    q = np.einsum("kma,kab,kmb->km", d, prec, d)
    with np.errstate(divide="ignore"):
        logp = (np.log(w)[:, None] - 0.5 * (q + logdet[:, None])).T  # (M, k); constants cancel
    logp -= logp.max(axis=1, keepdims=True)
    p = np.exp(logp)
    return p / p.sum(axis=1, keepdims=True)


def covariance_to_scale_rotation(cov: np.ndarray):
    """Sigma = R diag(s^2) R^T -> s (k, 3) and R as quaternions (k, 4) w, x, y, z, w >= 0."""
    lam, vec = np.linalg.eigh(cov)
    s = np.sqrt(np.maximum(lam, 0.0))
    flip = np.linalg.det(vec) < 0
    vec[flip, :, 2] *= -1.0  # right-handed: a rotation, not a reflection
    return s, matrix_to_quaternion(vec)


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(k, 3, 3) rotation matrices -> (k, 4) unit quaternions w, x, y, z with w >= 0
    (Shepperd's method: the largest of the four squared components is taken first)."""
    tr = np.trace(r, axis1=1, axis2=2)
    cand = np.stack([tr, r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], 1)
    pick = np.argmax(cand, axis=1)
    q = np.zeros((len(r), 4))
    for n, (rm, p) in enumerate(zip(r, pick)):
        if p == 0:
            t = np.sqrt(1.0 + tr[n]) * 2
            q[n] = [0.25 * t, (rm[2, 1] - rm[1, 2]) / t, (rm[0, 2] - rm[2, 0]) / t, (rm[1, 0] - rm[0, 1]) / t]
        else:
            i = p - 1
            j, kk = (i + 1) % 3, (i + 2) % 3
            t = np.sqrt(1.0 + rm[i, i] - rm[j, j] - rm[kk, kk]) * 2
            v = np.zeros(3)
            v[i] = 0.25 * t
            v[j] = (rm[j, i] + rm[i, j]) / t
            v[kk] = (rm[kk, i] + rm[i, kk]) / t
            q[n] = [(rm[kk, j] - rm[j, kk]) / t, *v]
    q[q[:, 0] < 0] *= -1.0
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _sq_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(2)
