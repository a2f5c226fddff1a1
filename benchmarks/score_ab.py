"""This tree's ``guide-bench score`` against another tree's, on one Gaussian prediction file.

    python -m benchmarks.score_ab OTHER_TREE [--preset mini] [--k 8] [--queries 0] [--rounds 3] [--work DIR]

OTHER_TREE: a checkout of another commit (``git worktree add /tmp/old COMMIT``). The data is a
synthetic split (no sensor files) with its GT store; the predictions are K Gaussians fitted to
every visible GT instance (the ceiling's Gaussian representation), plus ``--queries`` low-scoring
random Gaussian instances a sample (a detector's unmatched queries), so each sample has to be
splatted. Each round runs the whole command once per tree in a fresh process (order swapped
every round), with the error analysis (the default) and ``--splat exact``; prints each run's
wall time, the medians and their ratio, and checks that both trees wrote the same numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _with_queries(raw: dict, k: int, extra: int, protocol) -> dict:
    """Each sample padded to a detector's output: ``extra`` low-scoring instances of K random
    Gaussians anywhere in the grid (what a model's unmatched queries look like), seeded."""
    import numpy as np

    rng = np.random.default_rng(0)
    lo, hi = np.asarray(protocol.grid.range_min), np.asarray(protocol.grid.range_max)
    out = {}
    for token, e in raw.items():
        g = e["gaussians"]
        centre = rng.uniform(lo + 2, hi - 2, (extra, 1, 3))
        means = centre + rng.normal(0, 0.5, (extra, k, 3))
        scales = rng.uniform(0.2, 0.8, (extra, k, 3))
        rots = np.tile([1.0, 0, 0, 0], (extra, k, 1))
        out[token] = {"labels": np.concatenate([e["labels"], rng.integers(0, 10, extra)]),
                      "scores": np.concatenate([e["scores"], rng.uniform(0.01, 0.1, extra)]),
                      "gaussians": {"means": np.concatenate([g["means"], means]),
                                    "scales": np.concatenate([g["scales"], scales]),
                                    "rotations": np.concatenate([g["rotations"], rots])}}
    return out


def _data(work: Path, preset: str, k: int, extra: int = 0) -> tuple[Path, Path]:
    """(GT store directory, Gaussian prediction file), made once in ``work``."""
    from guide_bench.cli import main
    from guide_bench.core.protocol import load_protocol
    from guide_bench.formats.gt_store import read_gt_store
    from guide_bench.formats.predictions import file_meta
    from guide_bench.splat.ceiling import ceiling_predictions

    data, gt, preds = work / "data", work / "gt", work / f"gaussians_k{k}_q{extra}.pkl"
    if not (gt / "gt_store_val.npz").exists():
        assert main(["synth", "--out", str(data), "--preset", preset, "--no-sensor-files", "--workers", "2",
                     "--no-progress"]) == 0
        assert main(["build-gt", "--nusc", str(data), "--occ3d", str(data / "gts"), "--out", str(gt),
                     "--workers", "2", "--no-progress"]) == 0
    if not preds.exists():
        protocol = load_protocol()
        raw: dict = {}
        ceiling_predictions(read_gt_store(gt / "gt_store_val.npz"), protocol, "gaussians", k, True,
                            progress=False, raw=raw)
        if extra:
            raw = _with_queries(raw, k, extra, protocol)
        preds.write_bytes(pickle.dumps({"meta": file_meta(protocol), "results": raw}, protocol=4))
    return gt, preds


def _score(tree: Path, gt: Path, preds: Path, out: Path) -> float:
    cmd = [sys.executable, "-m", "guide_bench", "score", str(preds), "--gt", str(gt), "--out", str(out),
           "--splat", "exact", "--no-progress", "--overwrite"]
    t = time.perf_counter()
    r = subprocess.run(cmd, cwd=tree, env=dict(os.environ, PYTHONPATH=str(tree)), capture_output=True,
                       text=True)
    if r.returncode:
        raise SystemExit(f"{tree}: score failed:\n{r.stderr}")
    return time.perf_counter() - t


def _numbers(out: Path) -> dict:
    s = json.loads((out / "metrics_summary.json").read_text())
    return s["occupancy"]


def main() -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.score_ab", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("other", type=Path, help="the other tree (a checkout of another commit)")
    p.add_argument("--preset", default="mini", help="synthetic preset of the data (default mini)")
    p.add_argument("--k", type=int, default=8, help="Gaussians per instance (default 8)")
    p.add_argument("--queries", type=int, default=0,
                   help="low-scoring random Gaussian instances added to each sample (a detector's output)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--work", type=Path, default=Path("/tmp/guide-bench-score-ab"))
    a = p.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    gt, preds = _data(a.work, a.preset, a.k, a.queries)
    trees = {"this": HERE, "other": a.other.resolve()}
    times: dict[str, list[float]] = {name: [] for name in trees}
    _score(HERE, gt, preds, a.work / "warm")  # numba caches of both trees compiled before timing
    _score(trees["other"], gt, preds, a.work / "warm_other")
    for r in range(a.rounds):
        order = list(trees) if r % 2 == 0 else list(trees)[::-1]
        for name in order:
            times[name].append(_score(trees[name], gt, preds, a.work / f"run_{name}"))
        print(f"round {r + 1}: " + "  ".join(f"{n} {times[n][-1]:.2f} s" for n in trees), flush=True)
    same = _numbers(a.work / "run_this") == _numbers(a.work / "run_other")
    med = {n: statistics.median(v) for n, v in times.items()}
    print(f"median: this {med['this']:.2f} s, other {med['other']:.2f} s: other / this = "
          f"{med['other'] / med['this']:.2f}x; occupancy numbers identical: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
