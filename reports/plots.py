"""Report plots (matplotlib, Agg backend, PNG).

- :func:`plot_pr_curves`: precision-recall curves of one run, a panel per class, a line per
  IoU threshold (from metrics_details.json);
- :func:`plot_pr_runs`: several runs' curves overlaid, a panel per class, at one threshold;
- :func:`plot_per_class_ap`: per-class AP_occ bars across runs, a panel per IoU threshold,
  bootstrap error bars (and detection AP if present);
- :func:`plot_crowding`: mAP @ IoU 0.1 by crowding level across runs, bootstrap error bars;
- :func:`plot_bev_instances`: a bird's-eye view of one sample, GT instance voxels beside the
  predicted ones, filled by class, outlined by match status;
- :func:`plot_confusion`: the Occ3D confusion matrix of one run, row-normalised.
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


def save_figure(fig, path: str | os.PathLike, crop: bool = True) -> Path:
    """Write the figure as a PNG; ``crop``: to its artists' extent (an extra layout pass; figures
    laid out by :func:`fixed_layout` with everything inside them skip it)."""
    from guide_bench.core.fileio import atomic_write

    path = Path(path)
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=_DPI, bbox_inches="tight" if crop else None)
    plt.close(fig)
    return path


def fixed_layout(fig, left: float, right: float, bottom: float, top: float, wspace: float = 0.2,
                 hspace: float = 0.2) -> None:
    """Margins in inches: the layout tight_layout would find for the report's fixed-size grids,
    without its text-measuring passes (a second each per figure)."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h,
                        wspace=wspace, hspace=hspace)


def pr_curve(details: dict, class_name: str, threshold: str):
    """(recall, precision) arrays of one class and threshold from metrics_details.json, or None."""
    per_class = (details.get("occupancy") or details).get("per_class") or {}
    entry = (per_class.get(class_name) or {}).get(threshold)
    if not entry or entry.get("recall") is None or entry.get("precision") is None:
        return None
    rec = np.array([np.nan if v is None else v for v in entry["recall"]], dtype=float)
    prec = np.array([np.nan if v is None else v for v in entry["precision"]], dtype=float)
    return rec, prec, entry.get("AP"), entry.get("npos")


def _pr_legend_handles(ths, colours, min_recall: float):
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=c, lw=1.6, label=f"IoU > {t}") for t, c in zip(ths, colours)]
    r = f"{min_recall:g}"
    handles.append(Line2D([], [], color="0.6", lw=0.8, ls=":",
                          label=f"recall {r}: AP averages the precision at recall > {r} only"))
    return handles


def plot_pr_curves(details: dict, run_name: str, path, protocol: Protocol) -> Path:
    """One run: a panel per class (AP per threshold in its title), a line per IoU threshold,
    one legend below the panels (no legend covers a curve)."""
    p = protocol
    classes = p.detection_classes
    ths = [f"{t:g}" for t in p.occupancy_map.iou_thresholds]
    colours = plt.cm.viridis(np.linspace(0, 0.85, len(ths)))
    fig, axes = _pr_grid(len(classes))
    for ax, c in zip(axes.flat, classes):
        aps = []
        for t, colour in zip(ths, colours):
            curve = pr_curve(details, c, t)
            if curve is not None:
                ax.plot(curve[0], curve[1], color=colour, lw=1.6)
            ap = None if curve is None else curve[2]
            aps.append("n/a" if ap is None else f"{100 * ap:.1f}")
        npos = (pr_curve(details, c, ths[0]) or (None, None, None, None))[3]
        _pr_panel(ax, p, f"{c} (GT {npos})" if npos is not None else c,
                  f"AP {' / '.join(aps)}" if npos is not None else None)
    _pr_finish(fig, axes, len(classes), _pr_legend_handles(ths, colours, p.occupancy_map.ap_min_recall),
               f"Instance occupancy precision-recall: {run_name} (AP x100 at IoU > {' / '.join(ths)})")
    return save_figure(fig, path, crop=False)


