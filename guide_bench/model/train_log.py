"""A training run's log: ``train_log.csv`` (one row per step) and ``loss_curve.png``."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write


class CsvLog:
    """``train_log.csv``; on resume its rows up to the checkpoint's step are kept, checked first
    (a damaged row is found at the start, not at the next checkpoint)."""

    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        self.rows: list[dict] = []
        if resume_step is not None and path.exists():
            _drop_torn_row(path)
            self.rows = [r for r in read_rows(path) if int(r["step"]) <= resume_step]
        self.fields: list[str] | None = list(self.rows[0].keys()) if self.rows else None
        self._rewrite()

    def _rewrite(self):
        with atomic_write(self.path, "w") as f:
            if self.fields:
                w = csv.DictWriter(f, fieldnames=self.fields)
                w.writeheader()
                w.writerows(self.rows)

    def add(self, row: dict) -> None:
        row = {k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}
        if self.fields is None:
            self.fields = list(row.keys())
            self.rows.append(row)
            self._rewrite()
            return
        self.rows.append(row)
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore").writerow(row)


def _drop_torn_row(path: Path) -> None:
    """A kill inside ``add``'s append leaves a last line without its newline. Its step is after
    the last checkpoint (a checkpoint is written after its step's row), so a resumed run drops it
    with the other rows after that step."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)


def read_rows(path: Path) -> list[dict]:
    """The rows of a ``train_log.csv``; one line naming the file and row when a row is short or
    long, or a step or value is not a number."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        fields = reader.fieldnames or []
    if rows and "step" not in fields:
        raise UserError(f"{path}: no step column (header {fields[:4]}...)")
    for i, r in enumerate(rows, start=2):  # line 1 is the header
        where = f"{path}: line {i}"
        if None in r or any(v is None for v in r.values()):
            n = len([v for v in r.values() if v is not None]) + len(r.get(None) or [])
            raise UserError(f"{where} has {n} fields, the header {len(fields)} (a torn write?); "
                             "delete that line and the ones after it to resume")
        try:
            int(r["step"])
            [float(v) for v in r.values()]
        except ValueError:
            raise UserError(f"{where}: a value is not a number (step {r['step']!r})") from None
    return rows


def plot_curve(csv_path: Path, png: Path) -> None:
    import matplotlib.pyplot as plt  # noqa: PLC0415

    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    fig = curve_figure(rows)
    with atomic_write(png, "wb") as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)


def curve_figure(rows: list[dict]):
    """The loss curves of train_log.csv rows: total loss (left), the terms (right, log scale),
    each a moving mean over 1/50 of the steps (raw values, said so, for under 100 steps)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    steps = np.array([int(r["step"]) for r in rows])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    groups = {}
    for k in rows[0]:
        if k in ("step", "lr", "grad_norm", "time", "steps_per_s"):
            continue
        base = k.rsplit("_", 1)[0] if k[-1].isdigit() else k
        groups.setdefault(base, []).append(k)
    win = max(1, len(rows) // 50)
    for base, keys in groups.items():
        v = np.array([[float(r[k]) for k in keys] for r in rows]).sum(1)
        sm = np.convolve(v, np.ones(win) / win, mode="valid")
        (ax[0] if base == "total" else ax[1]).plot(steps[win - 1:], sm, label=base)
    how = "per step" if win == 1 else f"moving mean over {win} steps"
    ax[0].set_title(f"total loss ({how})")
    ax[1].set_title(f"terms, summed over layers ({how})")
    ax[0].set_ylabel("loss")
    ax[1].set_ylabel("loss (log scale)")
    ax[1].set_yscale("log")
    for a in ax:
        a.set_xlabel("step")
        a.legend(fontsize=7)
    fig.tight_layout()
    return fig
