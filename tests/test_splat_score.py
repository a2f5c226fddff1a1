"""Gaussian predictions in score: the splat module's voxelizers and GT split to finer voxel sizes."""

from __future__ import annotations

import json
import math
import pickle

import numpy as np
import pytest

from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import write_gt_store
from guide_bench.formats.predictions import file_meta
from guide_bench.splat import CONVENTIONS, splat_instances, voxelizer
from guide_bench.splat.fine_gt import FineGTStore, split_mask, split_voxels, sub_voxels
from tests.metrics_helpers import SHAPE, V, block, lin, make_store

PROTO = load_protocol()
GRID = PROTO.grid


def test_split_voxels_hand_case():
    # Voxel (1, 2, 3) of the 200 x 200 x 16 grid -> fine (2..3, 4..5, 6..7) of 400 x 400 x 32.
    fine = split_voxels(np.array([lin(1, 2, 3)]), SHAPE, 2)
    want = sorted(lin(x, y, z, (400, 400, 32)) for x in (2, 3) for y in (4, 5) for z in (6, 7))
    assert fine.tolist() == want
    m = np.zeros(V, bool)
    m[lin(1, 2, 3)] = True
    assert np.flatnonzero(split_mask(m, SHAPE, 2)).tolist() == want


def test_fine_store_matches_splitting_each_field():
    cam = np.ones(V, bool)
    cam[lin(5, 5, 5)] = False
    a, b = block(10, 12, 10, 11, 2, 3), np.array([lin(5, 5, 5), lin(7, 7, 7)])
    fg = (np.array([lin(10, 10, 2), lin(7, 7, 7)]), np.array([4, 8], np.uint8))
    st = make_store([{"gts": [(0, a), (8, b)], "cam": cam, "fg": fg}])
    fine = FineGTStore(st, 0.4, 0.2)
    assert fine.grid_shape == (400, 400, 32) and "split into its 8 sub-voxels" in fine.meta["fine_gt"]
    vo = fine.vox_offsets
    whole = fine.vox_index[vo[0]:vo[2]]
    np.testing.assert_array_equal(whole[vo[0]:vo[1]], split_voxels(a, SHAPE, 2))
    np.testing.assert_array_equal(whole[vo[1]:vo[2]], split_voxels(np.array([lin(7, 7, 7)]), SHAPE, 2))
    np.testing.assert_array_equal(np.unpackbits(fine.camera_bits[0]).astype(bool), split_mask(cam, SHAPE, 2))
    idx, cls = fine.foreground(0)
    assert np.all(np.diff(idx) > 0) and sorted(cls.tolist()) == [4] * 8 + [8] * 8
    np.testing.assert_array_equal(idx[cls == 8], split_voxels(np.array([lin(7, 7, 7)]), SHAPE, 2))
    assert len(sub_voxels(a, SHAPE, 4)) == 64 * len(a)


def write_preds(path, results):
    path.write_bytes(pickle.dumps({"meta": file_meta(PROTO), "results": results}, protocol=4))
    return path


def per_voxel_gaussians(vox):
    """One Gaussian per voxel, sigma = 0.4 / sqrt(12) (what the ceiling fit gives K >= voxels)."""
    xyz = np.stack(np.unravel_index(vox, SHAPE), 1)
    means = np.asarray(GRID.range_min) + (xyz + 0.5) * 0.4
    k = len(vox)
    return {"means": means[None], "scales": np.full((1, k, 3), 0.4 / math.sqrt(12)),
            "rotations": np.tile([1.0, 0, 0, 0], (1, k, 1))}


