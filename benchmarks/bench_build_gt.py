"""build-gt: the numba builder against the released algorithm restated plainly.

Reference: tests/released_gt_reference.py (the released GUIDE tool's steps: float32 centres
of the whole grid per sample, a python loop over boxes, devkit ``Box`` objects and
``points_in_box`` over all candidate voxels). Fast: ``gt_builder.build.build_sample``. Both
run on the same samples of the synthetic `val` preset (``/work/data/val``, or
``$GUIDE_BENCH_VAL``), else `mini` (generated into a cache directory); outputs are checked
identical first. Per-sample compute is on one core with labels already in memory; the
second comparison times a whole build (``run_build``: read, build, write labels.npz and the
GT store) with 2 workers, on the whole preset unless ``quick``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.harness import compare
from gt_builder.boxes import load_infos
from gt_builder.build import build_sample
from gt_builder.runner import run_build
from guide_bench.occ3d import read_occ3d_labels
from guide_bench.protocol import load_protocol

VAL = Path(os.environ.get("GUIDE_BENCH_VAL", "/work/data/val"))
CACHE = Path(os.environ.get("GUIDE_BENCH_CACHE", Path(tempfile.gettempdir()) / "guide-bench-bench"))


def dataset(quick: bool) -> tuple[str, Path]:
    if (VAL / "nuscenes_infos_val.pkl").exists() and not quick:
        return "val", VAL
    preset = "tiny" if quick else "mini"
    root = CACHE / preset
    if not (root / "nuscenes_infos_val.pkl").exists():
        from guide_bench.synth import generate

        generate(root, preset, seed=0)
    return preset, root


def run(quick: bool = False):
    from tests.released_gt_reference import reference_guide

    protocol = load_protocol()
    name, root = dataset(quick)
    samples, _ = load_infos(root / "nuscenes_infos_val.pkl", root / "gts", protocol)
    picked = samples[:: max(1, len(samples) // (4 if quick else 20))][: 4 if quick else 20]
    labels = [read_occ3d_labels(s.labels_path, sample=s.token) for s in picked]
    n_boxes = int(np.mean([len(s.names) for s in picked]))

    def fast():
        return [build_sample(s, lab, protocol) for s, lab in zip(picked, labels)]

    def reference():
        return [reference_guide(s, lab.semantics, protocol) for s, lab in zip(picked, labels)]

    def check(got, want):
        for s, b, (sem, inst) in zip(picked, got, want):
            if not (np.array_equal(b.instances, inst) and np.array_equal(b.semantics, sem)):
                raise AssertionError(f"builder and released restatement differ on sample {s.token}")

    out = [compare(f"build-gt per sample, {len(picked)} samples of {name} (~{n_boxes} boxes each), "
                   "1 core, compute only", fast, reference, check, repeat=3, reference_repeat=1)]
    whole = samples if not quick else samples[:12]
    work = Path(tempfile.mkdtemp(prefix="bench-build-gt-", dir=CACHE if CACHE.exists() else None))

    def build_all():
        shutil.rmtree(work, ignore_errors=True)
        summary = run_build(whole, work, split="val", source="infos", workers=2, progress=False)
        if not summary.ok or summary.built != len(whole):
            raise AssertionError(summary.format())

    try:
        out.append(compare(f"build-gt whole run, {len(whole)} samples of {name}, 2 workers, with I/O",
                           build_all, repeat=1))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out
