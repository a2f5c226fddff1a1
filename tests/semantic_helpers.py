"""Scored runs with Occ3D semantic numbers on the tiny synthetic world, for the results API and
report tests: a directory of semantic grids scored with only --occ3d (camera and lidar masks), the
degraded-gt instances scored with --gt and --occ3d, and with --gt only."""

from __future__ import annotations

from guide_bench.baseline import write_baseline
from guide_bench.baseline_semantic import write_semantic_baseline
from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import read_gt_store

P = load_protocol()
RUNS = ("sem", "sem-lidar", "inst", "plain")


def make_semantic_runs(d):
    """Write the tiny dataset, its GT and the four runs of :data:`RUNS` under ``d/runs``; returns ``d``."""
    assert main(["synth", "--out", str(d / "data"), "--preset", "tiny"]) == 0
    assert main(["build-gt", "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--occ3d",
                 str(d / "data" / "gts"), "--out", str(d / "gt"), "--workers", "1", "--no-progress"]) == 0
    store = read_gt_store(d / "gt" / "gt_store_val.npz")
    write_semantic_baseline(store, d / "data" / "gts", d / "sem", seed=0, protocol=P)
    write_baseline(store, d / "inst.pkl", P, seed=0)
    gts, runs = str(d / "data" / "gts"), d / "runs"
    commands = {"sem": [str(d / "sem"), "--occ3d", gts],
                "sem-lidar": [str(d / "sem"), "--occ3d", gts, "--mask", "lidar"],
                "inst": [str(d / "inst.pkl"), "--gt", str(d / "gt"), "--occ3d", gts],
                "plain": [str(d / "inst.pkl"), "--gt", str(d / "gt")]}
    for name, argv in commands.items():
        assert main(["score", *argv, "--out", str(runs / name), "--no-progress"]) == 0
    return d