def plot_pr_runs(details_by_run: dict[str, dict], threshold: str, path,
                 protocol: Protocol) -> Path:
    """Several runs overlaid: a panel per class, a line per run, at one IoU threshold."""
    from matplotlib.lines import Line2D

    p = protocol
    classes = p.detection_classes
    names = list(details_by_run)
    colours = [plt.get_cmap("tab10")(i % 10) for i in range(len(names))]
    styles = ["-", "--", "-.", (0, (5, 1, 1, 1))]
    fig, axes = _pr_grid(len(classes))
    for ax, c in zip(axes.flat, classes):
        npos, aps = None, []
        for k, (name, colour) in enumerate(zip(names, colours)):
            curve = pr_curve(details_by_run[name], c, threshold)
            if curve is not None:
                ax.plot(curve[0], curve[1], color=colour, lw=1.5, ls=styles[k % len(styles)])
                npos = curve[3] if npos is None else npos
            aps.append("n/a" if curve is None or curve[2] is None else f"{100 * curve[2]:.1f}")
        _pr_panel(ax, p, f"{c} (GT {npos})" if npos is not None else c,
                  f"AP {' / '.join(aps)}" if npos is not None else None)
    handles = [Line2D([], [], color=col, lw=1.5, ls=styles[k % len(styles)], label=n)
               for k, (n, col) in enumerate(zip(names, colours))]
    handles += _pr_legend_handles([], [], p.occupancy_map.ap_min_recall)
    _pr_finish(fig, axes, len(classes), handles,
               f"Precision-recall at IoU > {threshold}, runs overlaid (AP x100: {' / '.join(names)})")
    return save_figure(fig, path, crop=False)


def _pr_grid(n_classes: int, ncol: int = 5):
    nrow = int(np.ceil(n_classes / ncol))
    return plt.subplots(nrow, ncol, figsize=(3.0 * ncol, 2.9 * nrow + 0.8), sharex=True, sharey=True,
                        squeeze=False)


def _pr_panel(ax, p: Protocol, title: str, ap_text: str | None) -> None:
    ax.set_title(title if ap_text is None else f"{title}\n{ap_text}", fontsize=9)
    ax.axvline(p.occupancy_map.ap_min_recall, color="0.6", lw=0.8, ls=":")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    if ap_text is None:
        ax.text(0.5, 0.5, "no GT", ha="center", va="center", transform=ax.transAxes, color="0.5")


def _pr_finish(fig, axes, n_classes: int, handles, title: str) -> None:
    for ax in axes.flat[n_classes:]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("recall")
    for ax in axes[:, 0]:
        ax.set_ylabel("precision")
    fig.suptitle(title, fontsize=11)
    # room for the suptitle, two-line panel titles, tick labels and the legend below
    fixed_layout(fig, left=0.65, right=0.2, bottom=0.95, top=0.85, wspace=0.15, hspace=0.45)
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 4), fontsize=8, frameon=False)


def ci_errors(run: Run, key: str):
    """The run's bootstrap 95% interval of a summary key, or None."""
    ci = ((run.summary.get("bootstrap") or {}).get("ci95") or {}).get(key)
    return None if ci is None or any(v is None for v in ci) else ci


SQRT_BELOW = 0.2  # a series whose largest bar is under this share of the largest of all


def needs_sqrt_scale(series: dict[str, list]) -> bool:
    """True when a series' largest value is under :data:`SQRT_BELOW` of the largest of all: on a
    linear axis its bars would all but vanish (a near-oracle baseline beside models at AP 0-2.5)."""
    tops = [max((a for a in vals if a is not None and np.isfinite(a)), default=0.0)
            for vals in series.values()]
    top = max(tops, default=0.0)
    return top > 0 and any(0 < t < SQRT_BELOW * top for t in tops)


def _sqrt_axis(ax, top: float) -> None:
    ax.set_yscale("function", functions=(lambda v: np.sqrt(np.clip(v, 0, None)), np.square))
    steps = (0, 1, 2.5, 5, 10, 25, 50, 100) if top < 20 else (0, 1, 5, 10, 25, 50, 75, 100)
    ticks = [t for t in steps if t <= max(top, 1) * 1.05]
    ax.set_yticks(ticks)
    ax.set_yticklabels([f"{t:g}" for t in ticks])


ZERO_MARK, MISSING_MARK = "0", "n/a"  # bar-less values: an AP of 0 and an undefined one


