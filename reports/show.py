"""Look at one sample of a scored run (``guide-bench show``, ``results.load(run).show(token)``).

The bird's-eye panel of instance occupancy: every voxel column coloured by its outcome at one
IoU threshold, matched as the metric matches (metrics.matching: the sample's predictions in
score order, ties as the protocol says, each taking the free GT of its class with the highest
IoU, a TP above the threshold), GT instances outlined, each instance labelled with its class,
score and IoU (of the false positives, the 20 highest scores from 0.3 up), distance rings, the
ego and the columns no camera sees. Beside it the side view (x-z): the same outcomes seen
across y, so a prediction floating above or sunk below its GT shows. With the run's semantic
numbers and its Occ3D tree, a third panel: per column the semantic outcome of its highest
scored voxel (correct class, wrong class, missed, false occupied), the classes present with
their counts.

Outcomes, of the voxels the metric sees (predictions AND-ed with mask_camera when the protocol
says so): **TP** a predicted voxel of a matched prediction inside its GT; **FP** any other
predicted voxel; **missed** a GT voxel no matched prediction covers (all voxels of a missed GT).
A column shows the first of TP, FP, missed that it holds. Colours are Okabe-Ito (readable with
the common colour-vision deficiencies); one legend for the figure.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import Protocol
from metrics.matching import sample_order
from reports import plots

OUTCOMES = ("TP", "FP", "missed")
OUTCOME_COLOURS = {"TP": "#0072B2", "FP": "#E69F00", "missed": "#CC79A7"}  # blue, orange, purple
OUTCOME_LABELS = {"TP": "true positive voxels", "FP": "false positive voxels", "missed": "missed GT voxels"}
RINGS_M = (10, 20, 30, 40)
# False positives labelled: the FP_LABELS_MAX highest-scoring from FP_LABEL_MIN_SCORE up. A
# model's many low-score predictions would bury the picture in text (and each label costs
# milliseconds to draw); the voxels of all of them are drawn.
FP_LABEL_MIN_SCORE = 0.3
FP_LABELS_MAX = 20


@dataclass
class Match:
    """One sample matched at one threshold: per prediction its GT (-1: FP) and best IoU."""

    threshold: float
    gt_of_pred: list[int]
    pred_of_gt: list[int]
    iou: list[float]


@dataclass
class SampleView:
    """What the panel draws of one sample: GT and predicted instances (class, [score,] voxels)."""

    token: str
    scene: str
    index: int
    shape: tuple[int, int, int]
    grid_range: tuple[tuple[float, float, float], tuple[float, float, float]]
    camera_columns: np.ndarray
    gt: list[tuple[str, np.ndarray]]
    pred: list[tuple[str, float, np.ndarray]]
    match: Match
    cameras: list | None = None  # reports.show_cameras.CameraView of the six cameras (--nusc)


def match_sample(gt, pred, threshold: float, protocol: Protocol) -> Match:
    """The metric's greedy matching of one sample (metrics.matching._greedy, in Python)."""
    occ = protocol.occupancy_map
    later_first = occ.tie_order == "later_first"
    order = sample_order(np.array([s for _, s, _ in pred], dtype=np.float64), later_first)
    gt_sets = [set(np.asarray(v).tolist()) for _, v in gt]
    pred_of_gt, gt_of_pred, ious = [-1] * len(gt), [-1] * len(pred), [0.0] * len(pred)
    for k in order.tolist():
        cls, _, v = pred[k]
        pv = set(np.asarray(v).tolist())
        best, best_g = 0.0, -1
        for g, gs in enumerate(gt_sets):
            if gt[g][0] != cls or pred_of_gt[g] >= 0:
                continue
            union = len(pv) + len(gs) - len(pv & gs)
            iou = len(pv & gs) / union if union else 0.0
            if iou > best:
                best, best_g = iou, g
        ious[k] = best
        if best_g >= 0 and (best > threshold if occ.tp_iou_strictly_greater else best >= threshold):
            gt_of_pred[k], pred_of_gt[best_g] = best_g, k
    return Match(threshold, gt_of_pred, pred_of_gt, ious)


def sample_view(store, predictions, protocol: Protocol, index: int, threshold: float) -> SampleView:
    """Sample ``index`` of a GT store with all its predictions (``predictions.get(token)``: flat
    labels, scores, vox_offsets, vox_index), matched at ``threshold``."""
    p = protocol
    names = p.detection_classes
    token = str(store.sample_token[index])
    sl = store.instances(index)
    gt = [(names[store.inst_label[n]], np.asarray(store.voxels(n), np.int64))
          for n in range(sl.start, sl.stop)]
    camera = store.camera_mask(index)
    entry = predictions.get(token)
    pred = []
    if entry is not None:
        off = entry.vox_offsets
        for i in range(len(entry.labels)):
            v = np.asarray(entry.vox_index[off[i]:off[i + 1]], np.int64)
            if p.occupancy_map.mask_predictions_with_camera:
                v = v[camera[v]]
            pred.append((names[int(entry.labels[i])], float(entry.scores[i]), v))
    match = match_sample(gt, pred, threshold, p)
    shape = tuple(store.grid_shape)
    return SampleView(token, str(store.scene_name[index]), int(index), shape,
                      (tuple(p.grid.range_min), tuple(p.grid.range_max)),
                      camera.reshape(shape).any(axis=2), gt, pred, match)


