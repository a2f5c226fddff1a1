"""This tree's model against another tree's, one frame each in turn, on 2 threads.

    python -m benchmarks.model_ab OTHER_TREE [--config official] [--rounds 8]

OTHER_TREE: a checkout of another commit (``git worktree add /tmp/old COMMIT``). Each tree's
model runs in its own process (loaded and warmed up once); the processes take turns, one frame
at a time, the order swapped every round, so both see the same drift of a shared machine.
Prints each round and the medians; the frame is benchmarks.bench_model's (random weights).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def _worker(root: str, config: str) -> None:
    """Load the model of ``root``; time one frame per line read from stdin."""
    sys.path.insert(0, root)
    import torch

    torch.set_num_threads(2)
    from benchmarks.bench_model import _frame, _frame_batch
    from guide_bench.core.protocol import load_protocol
    from guide_bench.model import build_model

    model = build_model(config).eval()
    batch, protocol = _frame_batch(model.cfg), load_protocol()
    _frame(model, batch, protocol)
    import guide_bench

    sys.stdout.write(f"ready {Path(guide_bench.__file__).resolve().parents[1]}\n")
    sys.stdout.flush()
    for _ in sys.stdin:
        t = time.perf_counter()
        _frame(model, batch, protocol)
        sys.stdout.write(f"{time.perf_counter() - t:.4f}\n")
        sys.stdout.flush()


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.model_ab", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("other", help="the other tree (a checkout of another commit)")
    parser.add_argument("--config", default="official", help="model config (default official)")
    parser.add_argument("--rounds", type=int, default=8, help="frames per tree (default 8)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        _worker(args.other, args.config)
        return 0
    other = Path(args.other).resolve()
    if not (other / "guide_bench" / "model").is_dir():
        parser.error(f"{other}: not a guide-bench tree with the model")
    roots = [str(other), str(HERE)]
    # this file runs as the worker of both trees (the other may predate it); it imports from its tree
    procs = [subprocess.Popen([sys.executable, __file__, r, "--config", args.config, "--worker"], cwd=r,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for r in roots]
    try:
        for r, p in zip(roots, procs):  # one at a time, so the loads do not overlap the frames
            if p.stdout.readline().strip() != f"ready {r}":   # the model of its own tree
                raise RuntimeError(f"the worker of {r} did not load that tree's model")
        times = {r: [] for r in roots}
        for k in range(args.rounds):
            order = list(zip(roots, procs))
            for r, p in order if k % 2 == 0 else order[::-1]:
                p.stdin.write("go\n")
                p.stdin.flush()
                times[r].append(float(p.stdout.readline()))
            a, b = (times[r][-1] for r in roots)
            print(f"round {k}: other {a:.2f} s, this {b:.2f} s", flush=True)
    finally:
        for p in procs:
            p.stdin.close()
            p.wait()
    for name, r in (("other", roots[0]), ("this", roots[1])):
        print(f"{name} ({r}): median {statistics.median(times[r]):.2f} s, min {min(times[r]):.2f} s")
    ratios = [a / b for a, b in zip(times[roots[0]], times[roots[1]], strict=True)]
    print(f"other / this per round: median {statistics.median(ratios):.3f}, "
          f"range {min(ratios):.2f}-{max(ratios):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