def grouped_bars(ax, labels, series: dict[str, list], ylabel: str, errors: dict[str, list] | None = None):
    """Bars per label and series (x100); ``errors``: per series, per label a (lo, hi) interval or
    None, drawn as error bars. A value of 0 is marked "0" in its series' colour, a missing one
    "n/a" in grey; where one series would vanish beside another the axis is square-root scaled."""
    n = max(len(series), 1)
    width = 0.8 / n
    x = np.arange(len(labels))
    any_ci = False
    sqrt = needs_sqrt_scale(series)
    for i, (name, vals) in enumerate(series.items()):
        v = np.array([np.nan if a is None else 100 * a for a in vals], dtype=float)
        xs = x + (i - (n - 1) / 2) * width
        bars = ax.bar(xs, np.nan_to_num(v), width, label=name)
        colour = bars.patches[0].get_facecolor() if bars.patches else "k"
        for xi, vi in zip(xs, v):
            if np.isnan(vi):
                ax.text(xi, 0, MISSING_MARK, ha="center", va="bottom", fontsize=6.5, rotation=90,
                        color="0.45")
            elif vi == 0:
                ax.text(xi, 0, ZERO_MARK, ha="center", va="bottom", fontsize=7, fontweight="bold",
                        color=colour)
        cis = (errors or {}).get(name) or [None] * len(vals)
        for xi, vi, ci in zip(xs, v, cis):
            if ci is not None and not np.isnan(vi):
                any_ci = True
                ax.errorbar(xi, vi, yerr=[[max(vi - 100 * ci[0], 0)], [max(100 * ci[1] - vi, 0)]],
                            color="k", lw=0.9, capsize=2)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=30, ha="right")
    if sqrt:
        _sqrt_axis(ax, ax.get_ylim()[1])
        ylabel += "\n(square-root scale)"
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    # beside the axes, never over a bar
    ax.legend(fontsize=8, title="whiskers: 95% scene-\nbootstrap interval" if any_ci else None,
              title_fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)


def plot_per_class_ap(runs: list[Run], path, protocol: Protocol) -> Path:
    """AP_occ per class at each IoU threshold (a panel each, bootstrap intervals as error bars
    where the run has them) and, if scored, nuScenes detection AP."""
    p = protocol
    classes = p.detection_classes
    ths = [f"{t:g}" for t in p.occupancy_map.iou_thresholds]
    panels = [(f"AP_occ @ IoU {t} x100",
               {r.name: [lookup(r.summary, ("occupancy", "AP", c, t)) for c in classes] for r in runs},
               {r.name: [ci_errors(r, f"occupancy.AP.{c}.{t}") for c in classes] for r in runs}) for t in ths]
    if any(r.summary.get("detection") for r in runs):
        panels.append(("detection AP (nuScenes) x100",
                       {r.name: [lookup(r.summary, ("detection", "per_class_AP", c)) for c in classes]
                        for r in runs}, None))
    fig, axes = plt.subplots(len(panels), 1, figsize=(max(8, 0.9 * len(classes) * max(1, len(runs) / 2)),
                                                      3.2 * len(panels)), squeeze=False)
    for ax, (ylabel, series, errors) in zip(axes[:, 0], panels):
        grouped_bars(ax, classes, series, ylabel, errors)
    axes[0, 0].set_title("Per-class AP across runs")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_crowding(runs: list[Run], path, protocol: Protocol) -> Path:
    """mAP at the crowding IoU threshold (not mAP_occ, the mean over thresholds) per crowding
    level, with bootstrap intervals where the run has them."""
    p = protocol
    levels = ("low", "medium", "high")
    t = schema.thr_key(p.crowding.iou_threshold)
    leaf = schema.crowding_map_name(p.crowding.iou_threshold)
    series = {r.name: [lookup(r.summary, schema.crowding_path(lv, leaf)) for lv in levels] for r in runs}
    errors = {r.name: [ci_errors(r, schema.key(schema.crowding_path(lv, leaf))) for lv in levels]
              for r in runs}
    labels = []
    for lv in levels:
        ns = {lookup(r.summary, ("occupancy", "crowding", lv, "n_samples")) for r in runs}
        n = ns.pop() if len(ns) == 1 else None
        labels.append(f"{lv}\n({int(n)} samples)" if n is not None else lv)
    n_cls = len(p.class_set(p.crowding.class_set))
    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    grouped_bars(ax, labels, series, f"mAP @ IoU {t} ({n_cls} classes) x100", errors)
    ax.set_xticklabels(labels, rotation=0, ha="center")
    ax.set_title(f"mAP @ IoU {t} by crowding level (class set {p.crowding.class_set})")
    fig.tight_layout()
    return save_figure(fig, path)


