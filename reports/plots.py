"""Report plots (matplotlib, Agg backend, PNG).

- :func:`plot_pr_curves`: precision-recall curves of one run, a panel per class, a line per
  IoU threshold (from metrics_details.json);
- :func:`plot_per_class_ap`: per-class AP_occ bars across runs (and detection AP if present);
- :func:`plot_crowding`: mAP_occ@0.1 by crowding level across runs;
- :func:`plot_bev_instances`: a bird's-eye view of one sample, GT instance voxels beside the
  predicted instance voxels, each instance in its own colour.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from guide_bench.core.protocol import Protocol  # noqa: E402
from metrics import schema  # noqa: E402
from reports.tables import Run, lookup  # noqa: E402

_DPI = 110


def _save(fig, path: str | os.PathLike) -> Path:
    from guide_bench.core.fileio import atomic_write

    path = Path(path)
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=_DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def pr_curve(details: dict, class_name: str, threshold: str):
    """(recall, precision) arrays of one class and threshold from metrics_details.json, or None."""
    per_class = (details.get("occupancy") or details).get("per_class") or {}
    entry = (per_class.get(class_name) or {}).get(threshold)
    if not entry or entry.get("recall") is None or entry.get("precision") is None:
        return None
    rec = np.array([np.nan if v is None else v for v in entry["recall"]], dtype=float)
    prec = np.array([np.nan if v is None else v for v in entry["precision"]], dtype=float)
    return rec, prec, entry.get("AP"), entry.get("npos")


def plot_pr_curves(details: dict, run_name: str, path, protocol: Protocol) -> Path:
    p = protocol
    classes = p.detection_classes
    ths = [f"{t:g}" for t in p.occupancy_map.iou_thresholds]
    ncol = 5
    nrow = int(np.ceil(len(classes) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.0 * ncol, 2.8 * nrow), sharex=True, sharey=True,
                             squeeze=False)
    for ax, c in zip(axes.flat, classes):
        drawn = False
        for t, colour in zip(ths, plt.cm.viridis(np.linspace(0, 0.85, len(ths)))):
            curve = pr_curve(details, c, t)
            if curve is None:
                continue
            drawn = True
            rec, prec, ap, _ = curve
            label = f"IoU>{t}: AP " + ("n/a" if ap is None else f"{100 * ap:.1f}")
            ax.plot(rec, prec, color=colour, lw=1.6, label=label)
        npos = (pr_curve(details, c, ths[0]) or (None, None, None, None))[3]
        ax.set_title(c if npos is None else f"{c} (GT {npos})", fontsize=10)
        ax.axvline(p.occupancy_map.ap_min_recall, color="0.7", lw=0.8, ls=":")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend(fontsize=7, loc="upper right")
        else:
            ax.text(0.5, 0.5, "no GT", ha="center", va="center", transform=ax.transAxes, color="0.5")
    for ax in axes.flat[len(classes):]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("recall")
    for ax in axes[:, 0]:
        ax.set_ylabel("precision")
    fig.suptitle(f"Instance occupancy precision-recall: {run_name}")
    return _save(fig, path)


def _grouped_bars(ax, labels, series: dict[str, list], ylabel: str):
    n = max(len(series), 1)
    width = 0.8 / n
    x = np.arange(len(labels))
    for i, (name, vals) in enumerate(series.items()):
        v = np.array([np.nan if a is None else 100 * a for a in vals], dtype=float)
        ax.bar(x + (i - (n - 1) / 2) * width, np.nan_to_num(v), width, label=name)
        for xi, vi in zip(x, v):
            if np.isnan(vi):
                ax.text(xi + (i - (n - 1) / 2) * width, 0.5, "n/a", ha="center", va="bottom",
                        fontsize=6, rotation=90, color="0.4")
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=30, ha="right")
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)


def plot_per_class_ap(runs: list[Run], path, protocol: Protocol) -> Path:
    """AP_occ per class (mean over the IoU thresholds) and, if scored, detection AP."""
    p = protocol
    classes = p.detection_classes
    ths = [f"{t:g}" for t in p.occupancy_map.iou_thresholds]

    def ap_occ(run, c):
        vals = [lookup(run.summary, ("occupancy", "AP", c, t)) for t in ths]
        return None if any(v is None for v in vals) else float(np.mean(vals))

    panels = [("AP_occ (mean over IoU " + ", ".join(ths) + ") x100",
               {r.name: [ap_occ(r, c) for c in classes] for r in runs})]
    if any(r.summary.get("detection") for r in runs):
        panels.append(("detection AP (nuScenes) x100",
                       {r.name: [lookup(r.summary, ("detection", "per_class_AP", c)) for c in classes]
                        for r in runs}))
    fig, axes = plt.subplots(len(panels), 1, figsize=(max(8, 0.9 * len(classes) * max(1, len(runs) / 2)),
                                                      3.6 * len(panels)), squeeze=False)
    for ax, (ylabel, series) in zip(axes[:, 0], panels):
        _grouped_bars(ax, classes, series, ylabel)
    axes[0, 0].set_title("Per-class AP across runs")
    fig.tight_layout()
    return _save(fig, path)


def plot_crowding(runs: list[Run], path, protocol: Protocol) -> Path:
    p = protocol
    levels = ("low", "medium", "high")
    key = schema.crowding_map_name(p.crowding.iou_threshold)
    series = {r.name: [lookup(r.summary, ("occupancy", "crowding", lv, key)) for lv in levels] for r in runs}
    labels = []
    for lv in levels:
        ns = {lookup(r.summary, ("occupancy", "crowding", lv, "n_samples")) for r in runs}
        n = ns.pop() if len(ns) == 1 else None
        labels.append(f"{lv}\n({int(n)} samples)" if n is not None else lv)
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    _grouped_bars(ax, labels, series, f"mAP_occ @ IoU {p.crowding.iou_threshold:g} x100")
    ax.set_xticklabels(labels, rotation=0, ha="center")
    ax.set_title(f"mAP_occ by crowding level ({p.crowding.class_set} classes)")
    fig.tight_layout()
    return _save(fig, path)


def _instance_image(shape, instances, colours):
    """RGB bird's-eye image: per (x, y) column, the colour of the first instance that has a
    voxel in it (instances drawn in the given order); white where none."""
    nx, ny, nz = shape
    img = np.ones((nx, ny, 3))
    for vox, colour in zip(instances, colours):
        vox = np.asarray(vox, dtype=np.int64)
        if vox.size == 0:
            continue
        col = vox // nz  # linear (x, y) column index
        xs, ys = col // ny, col % ny
        img[xs, ys] = colour[:3]
    return img


def _match_colours(gt_vox, pred_vox, cmap, min_iou: float):
    """GT instance i gets colour i; a prediction takes the colour of the GT it overlaps with
    the highest IoU (if > ``min_iou``), else black: a false positive stands out."""
    gt_sets = [set(np.asarray(v).tolist()) for v in gt_vox]
    gt_col = [cmap(i % 20) for i in range(len(gt_sets))]
    pred_col = []
    for v in pred_vox:
        pv = set(np.asarray(v).tolist())
        best, best_iou = None, min_iou
        for i, g in enumerate(gt_sets):
            inter = len(pv & g)
            iou = inter / max(len(pv | g), 1)
            if iou > best_iou:
                best, best_iou = i, iou
        pred_col.append((0.0, 0.0, 0.0, 1.0) if best is None else gt_col[best])
    return gt_col, pred_col


def _view(shape, grid_range, instances, margin=4.0, min_size=30.0):
    """Square window (metres) around every drawn voxel, so small objects stay visible."""
    vox = [np.asarray(v, dtype=np.int64) for v in instances if len(v)]
    if not vox:
        return None
    nx, ny, nz = shape
    (x0, y0, _), (x1, y1, _) = grid_range
    col = np.concatenate(vox) // nz
    xs = x0 + (col // ny + 0.5) * (x1 - x0) / nx
    ys = y0 + (col % ny + 0.5) * (y1 - y0) / ny
    cx, cy = (xs.min() + xs.max()) / 2, (ys.min() + ys.max()) / 2
    half = max(xs.max() - xs.min(), ys.max() - ys.min(), min_size) / 2 + margin
    return (max(cx - half, x0), min(cx + half, x1)), (max(cy - half, y0), min(cy + half, y1))


def plot_bev_instances(
    shape: tuple[int, int, int],
    grid_range: tuple[tuple[float, float, float], tuple[float, float, float]],
    gt_instances: list[tuple[str, np.ndarray]],
    pred_instances: list[tuple[str, float, np.ndarray]],
    path,
    title: str = "",
    camera_columns: np.ndarray | None = None,
    match_iou: float = 0.1,
) -> Path:
    """GT instance voxels (left) and predicted instance voxels (right), seen from above.

    ``gt_instances``: (class, voxel indices); ``pred_instances``: (class, score, voxel
    indices), already thresholded by the caller. Linear indices are C-order ``[x, y, z]``.
    Every GT instance has its own colour; a prediction shares the colour of the GT it
    overlaps best (IoU > ``match_iou``), unmatched predictions are black.
    ``camera_columns`` (nx, ny) bool, optional, shades the columns no camera sees.
    """
    (x0, y0, _), (x1, y1, _) = grid_range
    cmap = plt.get_cmap("tab20")
    gt_vox = [v for _, v in gt_instances]
    pred_vox = [v for _, _, v in pred_instances]
    gt_col, pred_col = _match_colours(gt_vox, pred_vox, cmap, match_iou)
    n_fp = sum(c == (0.0, 0.0, 0.0, 1.0) and len(v) > 0 for c, v in zip(pred_col, pred_vox))
    view = _view(shape, grid_range, gt_vox + pred_vox)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.2))
    panels = ((axes[0], gt_vox, gt_col, f"GT: {len(gt_vox)} instances"),
              (axes[1], pred_vox, pred_col,
               f"prediction: {len(pred_vox)} instances ({n_fp} visible and unmatched, black)"))
    for ax, insts, colours, name in panels:
        img = _instance_image(shape, insts, colours)
        if camera_columns is not None:
            img[~camera_columns] *= 0.85
        # x forward up, y left to the left: rows of img are x, columns y
        ax.imshow(img, origin="lower", extent=(y0, y1, x0, x1), interpolation="nearest")
        ax.invert_xaxis()
        ax.set_xlabel("y (m, left)")
        ax.set_ylabel("x (m, forward)")
        ax.set_title(name)
        ax.plot([0], [0], marker="^", color="k", ms=8)
        ax.set_aspect("equal")
        if view is not None:
            ax.set_xlim(view[1][1], view[1][0])
            ax.set_ylim(*view[0])
    fig.suptitle(title or "Instance occupancy, bird's-eye view (each GT instance its own colour; "
                 "a prediction takes its best-overlapping GT's colour)", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return _save(fig, path)
