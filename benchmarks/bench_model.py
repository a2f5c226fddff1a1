"""Speed and memory of the reference GUIDE model (guide_bench.model), on 2 CPU threads.

    python -m benchmarks model [--quick]

- seconds per frame of the tiny config (forward + post-processing + splat, random weights);
- one official frame (ResNet-50, 900 x 32 Gaussians) with the process's peak RSS (not --quick);
- DFG: the pruned embedding_bag gather vs a dense grid_sample over all cameras and points, at
  official widths (256 channels, 8 groups, 4 levels of a 704x256 input, 6 cameras, 9 points);
- SubM conv (k = 5): the torch pair/GEMM version vs dense conv3d on the same sites, and the
  SubM alone at the official point count (28800 Gaussians, 256 channels).
The machine is shared; compare ratios measured in one run, not absolute times.
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import torch
import torch.nn.functional as F

from benchmarks.harness import Comparison, compare, max_rss_mb, time_call

# 2 by default (the setting); GUIDE_BENCH_THREADS=1 on an oversubscribed machine
THREADS = int(os.environ.get("GUIDE_BENCH_THREADS", "2"))


def _camera_rig(W, H):
    """Six cameras around the ego (nuScenes-like yaw layout), ego -> pixel projections."""
    K = np.array([[W * 0.8, 0, W / 2, 0], [0, W * 0.8, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    mats = []
    for yaw in np.radians([0, -55, 55, 180, 110, -110]):
        c, s = math.cos(yaw), math.sin(yaw)
        ego_to_cam = np.array([[s, -c, 0, 0], [0, 0, -1, 1.5], [c, s, 0, 0], [0, 0, 0, 1]])
        mats.append(K @ ego_to_cam)
    return torch.tensor(np.stack(mats)[None], dtype=torch.float32)


def _frame_batch(cfg, seed=0):
    g = torch.Generator().manual_seed(seed)
    W, H = cfg.image_size
    return {"img": torch.randn(1, 6, 3, H, W, generator=g), "projection_mat": _camera_rig(W, H),
            "image_wh": torch.tensor([[W, H]] * 6, dtype=torch.float32)[None],
            "T_global": torch.eye(4)[None], "T_global_inv": torch.eye(4)[None],
            "timestamp": torch.tensor([0.0], dtype=torch.float64), "scene": ["bench"]}


def _frame(model, batch, protocol):
    from guide_bench.model import postprocess

    batch["timestamp"] = batch["timestamp"] + 0.5          # temporal frames after the first
    with torch.no_grad():
        out = model(batch)
    dec = postprocess.decode(out)[0]
    return postprocess.to_prediction(dec, protocol, model.cfg.class_names)


def bench_tiny(quick):
    from guide_bench.core.protocol import load_protocol
    from guide_bench.model import build_model

    model = build_model("tiny").eval()
    batch, protocol = _frame_batch(model.cfg), load_protocol()
    t = time_call("tiny frame (fwd+post)", lambda: _frame(model, batch, protocol), repeat=3 if quick else 8)
    cpu = _cpu_seconds(lambda: _frame(model, batch, protocol), 3)
    return Comparison(f"tiny config: seconds per frame on {THREADS} threads (random weights); "
                      f"process CPU {cpu:.2f} s/frame", t, None)


def _cpu_seconds(fn, n):
    """CPU seconds of the process per call: on a shared machine closer to the idle-core time."""
    t0 = time.process_time()
    for _ in range(n):
        fn()
    return (time.process_time() - t0) / n


def bench_official():
    from guide_bench.core.protocol import load_protocol
    from guide_bench.model import build_model

    model = build_model("official").eval()
    batch, protocol = _frame_batch(model.cfg), load_protocol()
    t0 = time.process_time()
    t = time_call("official frame (fwd+post)", lambda: _frame(model, batch, protocol), repeat=3, warmup=1)
    cpu = (time.process_time() - t0) / 5          # warmup + 3 timed + tracemalloc run
    c = Comparison(f"official config: one frame on {THREADS} threads (2nd frame: temporal); "
                   f"process CPU {cpu:.1f} s/frame", t, None)
    c.title += f"; peak RSS {max_rss_mb():.0f} MB"
    return c


def bench_dfg(quick):
    from guide_bench.model.deformable import (
        DeformableAggregation,
        FeatureTables,
        GaussianKeyPoints,
        project_points,
        sample_dense,
        sample_pruned,
    )

    C, G, L, W, H = 256, 8, 4, 704, 256
    M = 900 if quick else 7200                              # official: 28800 Gaussians (dense: 4x the memory)
    g = torch.Generator().manual_seed(0)
    maps = [torch.randn(6, C, H // s, W // s, generator=g) for s in (4, 8, 16, 32)]
    dfg = DeformableAggregation(C, G, L, 6, GaussianKeyPoints(C, 2), 0.0).eval()
    gs = torch.zeros(1, M, 10)
    r, a = 3 + 45 * torch.rand(M, generator=g), 2 * math.pi * torch.rand(M, generator=g)
    z = torch.rand(M, generator=g) * 2 - 1
    gs[0, :, 0], gs[0, :, 1], gs[0, :, 2] = r * torch.cos(a), r * torch.sin(a), z
    gs[0, :, 3:6], gs[0, :, 6] = 0.3, 1.0
    feat, embed = torch.randn(1, M, C, generator=g), torch.randn(1, M, C, generator=g)
    proj, wh = _camera_rig(W, H), torch.tensor([[W, H]] * 6, dtype=torch.float32)[None]
    tables = FeatureTables(maps, 1, 6, G)
    with torch.no_grad():
        pts = dfg.kps_generator(gs, feat)
        w = dfg.weights(feat, embed, proj)
        uv, vis = project_points(pts, proj, wh)

    def check(a, b):
        assert torch.allclose(a, b, atol=1e-4), (a - b).abs().max()

    with torch.no_grad():
        c = compare(f"DFG sampling, {M} Gaussians x 9 points x 6 cams x 4 levels, C=256: pruned "
                    "embedding_bag (fast) vs dense grid_sample (reference)",
                    lambda: sample_pruned(tables, uv, vis, w), lambda: sample_dense(tables, uv, vis, w),
                    check, repeat=3, reference_repeat=2)
    c.title += f"; visible (point, camera) pairs {int(vis.sum())} of {vis.numel()}"
    return c


def _clustered_sites(n_inst, k, spread, seed):
    g = torch.Generator().manual_seed(seed)
    centres = (torch.rand(n_inst, 1, 3, generator=g) - 0.5) * spread
    return (centres + torch.randn(n_inst, k, 3, generator=g) * 0.5).reshape(1, -1, 3)


def bench_subm(quick):
    from guide_bench.model.sparse_conv import SparseConv3D, SubMConv3d, voxel_indices

    out = []
    # vs dense conv3d on the same sites (a region dense conv3d can still afford)
    C = 32 if quick else 64
    xyz = _clustered_sites(40, 32, torch.tensor([6.0, 6.0, 1.5]), 0)
    idx = voxel_indices(xyz, 0.2)
    idx = torch.unique(idx[0], dim=0)[None]                 # unique sites: dense conv3d is then exact
    conv = SubMConv3d(C, C, 5)
    feat = torch.randn(1, idx.shape[1], C)
    shape = (idx.amax(dim=(0, 1)) + 1).tolist()

    def dense():
        grid = torch.zeros(1, C, *shape)
        grid[0, :, idx[0, :, 0], idx[0, :, 1], idx[0, :, 2]] = feat[0].t()
        o = F.conv3d(grid, conv.weight.permute(0, 4, 1, 2, 3), padding=2)
        return o[0, :, idx[0, :, 0], idx[0, :, 1], idx[0, :, 2]].t()[None]

    def check(a, b):
        assert torch.allclose(a, b, atol=1e-3), (a - b).abs().max()

    with torch.no_grad():
        c = compare(f"SubM k=5, {idx.shape[1]} sites, C={C} (grid {shape}): torch pairs+GEMM (fast) vs dense "
                    "conv3d (reference)", lambda: conv(feat, idx, shape=shape), dense, check, repeat=3,
                    reference_repeat=2)
    out.append(c)
    # the official point count alone
    layer = SparseConv3D(256, [-51.2, -51.2, -3, 51.2, 51.2, 7.4], 0.2)
    xyz = _clustered_sites(900 if not quick else 100, 32, torch.tensor([90.0, 90.0, 2.0]), 1)
    feat = torch.randn(1, xyz.shape[1], 256)
    with torch.no_grad():
        t = time_call(f"SubM {xyz.shape[1]} sites C=256", lambda: layer(feat, xyz), repeat=3)
    title = f"SubM at the official point count ({xyz.shape[1]} Gaussians, C=256, 5^3)"
    out.append(Comparison(title, t, None))
    return out


def run(quick: bool = False) -> list[Comparison]:
    torch.set_num_threads(THREADS)
    os.environ.setdefault("NUMBA_NUM_THREADS", str(THREADS))
    results = [bench_tiny(quick), bench_dfg(quick), *bench_subm(quick)]
    if not quick:
        results.append(bench_official())
    return results