MATCHED, UNMATCHED = "#00a000", "#e00000"  # outline colours: matched / not matched
# fill colours per class in the protocol's order: no pure green or red (the outlines' colours) and
# no grey (the shade of the columns outside the camera view); barrier (6th) is black
CLASS_PALETTE = ("#1f77b4", "#ff7f0e", "#8c564b", "#9467bd", "#bcbd22", "#000000", "#e377c2",
                 "#17becf", "#f0c000", "#393b79")
OUTSIDE_CAMERA = (0.85, 0.85, 0.85)  # background of the columns no camera sees


def match_instances(gt: list[tuple[str, np.ndarray]], pred: list[tuple[str, float, np.ndarray]],
                    min_iou: float) -> tuple[list[int], list[int]]:
    """One-to-one matches as the metric makes them: predictions by descending score, each
    takes the still unmatched GT of its class with the highest voxel IoU > ``min_iou``.
    Returns per GT the matched prediction's index and per prediction the GT's (-1: none)."""
    gt_sets = [set(np.asarray(v).tolist()) for _, v in gt]
    gt_of_pred, pred_of_gt = [-1] * len(pred), [-1] * len(gt)
    for k in sorted(range(len(pred)), key=lambda i: -pred[i][1]):
        cls, _, v = pred[k]
        pv = set(np.asarray(v).tolist())
        best, best_iou = -1, min_iou
        for i, g in enumerate(gt_sets):
            if pred_of_gt[i] >= 0 or gt[i][0] != cls:
                continue
            iou = len(pv & g) / max(len(pv | g), 1)
            if iou > best_iou:
                best, best_iou = i, iou
        if best >= 0:
            gt_of_pred[k], pred_of_gt[best] = best, k
    return pred_of_gt, gt_of_pred


def _class_colours(classes) -> dict[str, tuple]:
    from matplotlib.colors import to_rgba

    return {c: to_rgba(CLASS_PALETTE[i % len(CLASS_PALETTE)]) for i, c in enumerate(classes)}


def _columns(vox, shape) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) grid indices of the columns an instance occupies."""
    nx, ny, nz = shape
    col = np.unique(np.asarray(vox, dtype=np.int64) // nz)
    return col // ny, col % ny


def _fill_image(shape, instances: list[tuple[str, np.ndarray]], colours: dict) -> np.ndarray:
    """RGBA bird's-eye image, rows x and columns y: each occupied column in its instance's class
    colour (later instances drawn over earlier ones); transparent where none."""
    nx, ny, _ = shape
    img = np.zeros((nx, ny, 4))
    for cls, vox in instances:
        if len(vox):
            xs, ys = _columns(vox, shape)
            img[xs, ys] = colours[cls]
    return img


def _background_image(shape, camera_columns: np.ndarray | None) -> np.ndarray:
    """RGB: white, :data:`OUTSIDE_CAMERA` grey on the columns no camera sees."""
    img = np.ones((shape[0], shape[1], 3))
    if camera_columns is not None:
        img[~camera_columns] = OUTSIDE_CAMERA
    return img


def outline_segments(vox, shape, grid_range, grow: int = 0) -> np.ndarray:
    """[n, 2, 2] (y, x) segments in metres of the footprint's boundary: every voxel edge between
    a column the instance occupies and one it does not; ``grow``: of the footprint grown by that
    many columns all round (8-neighbours), so the line runs outside the instance's own columns."""
    nx, ny, _ = shape
    (x0, y0, _), (x1, y1, _) = grid_range
    xs, ys = _columns(vox, shape)
    pad = grow + 1                                                # a free border all round
    mask = np.zeros((nx + 2 * pad, ny + 2 * pad), bool)
    for dx in range(-grow, grow + 1):
        for dy in range(-grow, grow + 1):
            mask[xs + pad + dx, ys + pad + dy] = True
    vx, vy = (x1 - x0) / nx, (y1 - y0) / ny
    x0, y0 = x0 - (pad - 1) * vx, y0 - (pad - 1) * vy              # metres of mask row / column 1
    segs = []
    ex, ey = np.nonzero(mask[1:] != mask[:-1])                    # between rows ex - 1 and ex
    xe = x0 + ex * vx
    segs.append(np.stack([np.stack([y0 + (ey - 1) * vy, xe], -1), np.stack([y0 + ey * vy, xe], -1)], 1))
    ex, ey = np.nonzero(mask[:, 1:] != mask[:, :-1])              # between columns ey - 1 and ey
    ye = y0 + ey * vy
    segs.append(np.stack([np.stack([ye, x0 + (ex - 1) * vx], -1), np.stack([ye, x0 + ex * vx], -1)], 1))
    return np.concatenate(segs)


