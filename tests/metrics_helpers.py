"""Small GT stores and predictions for the metric tests (built directly, no build-gt)."""

from __future__ import annotations

import numpy as np

from guide_bench.formats.gt_store import GTStore

SHAPE = (200, 200, 16)
V = SHAPE[0] * SHAPE[1] * SHAPE[2]


def make_store(samples: list[dict]) -> GTStore:
    """``samples``: dicts with ``gts`` [(label, voxels)], ``cam`` (V,) bool, ``fg`` (idx, occ3d class),
    optional ``scene``. GT voxels are AND-ed with the camera mask here, as build-gt does."""
    S = len(samples)
    inst_off, vox_off, vox, labels, fg_off, fg_idx, fg_cls = [0], [0], [], [], [0], [], []
    cams = np.zeros((S, V), bool)
    for s, smp in enumerate(samples):
        cams[s] = smp["cam"]
        for label, voxels in smp["gts"]:
            v = np.unique(np.asarray(voxels, np.int64))
            v = v[cams[s][v]] if len(v) else v
            vox.append(v)
            labels.append(label)
            vox_off.append(vox_off[-1] + len(v))
        inst_off.append(len(labels))
        idx, cls = smp.get("fg", (np.zeros(0, np.int64), np.zeros(0, np.uint8)))
        keep = cams[s][idx] if len(idx) else np.zeros(0, bool)
        fg_idx.append(np.asarray(idx, np.int64)[keep])
        fg_cls.append(np.asarray(cls, np.uint8)[keep])
        fg_off.append(fg_off[-1] + int(keep.sum()))
    N = len(labels)
    return GTStore(
        meta={"grid_shape": list(SHAPE), "protocol": "guide-occ-v1", "split": "test"},
        sample_token=np.array([f"tok{s:04d}" for s in range(S)]),
        scene_name=np.array([smp.get("scene", f"scene-{s // 4:04d}") for s, smp in enumerate(samples)]),
        scene_token=np.array([f"sc{s // 4}" for s in range(S)]),
        lidar_token=np.array([f"l{s}" for s in range(S)]),
        timestamp=np.arange(S, dtype=np.int64) * 500_000,
        ego2global_translation=np.zeros((S, 3)), ego2global_rotation=np.tile([1.0, 0, 0, 0], (S, 1)),
        inst_offsets=np.array(inst_off, np.int64), inst_label=np.array(labels, np.int64).reshape(N),
        inst_id=np.arange(N, dtype=np.int64), inst_ann_token=np.array([f"a{i}" for i in range(N)]).reshape(N),
        inst_box=np.zeros((N, 7)), inst_num_lidar_pts=np.ones(N, np.int64),
        vox_offsets=np.array(vox_off, np.int64),
        vox_index=np.concatenate(vox).astype(np.int64) if vox else np.zeros(0, np.int64),
        camera_bits=np.packbits(cams, axis=1),
        fg_offsets=np.array(fg_off, np.int64),
        fg_index=np.concatenate(fg_idx) if fg_idx else np.zeros(0, np.int64),
        fg_class=np.concatenate(fg_cls) if fg_cls else np.zeros(0, np.uint8),
    )


