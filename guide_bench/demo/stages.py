"""The demo's numbered, timed, resumable stages and their state file."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

from guide_bench.core.fileio import atomic_write
from guide_bench.core.interrupt import Counter

STATE_FILE = "demo_state.json"  # {"params": ..., "done": {stage name: seconds}} in the output directory


class Stages:
    """Numbered stages with timing; a finished stage is recorded so a rerun skips it. Each
    progress line goes to ``say`` (the command prints them)."""

    def __init__(self, out: Path, params: dict, force: bool, total: int, say: Callable[[str], None]):
        self.params, self.total, self.k, self.say = params, total, 0, say
        self.path = out / STATE_FILE
        state = json.loads(self.path.read_text()) if self.path.exists() and not force else {}
        # a state of other parameters (preset, seed, model, ...) counts nothing as done
        self.done = state.get("done", {}) if state.get("params") == params else {}
        self.redone = False  # once a stage reruns, every later stage reruns too (its inputs changed)
        self.counter = Counter(total, "stages", resumable=True).start()  # for Ctrl-C's message

    def run(self, name: str, what: str, outputs: list[Path], fn: Callable[[], object]) -> None:
        """Stage ``name`` (``what`` it does), skipped when recorded as done and its ``outputs`` exist."""
        self.k += 1
        head = f"[{self.k}/{self.total}] {name:<9} {what}"
        if not self.redone and self.done.get(name) and all(p.exists() for p in outputs):
            self.say(f"{head}: done before, skipped")
            self.counter.advance()
            return
        self.say(f"{head} ...")
        self.redone = True
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        self.say(f"[{self.k}/{self.total}] {name:<9} done in {dt:.1f} s")
        self.done[name] = round(dt, 2)
        with atomic_write(self.path, "w") as f:  # recorded at once: an interrupt later keeps it
            json.dump({"params": self.params, "done": self.done}, f, indent=1)
        self.counter.advance()

    def finish(self) -> None:
        """Every stage ran: Ctrl-C no longer reports the stages."""
        self.counter.finish()