Z_BACKGROUND, Z_FILL, Z_OUTLINE = 0, 1, 2
OUTLINE_GROW = 1  # outlines run one column outside the footprint: a small instance keeps its fill


def _outline(ax, vox, shape, grid_range, colour) -> None:
    """The instance's footprint outlined one column outside its voxel edges (never over its fill)."""
    if len(vox):
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(outline_segments(vox, shape, grid_range, OUTLINE_GROW),
                                         colors=[colour], linewidths=0.9, zorder=Z_OUTLINE))


def view_half_width(shape, grid_range, instances, margin=4.0, min_half=15.0):
    """Window centred on the ego (symmetric in x and y) that holds every drawn voxel."""
    vox = [np.asarray(v, dtype=np.int64) for v in instances if len(v)]
    (x0, y0, _), (x1, y1, _) = grid_range
    limit = min(-x0, x1, -y0, y1)
    if not vox:
        return limit
    nx, ny, nz = shape
    col = np.concatenate(vox) // nz
    xs = x0 + (col // ny + 0.5) * (x1 - x0) / nx
    ys = y0 + (col % ny + 0.5) * (y1 - y0) / ny
    return min(max(np.abs(xs).max(), np.abs(ys).max(), min_half) + margin, limit)


def plot_bev_instances(
    shape: tuple[int, int, int],
    grid_range: tuple[tuple[float, float, float], tuple[float, float, float]],
    gt_instances: list[tuple[str, np.ndarray]],
    pred_instances: list[tuple[str, float, np.ndarray]],
    path,
    title: str = "",
    camera_columns: np.ndarray | None = None,
    match_iou: float = 0.1,
    *,
    protocol: Protocol,
    pred_label: str = "prediction",
) -> Path:
    """GT instance voxels (left) and predicted instance voxels (right), seen from above.

    ``gt_instances``: (class, voxel indices); ``pred_instances``: (class, score, voxel
    indices), already thresholded by the caller. Linear indices are C-order ``[x, y, z]``.
    Fill colour: the class (legend below). Outline: green where the instance is matched
    (one-to-one, same class, IoU > ``match_iou``, see :func:`match_instances`), red where not.
    ``camera_columns`` (nx, ny) bool, optional, shades the columns no camera sees.
    ``pred_label`` names the right panel's predictions (the run, or the file).
    """
    import textwrap

    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    p = protocol
    (x0, y0, _), (x1, y1, _) = grid_range
    colours = _class_colours(p.detection_classes)
    pred_of_gt, gt_of_pred = match_instances(gt_instances, pred_instances, match_iou)
    pred_inst = [(c, v) for c, _, v in pred_instances]
    n_match = sum(i >= 0 for i in pred_of_gt)
    half = view_half_width(shape, grid_range, [v for _, v in gt_instances] + [v for _, v in pred_inst])
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.6))
    panels = ((axes[0], gt_instances, pred_of_gt,
               f"GT: {len(gt_instances)} instances, {n_match} matched"),
              (axes[1], pred_inst, gt_of_pred,
               f"{pred_label}: {len(pred_inst)} instances, {n_match} matched"))
    for ax, insts, match, name in panels:
        # x forward up, y left to the left: rows of the images are x, columns y
        extent = (y0, y1, x0, x1)
        ax.imshow(_background_image(shape, camera_columns), origin="lower", extent=extent,
                  interpolation="nearest", zorder=Z_BACKGROUND)
        ax.imshow(_fill_image(shape, insts, colours), origin="lower", extent=extent,
                  interpolation="nearest", zorder=Z_FILL)
        for (_, vox), m in zip(insts, match):
            _outline(ax, vox, shape, grid_range, MATCHED if m >= 0 else UNMATCHED)
        ax.set_xlim(half, -half)
        ax.set_ylim(-half, half)
        ax.set_xlabel("y (m, left)")
        ax.set_ylabel("x (m, forward)")
        ax.set_title(name, fontsize=10)
        ax.plot([0], [0], marker="^", color="k", ms=8, zorder=Z_FILL + 1)
        ax.set_aspect("equal")
    present = [c for c in p.detection_classes if any(c == k for k, _ in gt_instances + pred_inst)]
    handles = [Patch(color=colours[c], label=c) for c in present]
    handles += [Line2D([], [], color=MATCHED, lw=1.5, label=f"matched (same class, IoU > {match_iou:g})"),
                Line2D([], [], color=UNMATCHED, lw=1.5, label="not matched")]
    if camera_columns is not None:
        handles.append(Patch(facecolor=OUTSIDE_CAMERA, edgecolor="0.6", lw=0.5,
                             label="outside the camera view"))
    ncol = 7
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), ncol), fontsize=8, frameon=False)
    lines = textwrap.wrap(title or "Instance occupancy, bird's-eye view", 110)  # fits the figure width
    fig.suptitle("\n".join(lines), fontsize=10)
    n_rows = int(np.ceil(len(handles) / ncol))
    fixed_layout(fig, left=0.75, right=0.2, bottom=0.6 + 0.2 * n_rows, top=0.55 + 0.2 * len(lines),
                 wspace=0.25)
    return save_figure(fig, path, crop=False)