def test_score_gaussians_at_04_and_02(tmp_path):
    car = block(100, 104, 100, 102, 2, 4)
    st = make_store([{"gts": [(0, car)], "cam": np.ones(V, bool)}])
    write_gt_store(tmp_path / "gt_store_t.npz", st)
    g = per_voxel_gaussians(car)
    preds = write_preds(tmp_path / "p.pkl", {"tok0000": {"labels": [0], "scores": [0.9], "gaussians": g}})
    assert main(["score", str(preds), "--gt", str(tmp_path), "--out", str(tmp_path / "o1"),
                 "--splat", "exact", "--no-progress"]) == 0
    s04 = json.loads((tmp_path / "o1" / "metrics_summary.json").read_text())
    assert s04["voxel_size"] == 0.4 and s04["occupancy"]["AP"]["car"]["0.3"] == pytest.approx(1.0)
    # At 0.2 m the 8 sub-voxel centres of a voxel are 0.1 sqrt(3) from its Gaussian's mean:
    # p = exp(-0.5 * 0.03 * 12 / 0.16) = 0.32 >= 0.1, and the nearest centres outside the
    # block get at most exp(-0.5 * 0.11 * 12 / 0.16) + ... < 0.1: the split GT exactly.
    assert main(["score", str(preds), "--gt", str(tmp_path), "--out", str(tmp_path / "o2"),
                 "--splat", "exact", "--voxel-size", "0.2", "--no-progress"]) == 0
    s02 = json.loads((tmp_path / "o2" / "metrics_summary.json").read_text())
    assert s02["voxel_size"] == 0.2 and s02["protocol"]["grid"]["shape"] == [400, 400, 32]
    assert s02["occupancy"]["AP"]["car"]["0.3"] == pytest.approx(1.0)
    entry = {"labels": [0], "scores": [0.9], "voxels": [car]}
    voxel_preds = write_preds(tmp_path / "v.pkl", {"tok0000": entry})
    assert main(["score", str(voxel_preds), "--gt", str(tmp_path), "--out", str(tmp_path / "o3"),
                 "--voxel-size", "0.2"]) == 1


def test_voxelizers_of_the_splat_module_checked():
    assert set(CONVENTIONS) == {"exact", "guide-cuda"}
    with pytest.raises(ValueError, match="no such splat convention"):
        voxelizer("nearest", PROTO)
    g = per_voxel_gaussians(np.array([lin(100, 100, 3)]))
    assert voxelizer("exact", PROTO)(g, np.array([0]))[0].tolist() == [lin(100, 100, 3)]
    with pytest.raises(ValueError, match="needs labels"):
        voxelizer("guide-cuda", PROTO)(g, np.array([0]))
    box = np.array([[*g["means"][0, 0], 2.0, 2.0, 2.0, 0.0]])
    got = voxelizer("guide-cuda", PROTO)({**g, "boxes": box}, np.array([0]))[0]
    want = splat_instances(g["means"], g["scales"], g["rotations"], GRID, convention="guide-cuda",
                           labels=[0], boxes=box, protocol=PROTO)[0]
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="unknown keys"):
        voxelizer("exact", PROTO)({**g, "opacity": 1}, np.array([0]))


def test_score_splats_each_gaussian_sample_once(tmp_path, monkeypatch):
    # one walk: occupancy and the analysis read the same decoded (splatted) sample
    import guide_bench.splat.splatting as splatting

    cars = [block(100 + 6 * i, 104 + 6 * i, 100, 102, 2, 4) for i in range(3)]
    st = make_store([{"gts": [(0, c)], "cam": np.ones(V, bool)} for c in cars])
    write_gt_store(tmp_path / "gt_store_t.npz", st)
    results = {f"tok{i:04d}": {"labels": [0], "scores": [0.9], "gaussians": per_voxel_gaussians(c)}
               for i, c in enumerate(cars)}
    preds = write_preds(tmp_path / "p.pkl", results)
    calls = []
    real = splatting.splat_instances

    def counting(means, *a, **k):
        calls.append(len(means))
        return real(means, *a, **k)

    monkeypatch.setattr(splatting, "splat_instances", counting)
    assert main(["score", str(preds), "--gt", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--splat", "exact", "--no-progress"]) == 0
    assert len(calls) == 3  # one splat per sample, though two families read it
    assert (tmp_path / "o" / "metrics_analysis.json").is_file()
    s = json.loads((tmp_path / "o" / "metrics_summary.json").read_text())
    assert s["occupancy"]["AP"]["car"]["0.3"] == pytest.approx(1.0)