def outcome_voxels(view: SampleView) -> dict[str, np.ndarray]:
    """The linear voxel indices of each outcome (TP, FP, missed), as defined above."""
    tp = [np.intersect1d(v, view.gt[g][1])
          for (_, _, v), g in zip(view.pred, view.match.gt_of_pred) if g >= 0]
    tp = np.unique(np.concatenate(tp)) if tp else np.zeros(0, np.int64)
    pred_all = [v for _, _, v in view.pred]
    pred_all = np.unique(np.concatenate(pred_all)) if pred_all else np.zeros(0, np.int64)
    gt_all = [v for _, v in view.gt]
    gt_all = np.unique(np.concatenate(gt_all)) if gt_all else np.zeros(0, np.int64)
    return {"TP": tp, "FP": np.setdiff1d(pred_all, tp), "missed": np.setdiff1d(gt_all, tp)}


def _first_outcome(cells: list[np.ndarray], n_cells: int) -> np.ndarray:
    """(n_cells,) int8: per cell the position in ``cells`` of the first list holding it, -1 none."""
    out = np.full(n_cells, -1, np.int8)
    for k in reversed(range(len(cells))):  # the first written last: it wins
        out[cells[k]] = k
    return out


def outcome_columns(view: SampleView) -> np.ndarray:
    """(nx, ny) int8: per column the index in OUTCOMES of the first outcome it holds, -1 none."""
    nx, ny, nz = view.shape
    vox = outcome_voxels(view)
    return _first_outcome([vox[k] // nz for k in OUTCOMES], nx * ny).reshape(nx, ny)


def _side_cells(vox: np.ndarray, shape) -> np.ndarray:
    """The (x, z) cells ``x * nz + z`` of linear voxel indices: the voxels seen from the side."""
    nx, ny, nz = shape
    v = np.asarray(vox, np.int64)
    return (v // (ny * nz)) * nz + v % nz


def outcome_profile(view: SampleView) -> np.ndarray:
    """(nx, nz) int8: per (x, z) cell, the index in OUTCOMES of the first outcome of any voxel of
    that row across y (the side view), -1 none."""
    nx, _, nz = view.shape
    vox = outcome_voxels(view)
    return _first_outcome([_side_cells(vox[k], view.shape) for k in OUTCOMES], nx * nz).reshape(nx, nz)


def _outcome_image(codes: np.ndarray, colours) -> np.ndarray:
    """RGBA image of an int8 code array: code k in ``colours[k]``, transparent where -1."""
    from matplotlib.colors import to_rgba

    table = np.zeros((len(colours) + 1, 4))
    table[:-1] = [to_rgba(c) for c in colours]
    return table[codes]  # -1 picks the last row: transparent


def counts(view: SampleView) -> dict[str, int]:
    """Instances and voxels by outcome: tp, fp, fn (missed GTs) and the voxel counts."""
    vox = outcome_voxels(view)
    return {"tp": sum(g >= 0 for g in view.match.gt_of_pred), "fp": sum(g < 0 for g in view.match.gt_of_pred),
            "fn": sum(k < 0 for k in view.match.pred_of_gt),
            **{f"{k}_voxels": int(len(v)) for k, v in vox.items()}}


def _centre(vox, view: SampleView) -> tuple[float, float]:
    """(y, x) metres of the middle of an instance's columns (the panel's axes)."""
    xs, ys = plots._columns(vox, view.shape)
    (x0, y0, _), (x1, y1, _) = view.grid_range
    nx, ny, _ = view.shape
    return y0 + (ys.mean() + 0.5) * (y1 - y0) / ny, x0 + (xs.mean() + 0.5) * (x1 - x0) / nx


def labelled_false_positives(view: SampleView) -> list[int]:
    """The false positives (with voxels) that get a label: score >= FP_LABEL_MIN_SCORE, the
    FP_LABELS_MAX highest scores (the earlier instance on a tie), in score order."""
    fps = [k for k, ((_, score, vox), g) in enumerate(zip(view.pred, view.match.gt_of_pred))
           if g < 0 and len(vox) and score >= FP_LABEL_MIN_SCORE]
    return sorted(fps, key=lambda k: (-view.pred[k][1], k))[:FP_LABELS_MAX]


def draw_bev(ax, view: SampleView, title: str | None = None, legend: bool = True) -> dict[str, int]:
    """Draw the panel into ``ax``; returns :func:`counts`. Artists: the background and outcome
    images (gids ``background``, ``outcomes``), GT outlines (``gt-outline:<i>``), labels
    (``gt:<i> pred:<k>`` a matched pair, ``gt:<i>`` a missed GT, ``pred:<k>`` a false positive),
    rings (``ring:<m>``); ``legend``: the panel's own legend (a figure draws one for all panels)."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle

    (x0, y0, _), (x1, y1, _) = view.grid_range
    extent = (y0, y1, x0, x1)  # x forward up, y left to the left: rows of the images are x
    n = counts(view)
    bg = plots._background_image(view.shape, view.camera_columns)
    ax.imshow(bg, origin="lower", extent=extent, interpolation="nearest", zorder=0, gid="background")
    img = _outcome_image(outcome_columns(view), [OUTCOME_COLOURS[k] for k in OUTCOMES])
    ax.imshow(img, origin="lower", extent=extent, interpolation="nearest", zorder=1, gid="outcomes")
    for i, (_, vox) in enumerate(view.gt):
        if len(vox):
            ax.add_collection(LineCollection(plots.outline_segments(vox, view.shape, view.grid_range),
                                             colors="k", linewidths=0.8, zorder=2, gid=f"gt-outline:{i}"),
                              autolim=False)
    # one label per matched pair (at its GT), per missed GT and per false positive
    for i, (cls, vox) in enumerate(view.gt):
        if not len(vox):
            continue
        k = view.match.pred_of_gt[i]
        if k >= 0:
            text, gid = f"{cls} {view.pred[k][1]:.2f} IoU {view.match.iou[k]:.2f}", f"gt:{i} pred:{k}"
        else:
            text, gid = f"{cls} missed", f"gt:{i}"
        ax.text(*_centre(vox, view), text, fontsize=6, ha="center", va="top", zorder=3, gid=gid,
                color="k" if k >= 0 else "#7a3b64")
    fps = labelled_false_positives(view)
    for k in fps:
        cls, score, vox = view.pred[k]
        ax.text(*_centre(vox, view), f"{cls} {score:.2f} FP (IoU {view.match.iou[k]:.2f})", fontsize=6,
                ha="center", va="bottom", zorder=3, color="#a36f00", gid=f"pred:{k}")
    quiet = sum(len(v) > 0 and g < 0 for (_, _, v), g in zip(view.pred, view.match.gt_of_pred)) - len(fps)
    if quiet:
        ax.text(0.01, 0.01, f"{quiet} more false positives drawn, not labelled (labels: the "
                f"{FP_LABELS_MAX} highest scores >= {FP_LABEL_MIN_SCORE:g})", transform=ax.transAxes,
                fontsize=7, color="#a36f00", va="bottom", zorder=5, gid="unlabelled-fp",
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.85, "pad": 1.5})
    shown = [v for _, v in view.gt] + [v for _, _, v in view.pred]
    half = plots.view_half_width(view.shape, view.grid_range, shown)
    for r in RINGS_M:
        if r < half * 1.5:
            ax.add_patch(Circle((0, 0), r, fill=False, ls=":", lw=0.6, color="0.45", zorder=2,
                                gid=f"ring:{r}"))
            ax.text(r * 0.7071, r * 0.7071, f"{r} m", fontsize=6, color="0.45", zorder=2)
    ax.plot([0], [0], marker="^", color="k", ms=7, zorder=4)
    ax.set_xlim(half, -half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    t = view.match.threshold
    ax.set_title(title or f"sample {view.token}: at IoU > {t:g}, {n['tp']} TP, {n['fp']} FP, "
                          f"{n['fn']} missed of {len(view.gt)} GT", fontsize=9)
    if legend:
        ax.legend(handles=legend_handles(n), fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                  frameon=False)
    return n


def legend_handles(n: dict[str, int]) -> list:
    """The instance panels' legend entries: the outcomes with their voxel counts, the GT outline,
    the columns outside the camera view."""
    from matplotlib.patches import Patch

    handles = [Patch(color=OUTCOME_COLOURS[k], label=f"{OUTCOME_LABELS[k]} ({n[f'{k}_voxels']})")
               for k in OUTCOMES]
    return handles + [Patch(facecolor="none", edgecolor="k", label="GT instance"),
                      Patch(facecolor=plots.OUTSIDE_CAMERA, edgecolor="0.6", lw=0.5,
                            label="outside the camera view")]


def draw_profile(ax, view: SampleView) -> None:
    """The side view (x forward up, z across): per (x, z) cell the first outcome of the voxels
    of that row across y (TP, FP, missed, as the bird's-eye panel), GT instances outlined in x-z,
    so a prediction floating above or sunk below its GT shows. Artists: the image ``profile`` and
    the outlines ``gt-profile-outline:<i>``."""
    from matplotlib.collections import LineCollection

    nx, _, nz = view.shape
    (x0, _, z0), (x1, _, z1) = view.grid_range
    img = _outcome_image(outcome_profile(view), [OUTCOME_COLOURS[k] for k in OUTCOMES])
    ax.imshow(img, origin="lower", extent=(z0, z1, x0, x1), interpolation="nearest", aspect="auto",
              zorder=1, gid="profile")
    side, side_range = (nx, nz, 1), ((x0, z0, 0.0), (x1, z1, 1.0))  # (x, z) cells as columns
    for i, (_, vox) in enumerate(view.gt):
        if len(vox):
            segs = plots.outline_segments(_side_cells(vox, view.shape), side, side_range)  # (z, x)
            ax.add_collection(LineCollection(segs, colors="k", linewidths=0.6, zorder=2,
                                             gid=f"gt-profile-outline:{i}"), autolim=False)
    ax.set_xlim(z0, z1)
    ax.set_xlabel("z (m, up)")
    ax.set_title("side view (all y)", fontsize=9)
    ax.tick_params(labelleft=False)
    ax.grid(axis="x", color="0.85", lw=0.5)


# ----------------------------------------------------------------------------- semantics

SEM_OUTCOMES = ("correct", "wrong class", "missed", "false occupied")
SEM_COLOURS = {"correct": "#009E73", "wrong class": "#D55E00", "missed": "#CC79A7",
               "false occupied": "#E69F00"}  # Okabe-Ito bluish green, vermillion; as above for the others


@dataclass
class SemanticView:
    """One sample's Occ3D semantics as the semantic metrics score them: flat GT and predicted
    labels (a predicted ignore label already made free), and the scored voxels (the run's mask,
    distance filter, GT not the ignore label)."""

    token: str
    shape: tuple[int, int, int]
    grid_range: tuple[tuple[float, float, float], tuple[float, float, float]]
    classes: tuple[str, ...]  # free last
    gt: np.ndarray
    pred: np.ndarray
    scored: np.ndarray

    @property
    def free(self) -> int:
        return len(self.classes) - 1


def semantic_view(token: str, gt_labels, pred_sem, cfg) -> SemanticView:
    """``gt_labels``: an Occ3D labels record; ``pred_sem``: the predicted label grid; ``cfg``: the
    run's metrics.occ3d_semantic.SemanticConfig."""
    from metrics.occ3d_semantic import check_labels, combine_masks, voxel_geometry

    g = check_labels(gt_labels.semantics, cfg, f"sample {token}: GT semantics").reshape(-1)
    p = check_labels(pred_sem, cfg, f"sample {token}: predicted semantics").reshape(-1).copy()
    p[p == cfg.ignore] = cfg.free  # "nothing predicted here" is scored as free
    keep, _ = voxel_geometry(cfg)
    scored = combine_masks(gt_labels.mask_camera, gt_labels.mask_lidar, cfg.mask).reshape(-1) & keep
    scored &= g != cfg.ignore
    lo = tuple(cfg.range_min)
    hi = tuple(a + n * cfg.voxel_size for a, n in zip(lo, cfg.shape))
    return SemanticView(token, tuple(cfg.shape), (lo, hi), tuple(cfg.class_names), g, p, scored)


def semantic_confusion(sv: SemanticView) -> np.ndarray:
    """(C, C) int64 confusion[gt, pred] of the sample's scored voxels (the metric's matrix)."""
    C = len(sv.classes)
    m = sv.scored
    code = sv.gt[m].astype(np.int64) * C + sv.pred[m]
    return np.bincount(code, minlength=C * C).reshape(C, C)


def semantic_outcome_voxels(sv: SemanticView) -> dict[str, np.ndarray]:
    """Linear indices of the scored voxels by outcome: correct (GT class predicted), wrong class
    (another non-free class), missed (GT occupied, predicted free), false occupied (GT free,
    predicted occupied). Scored free-free voxels have none."""
    g, p, F = sv.gt, sv.pred, sv.free
    m = sv.scored
    occ_g, occ_p = m & (g != F), m & (p != F)
    masks = {"correct": occ_g & (g == p), "wrong class": occ_g & occ_p & (g != p),
             "missed": occ_g & ~occ_p, "false occupied": occ_p & ~occ_g}
    return {k: np.flatnonzero(v) for k, v in masks.items()}


def semantic_columns(sv: SemanticView) -> np.ndarray:
    """(nx, ny) int8: per column the index in SEM_OUTCOMES of its highest voxel that has an
    outcome (the scene seen from above), -1 none."""
    nx, ny, nz = sv.shape
    code = np.full(nx * ny * nz, -1, np.int8)
    for k, vox in enumerate(semantic_outcome_voxels(sv).values()):
        code[vox] = k
    code = code.reshape(nx, ny, nz)
    has = code >= 0
    top = nz - 1 - np.argmax(has[:, :, ::-1], axis=2)
    out = np.take_along_axis(code, top[:, :, None], axis=2)[:, :, 0]
    return np.where(has.any(axis=2), out, -1).astype(np.int8)


def semantic_numbers(sv: SemanticView) -> dict:
    """The sample's voxel counts by outcome and its own numbers, as the run's per-sample table
    gives them: ``mIoU_sample`` (mean over the non-free classes present of TP / (TP + FP + FN)),
    ``geometry_IoU`` (occupied = not free), ``n_voxels`` (scored); ``per_class``: for each class
    present, its correct / wrong class / missed voxels (by GT class) and false occupied (by
    predicted class); ``confusions``: the three largest (GT, predicted, voxels) between classes."""
    cm, F = semantic_confusion(sv), sv.free
    tp, n_gt, n_pred = np.diag(cm), cm.sum(axis=1), cm.sum(axis=0)
    union = n_gt + n_pred - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = tp[:F] / union[:F]
    present = union[:F] > 0
    miou = float(iou[present].mean()) if present.any() else float("nan")
    vox = {k: int(len(v)) for k, v in semantic_outcome_voxels(sv).items()}
    occ = vox["correct"] + vox["wrong class"] + vox["missed"] + vox["false occupied"]
    geo = (vox["correct"] + vox["wrong class"]) / occ if occ else float("nan")
    per_class = {}
    for c in np.flatnonzero(present):
        row = {"correct": int(tp[c]), "wrong class": int(n_gt[c] - tp[c] - cm[c, F]),
               "missed": int(cm[c, F]), "false occupied": int(cm[F, c])}
        per_class[sv.classes[c]] = row
    off = cm[:F, :F].copy()
    np.fill_diagonal(off, 0)
    top = [(int(i), int(j)) for i, j in zip(*np.unravel_index(np.argsort(-off, axis=None)[:3], off.shape))]
    confusions = [(sv.classes[i], sv.classes[j], int(off[i, j])) for i, j in top if off[i, j] > 0]
    return {"voxels": vox, "mIoU_sample": miou, "geometry_IoU": geo, "n_voxels": int(cm.sum()),
            "per_class": per_class, "confusions": confusions}


def semantic_handles(numbers: dict) -> list:
    from matplotlib.patches import Patch

    return [Patch(color=SEM_COLOURS[k], label=f"semantic: {k} ({numbers['voxels'][k]})")
            for k in SEM_OUTCOMES]


def draw_semantic(ax, sv: SemanticView, camera_columns=None, legend: bool = True) -> dict:
    """The bird's-eye panel of the semantics: per column the outcome of its highest scored voxel
    that has one (SEM_OUTCOMES), and in a box the classes present with their counts. Artists: the
    image ``semantic-outcomes``, the box ``semantic-classes``. Returns :func:`semantic_numbers`."""
    (x0, y0, _), (x1, y1, _) = sv.grid_range
    extent = (y0, y1, x0, x1)
    n = semantic_numbers(sv)
    bg = plots._background_image(sv.shape, camera_columns)
    ax.imshow(bg, origin="lower", extent=extent, interpolation="nearest", zorder=0)
    img = _outcome_image(semantic_columns(sv), [SEM_COLOURS[k] for k in SEM_OUTCOMES])
    ax.imshow(img, origin="lower", extent=extent, interpolation="nearest", zorder=1, gid="semantic-outcomes")
    ax.plot([0], [0], marker="^", color="k", ms=7, zorder=4)
    lines = ["voxels by class:", "correct / wrong / missed / false occ."]
    for cls, row in sorted(n["per_class"].items(), key=lambda kv: -sum(kv[1].values())):
        lines.append(f"{cls}: " + " / ".join(str(row[k]) for k in SEM_OUTCOMES))
    if n["confusions"]:
        lines += ["", "most confused, GT -> predicted:"]
        lines += [f"  {a} -> {b}: {v}" for a, b, v in n["confusions"]]
    ax.text(1.02, 1.0, "\n".join(lines), transform=ax.transAxes, fontsize=6.5, va="top", ha="left",
            family="monospace", gid="semantic-classes")
    ax.set_xlim(y1, y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xlabel("y (m, left)")
    ax.set_title(f"semantics (top scored voxel per column): mIoU {100 * n['mIoU_sample']:.1f}, "
                 f"geometry IoU {100 * n['geometry_IoU']:.1f}", fontsize=9)
    if legend:
        ax.legend(handles=semantic_handles(n), fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                  frameon=False)
    return n


def _semantic_config(summary: dict, protocol: Protocol):
    """The SemanticConfig the run was scored with (its summary's semantic choices)."""
    from metrics.occ3d_semantic import semantic_config

    ch = summary["semantic"]["protocol"]
    lo, hi = ch.get("distance_filter_m") or (None, None)
    return semantic_config(protocol, ch["mask"], lo, hi, ch.get("distance_at", "centre"))


def load_semantic(run_dir, summary: dict, token: str, occ3d, protocol: Protocol, predictions=None,
                  prediction_path=None) -> SemanticView | None:
    """The semantic view of one sample of a run with semantic numbers (None without them):
    the GT from the Occ3D tree ``occ3d`` (default: the one the summary records), the predictions as the
    run scored them (a directory of semantic grids, or the instance ``predictions`` painted over
    free space or the run's ray background); checked against the run's per-sample numbers."""
    from guide_bench.formats.occ3d import Occ3DTree
    from metrics.ray_eval import PaintedPredictions, SparseOccPredictions, ray_config

    if "semantic" not in summary:
        return None
    run_dir = Path(run_dir)
    cfg = _semantic_config(summary, protocol)
    tree = Occ3DTree(occ3d, protocol)
    scene = tree.scene_of(token)
    if scene is None:
        raise UserError(f"--occ3d {tree.root}: no labels.npz of sample {token} "
                         f"(expected {tree.root}/<scene>/{token}/labels.npz)")
    inputs = summary.get("inputs") or {}
    rec = inputs.get("predictions") or {}
    if rec.get("source") == "semantic grids":
        from guide_bench.formats.semantic_preds import open_semantic_predictions

        path = prediction_path or rec.get("path")
        grids = open_semantic_predictions(path, cfg.shape, None, cfg.n_classes, cfg.ignore).get(token)
        sem = grids[0] if grids is not None else np.full(cfg.shape, cfg.free, np.uint8)
    else:
        bg = (inputs.get("ray") or {}).get("background")
        rcfg = ray_config(protocol)
        painter = PaintedPredictions(protocol, rcfg, SparseOccPredictions(bg, rcfg) if bg else None)
        sem, _ = painter.paint(token, predictions.get(token) if predictions is not None else None)
    sv = semantic_view(token, tree.get(scene, token), sem, cfg)
    check_semantic_against_run(semantic_numbers(sv), run_dir, token)
    return sv


def check_semantic_against_run(n: dict, run_dir: Path, token: str) -> None:
    """The drawn scored-voxel count and per-sample mIoU must be the run's (metrics_details.json)."""
    from guide_bench.formats import run_dir as rd

    details = rd.read(run_dir, rd.DETAILS, required=False) or {}
    ps = (details.get("semantic") or {}).get("per_sample")
    if not ps or token not in ps["token"]:
        return
    i = ps["token"].index(token)
    want_n, want_m = int(ps["n_voxels"][i]), ps["mIoU_sample"][i]
    want_m = float("nan") if want_m is None else float(want_m)
    same = want_n == n["n_voxels"] and (np.isnan(want_m) and np.isnan(n["mIoU_sample"])
                                        or abs(want_m - n["mIoU_sample"]) < 1e-9)
    if not same:
        raise UserError(f"{run_dir} sample {token}: drawn semantics ({n['n_voxels']} scored voxels, mIoU "
                         f"{n['mIoU_sample']:.4f}) but the run scored ({want_n}, {want_m:.4f}): the Occ3D "
                         "tree or the predictions differ from the ones the run was scored on")


def resolve_sample(store, spec: str) -> int:
    """A sample position from a token or a position in the store (ValueError naming it)."""
    hits = np.flatnonzero(store.sample_token == spec)
    if len(hits):
        return int(hits[0])
    if spec.lstrip("-").isdigit():
        i = int(spec)
        if not 0 <= i < store.n_samples:
            raise UserError(f"--sample {spec}: the GT store has samples 0..{store.n_samples - 1}")
        return i
    raise UserError(f"--sample {spec!r}: not a sample token of the GT store, nor a position")


def store_of_run(gt, summary: dict) -> Path:
    """The GT store file ``gt`` names for a run: in a directory holding several splits' stores,
    the one of the run's recorded file name (else as ``resolve_store_path`` finds it)."""
    from guide_bench.formats.gt_store import resolve_store_path

    recorded = ((summary.get("inputs") or {}).get("gt_store") or {}).get("path")
    if recorded and Path(gt).is_dir() and (Path(gt) / Path(recorded).name).is_file():
        return Path(gt) / Path(recorded).name
    return resolve_store_path(gt)


def run_inputs(summary: dict, run_dir) -> tuple[Path, Path]:
    """The GT store and prediction file a run was scored on (metrics_summary.json's inputs)."""
    inputs = summary.get("inputs") or {}
    found = []
    for key, option in (("gt_store", "--gt"), ("predictions", "--predictions")):
        path = (inputs.get(key) or {}).get("path")
        if not path or not Path(path).exists():
            raise FileNotFoundError(f"{Path(run_dir) / 'metrics_summary.json'}: its {key} "
                                    f"{path or '(not recorded)'} is not there; pass {option}")
        found.append(Path(path))
    return found[0], found[1]


def check_against_run(n: dict, per_sample_rows, where: str) -> None:
    """The drawn instance counts must be the run's (per_sample.csv rows of the sample at the
    threshold): else the files changed since the run was scored."""
    for _, row in per_sample_rows.iterrows():
        got = (n["tp"], n["fp"], n["fn"])
        want = (int(row["tp"]), int(row["fp"]), int(row["fn"]))
        if got != want:
            raise UserError(f"{where}: drawn TP/FP/missed {got} but the run scored {want}: the GT store or "
                             "the predictions changed since the run was scored; pass the files it scored")


def load_view(run_dir, summary: dict, sample: str, gt=None, predictions=None, threshold=None):
    """The view of one sample of a scored run: its GT store and prediction file (default: the
    ones metrics_summary.json records), its protocol, matched at ``threshold`` (default the
    crowding threshold, the one per_sample.csv's worst samples use); checked against the run's
    per_sample.csv when it has one. Returns (view, protocol, the sample's per_sample.csv row or None)."""
    view, _, protocol, row = load_sample(run_dir, summary, sample, gt, predictions, threshold)
    return view, protocol, row


def load_sample(run_dir, summary: dict, sample: str, gt=None, predictions=None, threshold=None, occ3d=None,
                nusc=None):
    """As :func:`load_view`, and the sample's semantic view when the run has semantic numbers
    and ``occ3d`` (the Occ3D gts tree) is given (else None); with ``nusc`` (the nuScenes root of
    the camera images) the view's ``cameras``. Returns (view, semantic view, protocol, row)."""
    return next(iter_samples(run_dir, summary, [sample], gt, predictions, threshold, occ3d, nusc))


def iter_samples(run_dir, summary: dict, samples, gt=None, predictions=None, threshold=None, occ3d=None,
                 nusc=None):
    """:func:`load_sample` of each of ``samples``, the files read once: yields (view, semantic
    view or None, protocol, row)."""
    import pandas as pd

    from guide_bench.core.protocol import protocol_from_dict
    from guide_bench.formats.gt_store import read_gt_store
    from guide_bench.formats.predictions import read_predictions

    run_dir = Path(run_dir)
    if summary.get("occupancy") is None:
        raise UserError(f"{run_dir}: scored without instance metrics (a directory of semantic grids, or "
                        "without --gt); show draws runs of instance predictions (with their semantics beside "
                        "them when scored with --occ3d)")
    protocol = protocol_from_dict(summary["protocol"], f"{run_dir / 'metrics_summary.json'}: protocol")
    if gt is None or predictions is None:
        rec_gt, rec_preds = run_inputs(summary, run_dir)
        gt, predictions = gt or rec_gt, predictions or rec_preds
    store = read_gt_store(store_of_run(gt, summary))
    preds = read_predictions(predictions, protocol)
    if preds.carries_gaussians:
        raise UserError(f"{predictions}: Gaussian predictions; show draws voxel predictions (score writes "
                         "them with --write-preds / predict --boxes-out)")
    t = protocol.crowding.iou_threshold if threshold is None else float(threshold)
    if occ3d is None:  # the Occ3D tree the run was scored on, where its summary records it
        recorded = ((summary.get("inputs") or {}).get("occ3d") or {}).get("path")
        occ3d = recorded if recorded and Path(recorded).is_dir() else None
    csv = run_dir / "per_sample.csv"
    ps = pd.read_csv(csv, dtype={"sample": str, "crowding_level": str}) if csv.exists() else None
    for sample in samples:
        view = sample_view(store, preds, protocol, resolve_sample(store, str(sample)), t)
        row = None
        if ps is not None:
            rows = ps[(ps["sample"] == view.token) & ((ps["threshold"] - t).abs() < 1e-9)]
            check_against_run(counts(view), rows, f"{run_dir} sample {view.token}")
            row = rows.iloc[0] if len(rows) else None
        sem = None
        if occ3d is not None and "semantic" in summary:
            sem = load_semantic(run_dir, summary, view.token, occ3d, protocol, preds)
        if nusc is not None:
            view.cameras = _cameras(nusc, summary, store, preds, view)
        yield view, sem, protocol, row


def _cameras(nusc, summary: dict, store, preds, view: SampleView):
    """The six CameraViews of a view: the store's GT boxes, the predicted detection boxes from
    FP_LABEL_MIN_SCORE up, the voxels by outcome."""
    from reports import show_cameras

    version = ((summary.get("inputs") or {}).get("nusc") or {}).get("version", "v1.0-trainval")
    tables = _tables(str(nusc), version)
    sl = store.instances(view.index)
    det = preds.detections(view.token)
    boxes = np.zeros((0, 9)) if det is None else det["boxes"][det["scores"] >= FP_LABEL_MIN_SCORE]
    return show_cameras.camera_views(tables, view.token, store.ego2global_translation[view.index],
                                     store.ego2global_rotation[view.index], store.inst_box[sl], boxes,
                                     outcome_voxels(view), view.shape, view.grid_range)


_TABLES: dict = {}


def _tables(root: str, version: str):
    """One nuscenes Tables per dataset (its JSON read once for a folder of figures)."""
    from guide_bench.formats.nuscenes import Tables

    if (root, version) not in _TABLES:
        _TABLES.clear()
        _TABLES[(root, version)] = Tables(root, version)
    return _TABLES[(root, version)]


def headline(view: SampleView, run_name: str, n: dict, per_sample_row=None, sem: dict | None = None) -> str:
    """The figure's title: the run, the sample (token, position, scene) and its numbers."""
    head = (f"{run_name}: sample {view.token} (#{view.index}, {view.scene})\ninstances at IoU > "
            f"{view.match.threshold:g}: {n['tp']} TP, {n['fp']} FP, {n['fn']} missed of {len(view.gt)} GT")
    if per_sample_row is not None:
        head += (f"; crowding {per_sample_row['crowding_level']}, mIoU contribution "
                 f"{100 * float(per_sample_row['miou_contribution']):+.2f} (x100)")
    if sem is not None:
        head += (f"; semantics: mIoU {100 * sem['mIoU_sample']:.1f}, geometry IoU "
                 f"{100 * sem['geometry_IoU']:.1f} over {sem['n_voxels']} scored voxels")
    return head


def figure(view: SampleView, run_name: str, per_sample_row=None, sem: SemanticView | None = None):
    """The figure of one sample: the bird's-eye panel and beside it the side view (same x axis),
    then the semantic panel when ``sem`` is given; one legend, a title naming the run, the sample,
    its scene and its headline numbers (from the run's per_sample.csv row when given). Laid out at
    fixed sizes (no text-measuring passes). Returns (figure, counts, semantic numbers or None)."""
    right = 0.2 if sem is None else 2.5  # the semantic panel's class box sits right of it
    w, h = (11.5, 8.4) if sem is None else (16.8, 7.6)
    cam_h = 0.0 if not view.cameras else 2 * (w - 1.0) / 3 * 9 / 16 + 0.6  # two rows of 16:9 images
    fig = plots.plt.figure(figsize=(w, h + cam_h))
    ratios = (8, 1.9) if sem is None else (8, 1.9, 0.45, 8)
    rows = fig.add_gridspec(2, 1, height_ratios=(h - 1.95, cam_h), hspace=0.12) if view.cameras else None
    if rows is None:
        gs = fig.add_gridspec(1, len(ratios), width_ratios=ratios, wspace=0.04)
    else:
        gs = rows[0].subgridspec(1, len(ratios), width_ratios=ratios, wspace=0.04)
    ax = fig.add_subplot(gs[0])
    n = draw_bev(ax, view, legend=False)
    side = fig.add_subplot(gs[1], sharey=ax)
    draw_profile(side, view)
    ax.set_title("bird's-eye view (a column shows the first of TP, FP, missed it holds)", fontsize=9)
    handles, sn = legend_handles(n), None
    if sem is not None:
        sax = fig.add_subplot(gs[3], sharex=ax, sharey=ax)
        sn = draw_semantic(sax, sem, view.camera_columns, legend=False)
        handles += semantic_handles(sn)
    if view.cameras:
        from matplotlib.lines import Line2D

        from reports.show_cameras import draw_cameras

        cams = rows[1].subgridspec(2, 3, wspace=0.03, hspace=0.12)
        draw_cameras([fig.add_subplot(cams[i // 3, i % 3]) for i in range(6)], view.cameras, OUTCOME_COLOURS)
        handles += [Line2D([], [], color="k", lw=1.2, label="GT box (cameras)"),
                    Line2D([], [], color="#E69F00", lw=0.9, ls=(0, (3, 2)),
                           label=f"predicted box, score >= {FP_LABEL_MIN_SCORE:g} (cameras)")]
    fig.legend(handles=handles, fontsize=8, loc="lower center", ncol=5, frameon=False,
               bbox_to_anchor=(0.5, 0.0))
    fig.suptitle(headline(view, run_name, n, per_sample_row, sn), fontsize=10)
    top = 0.95 if view.cameras else 0.75
    plots.fixed_layout(fig, left=0.8, right=right, bottom=1.2, top=top, wspace=0.04)
    return fig, n, sn