def row_shares(confusion) -> np.ndarray:
    """Each row of a (GT, prediction) count matrix divided by its sum: the share of the GT class's
    voxels per predicted class; NaN rows where the class has no GT voxel."""
    cm = np.asarray(confusion, np.float64)
    n = cm.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, cm / np.where(n > 0, n, 1), np.nan)


def share_text(v: float) -> str:
    """A cell's label: the share x100 rounded; ``<1`` for a non-zero share under 0.5% and ``>99``
    for one over 99.5% but not all (so rounding never hides the rest of the row); empty for 0."""
    if not np.isfinite(v) or v == 0:
        return ""
    if 100 * v < 0.5:
        return "<1"
    return ">99" if 99.5 <= 100 * v and v < 1 else f"{100 * v:.0f}"


def plot_confusion(confusion, classes, path, title: str, free: str = "free") -> Path:
    """The Occ3D confusion matrix of one run, row-normalised: row = GT class (its voxel count in
    the tick label), column = predicted class, cell = the share of the row's voxels (x100, the
    colour and the number); a class without GT voxels is a grey row. Thin lines set ``free`` (in
    the matrix, never averaged) apart."""
    cm = np.asarray(confusion, np.int64)
    shares = row_shares(cm)
    n = len(classes)
    gt_voxels = cm.sum(axis=1)
    fig, ax = plt.subplots(figsize=(11.5, 10))
    cmap = plt.get_cmap("Blues").with_extremes(bad="0.85")  # grey: a GT class without voxels
    image = ax.imshow(np.ma.masked_invalid(shares), cmap=cmap, vmin=0, vmax=1, interpolation="nearest")
    for i in range(n):
        for j in range(n):
            text = share_text(shares[i, j])
            if text:
                ax.text(j, i, text, ha="center", va="center", fontsize=7.5,
                        color="white" if shares[i, j] > 0.55 else "black")
    ax.set_xticks(range(n))
    ax.set_xticklabels(classes, rotation=50, ha="right", rotation_mode="anchor", fontsize=9)
    ax.set_yticks(range(n))
    ax.set_yticklabels([f"{c} ({k:,})" if k else f"{c} (no GT)" for c, k in zip(classes, gt_voxels)],
                       fontsize=9)
    ax.set_xlabel("predicted class")
    ax.set_ylabel("GT class (its scored voxels)")
    if free in classes:
        k = list(classes).index(free)
        for edge in (k - 0.5, k + 0.5):
            ax.axhline(edge, color="0.3", lw=0.8)
            ax.axvline(edge, color="0.3", lw=0.8)
    bar = fig.colorbar(image, ax=ax, fraction=0.04, pad=0.02)
    bar.set_label("share of the GT class's voxels (cells: x100, rounded)")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)