def _blob(centre, size):
    """Voxels of a small axis-aligned box around ``centre`` (linear indices, clipped to the grid)."""
    lo = np.clip(np.asarray(centre) - size // 2, 0, np.asarray(SHAPE) - 1)
    hi = np.clip(lo + size, 1, SHAPE)
    xs, ys, zs = np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij")
    return ((xs * SHAPE[1] + ys) * SHAPE[2] + zs).ravel()


def random_case(seed: int, n_samples: int = 12, gt_classes=(0, 1, 3, 5, 6, 8, 9), max_gt: int = 12,
                crowd: bool = False):
    """A random store plus predictions with ties, overlaps, empty sets, hidden GTs, classes without GT.

    Returns (store, preds) with preds ``{token: [(label, score, voxels), ...]}``.
    """
    rng = np.random.default_rng(seed)
    samples, preds = [], {}
    occ3d_of = {0: 4, 1: 10, 2: 5, 3: 3, 4: 9, 5: 1, 6: 6, 7: 2, 8: 7, 9: 8}  # detection -> Occ3D index
    for s in range(n_samples):
        cam = np.ones(V, bool)
        a = int(rng.integers(0, V))
        cam[a : a + int(rng.integers(0, V // 4))] = False  # a blind band
        taken = np.zeros(V, bool)
        gts = []
        n_gt = int(rng.integers(0, max_gt + 1)) if not crowd else int(rng.choice([3, 25, 45]))
        for _ in range(n_gt):
            size = rng.integers(1, 6, size=3)
            v = _blob(rng.integers(0, SHAPE), size)
            v = v[~taken[v]]  # GT instances are disjoint (one instance id per voxel)
            taken[v] = True
            if rng.random() < 0.15:
                v = v[~cam[v]]  # hidden: every voxel outside the camera mask
            gts.append((int(rng.choice(gt_classes)), v))
        fg_extra = rng.integers(0, V, size=200)
        fg_idx = np.concatenate([g[1] for g in gts] + [fg_extra])
        fg_cls = np.concatenate([np.full(len(g[1]), occ3d_of[g[0]]) for g in gts]
                                + [rng.integers(1, 11, size=200)]).astype(np.uint8)
        fg_idx, first = np.unique(fg_idx, return_index=True)
        samples.append({"gts": gts, "cam": cam, "fg": (fg_idx, fg_cls[first])})
        plist = []
        for label, v in gts:
            for _ in range(int(rng.integers(0, 3))):
                keep = v[rng.random(len(v)) < rng.uniform(0.1, 1.0)]
                extra = _blob(rng.integers(0, SHAPE), rng.integers(1, 5, size=3)) \
                    if rng.random() < 0.5 else np.zeros(0, np.int64)
                lab = label if rng.random() < 0.8 else int(rng.integers(0, 10))
                plist.append((lab, float(rng.integers(1, 8)) / 8, np.concatenate([keep, extra])))
        for _ in range(int(rng.integers(0, 8))):  # false positives, some empty
            v = _blob(rng.integers(0, SHAPE), rng.integers(0, 4, size=3))
            plist.append((int(rng.integers(0, 10)), float(rng.integers(1, 8)) / 8, v))
        rng.shuffle(plist)
        preds[f"tok{s:04d}"] = plist
    return make_store(samples), preds


def to_sample_predictions(preds):
    """The reference's prediction lists as SamplePrediction objects (via the real reader path)."""
    from guide_bench.core.protocol import load_protocol
    from guide_bench.formats.predictions import sample_from_entry

    p = load_protocol()
    out = {}
    for token, plist in preds.items():
        entry = {"labels": np.array([x[0] for x in plist], np.int64),
                 "scores": np.array([x[1] for x in plist], np.float64),
                 "voxels": [np.asarray(x[2], np.int64) for x in plist]}
        out[token] = sample_from_entry(entry, p, token)
    return out


def lin(x, y, z, shape=SHAPE):
    """Linear C-order index of voxel (x, y, z) of a grid of ``shape`` (default the protocol's)."""
    return (np.asarray(x) * shape[1] + np.asarray(y)) * shape[2] + np.asarray(z)


def block(x0, x1, y0, y1, z0, z1):
    """Sorted linear indices of the voxels [x0, x1) x [y0, y1) x [z0, z1) of the protocol grid."""
    xs, ys, zs = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1), np.arange(z0, z1), indexing="ij")
    return np.sort(lin(xs, ys, zs).ravel())


def write_preds(path, preds) -> None:
    """A guide-bench prediction file of ``preds`` ({token: [(label, score, voxels)]})."""
    from guide_bench.core.protocol import load_protocol
    from guide_bench.formats.predictions import PredictionWriter

    with PredictionWriter(path, load_protocol()) as w:
        for token, plist in preds.items():
            w.add(token, [x[0] for x in plist], [x[1] for x in plist], [x[2] for x in plist])


def write_case(d, store, preds) -> None:
    """``d/gt/gt_store_test.npz`` and ``d/preds.pkl``: a random case as the CLI reads it."""
    from guide_bench.formats.gt_store import write_gt_store

    write_gt_store(d / "gt" / "gt_store_test.npz", store)
    write_preds(d / "preds.pkl", preds)
