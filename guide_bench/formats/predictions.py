"""Prediction files: the guide-bench format (reader with validation, writer) and the released GUIDE dump.

Format ``guide-bench-preds`` version 1 (docs/score.md)::

    {"meta": {"format": "guide-bench-preds", "version": 1,
              "grid": {"range_min", "range_max", "voxel_size", "shape"},
              "class_names": [...the protocol's detection classes, in order...]},
     "results": {sample_token: {"labels": (N,) int, "scores": (N,) float,
                                "voxels": [N int arrays of linear C-order indices]
                                          (or N (M, 3) index arrays),
                                # or packed (what PredictionWriter writes): "voxel_offsets" (N+1,),
                                #    "voxel_index" (M,): instance i owns index[off[i]:off[i+1]]
                                # or "instance_grid": (X, Y, Z) int, -1 none, else instance index
                                # or "gaussians": {"means": (N,K,3), "scales": (N,K,3), "rotations": (N,K,4)}
                                "detections": {"boxes": (D, 9), "labels": (D,), "scores": (D,),
                                               "cls_scores": (D,), "track_ids": (D,)}  # optional
                                }}}

Reading is lazy: :meth:`PredictionFile.get` validates and converts one sample when scoring
asks for it, so a file of a million instances never exists twice in memory.
"""

from __future__ import annotations

import logging
import os
import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write
from guide_bench.core.protocol import Grid, Protocol
from guide_bench.core.safe_pickle import safe_load

log = logging.getLogger(__name__)

FORMAT = "guide-bench-preds"
VERSION = 1
_SAMPLE_KEYS = {"labels", "scores", "voxels", "voxel_index", "voxel_offsets", "instance_grid", "gaussians",
                "detections"}
_VOXEL_KEYS = ("voxels", "voxel_index", "instance_grid", "gaussians")
_DET_KEYS = {"boxes", "labels", "scores", "cls_scores", "track_ids"}



@dataclass(frozen=True, eq=False)
class SamplePrediction:
    """One sample's predicted instances as flat arrays (what the scoring kernels read).

    Instance n has label ``labels[n]`` (index into the protocol's detection classes), score
    ``scores[n]`` and voxels ``vox_index[vox_offsets[n]:vox_offsets[n+1]]`` (linear C-order
    indices, sorted and unique, not yet masked with mask_camera).
    """

    labels: np.ndarray  # (N,) int64
    scores: np.ndarray  # (N,) float64
    vox_offsets: np.ndarray  # (N+1,) int64
    vox_index: np.ndarray  # (M,) int64

    @staticmethod
    def empty() -> SamplePrediction:
        z = np.zeros(0, np.int64)
        return SamplePrediction(z, np.zeros(0), np.zeros(1, np.int64), z)

    def __len__(self) -> int:
        return len(self.labels)


class PredictionFile:
    """Predictions of one run, keyed by sample token; ``get`` returns validated flat arrays."""

    def __init__(self, results: dict, protocol: Protocol, where: str, meta: dict | None = None,
                 source: str = FORMAT):
        self.results, self.protocol, self.where = results, protocol, where
        self.meta = meta or {}
        self.source = source
        self._voxelizer: Callable | None = None
        self._grid: Grid = protocol.grid

    def __len__(self) -> int:
        return len(self.results)

    @property
    def tokens(self) -> list[str]:
        return list(self.results)

    @property
    def has_gaussians(self) -> bool:
        """Some sample has Gaussians only (scoring needs --splat), or Gaussians are being splatted."""
        if self._voxelizer is not None and self.carries_gaussians:
            return True
        return any(isinstance(e, dict) and "gaussians" in e and "voxels" not in e
                   and "instance_grid" not in e and "voxel_index" not in e for e in self.results.values())

    @property
    def carries_gaussians(self) -> bool:
        """Some sample has raw Gaussians (maybe next to voxels): --splat can voxelize them."""
        return any(isinstance(e, dict) and e.get("gaussians") is not None for e in self.results.values())

    @property
    def has_detections(self) -> bool:
        """Some sample carries boxes (what ``score --nusc`` evaluates)."""
        return any(isinstance(e, dict) and e.get("detections") is not None for e in self.results.values())

    @property
    def model_label(self) -> str | None:
        """``meta.model.weights`` of a file written by ``predict``: "random weights" or "checkpoint"."""
        model = self.meta.get("model") if isinstance(self.meta, dict) else None
        return model.get("weights") if isinstance(model, dict) else None

    def materialize(self, voxelizer: Callable, grid: Grid | None = None) -> PredictionFile:
        """Turn Gaussian instances into voxel sets of ``grid`` (default the protocol's) when samples
        are read: ``voxelizer(gaussians, labels) -> N voxel index arrays`` (guide_bench.splat)."""
        self._voxelizer, self._grid = voxelizer, grid or self.protocol.grid
        return self

    def check_coverage(self, sample_tokens, allow_missing: bool = False) -> int:
        """Refuse unknown tokens; refuse missing samples unless ``allow_missing`` (then: how many)."""
        wanted = set(map(str, sample_tokens))
        unknown = [t for t in self.results if t not in wanted]
        if unknown:
            raise UserError(f"{self.where}: {len(unknown)} sample token(s) not in the GT split, "
                             f"e.g. {unknown[0]!r}")
        missing = [t for t in map(str, sample_tokens) if t not in self.results]
        if missing and not allow_missing:
            raise UserError(f"{self.where}: {len(missing)} sample(s) of the split have no predictions, "
                             f"e.g. {missing[0]!r} (pass --allow-missing to score them as empty)")
        return len(missing)

    def get(self, token: str) -> SamplePrediction | None:
        entry = self.results.get(token)
        if entry is None:
            return None
        return sample_from_entry(entry, self.protocol, f"{self.where}: sample {token}", self._voxelizer,
                                 self._grid)

    def detections(self, token: str) -> dict | None:
        """The sample's validated boxes (for the nuScenes detection/tracking wrapper), or None."""
        entry = self.results.get(token)
        if not isinstance(entry, dict) or entry.get("detections") is None:
            return None
        return validate_detections(entry["detections"], self.protocol, f"{self.where}: sample {token}")


# --------------------------------------------------------------------------------------------- reading


def read_predictions(path: str | os.PathLike, protocol: Protocol,
                     infos: str | os.PathLike | None = None) -> PredictionFile:
    """Read a guide-bench prediction file, or a released GUIDE ``results.pkl`` given its infos,
    checked against ``protocol`` (its grid and detection classes)."""
    path = Path(path)
    if path.suffix not in (".pkl", ".pickle"):
        raise UserError(f"{path}: prediction files are .pkl (guide-bench format or GUIDE dump)")
    data = safe_load(path, torch_tensors=True)
    if isinstance(data, list):
        if infos is None:
            raise UserError(f"{path}: a list of per-sample results (the released GUIDE dump); "
                             "pass --infos with the infos .pkl it was made from")
        return from_guide_dump(data, read_infos_tokens(infos), protocol, str(path))
    if not isinstance(data, dict) or "meta" not in data or "results" not in data:
        raise UserError(f"{path}: not a guide-bench prediction file (expected a dict with 'meta' and "
                         "'results')")
    extra = sorted(map(str, set(data) - {"meta", "results"}))
    if extra:
        raise UserError(f"{path}: unknown top-level key(s) {extra}; a guide-bench prediction file holds "
                         "only 'meta' and 'results'")
    if infos is not None:  # accepted silently before, and recorded in the summary as an input
        raise UserError(f"{path}: a guide-bench prediction file (keyed by sample token) takes no infos; "
                         "--infos is for the released GUIDE dump only")
    check_meta(data["meta"], protocol, str(path))
    results = data["results"]
    if not isinstance(results, dict):
        raise UserError(f"{path}: field results must be a dict keyed by sample token")
    bad = [k for k in results if not isinstance(k, str)]
    if bad:
        raise UserError(f"{path}: results keys must be sample token strings, got {bad[0]!r}")
    return PredictionFile(results, protocol, str(path), data["meta"])


def check_meta(meta, protocol: Protocol, where: str) -> None:
    if not isinstance(meta, dict):
        raise UserError(f"{where}: field meta must be a dict")
    if meta.get("format") != FORMAT:
        raise UserError(f"{where}: meta.format is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise UserError(f"{where}: meta.version is {meta.get('version')!r}; this guide-bench reads "
                         f"version {VERSION}")
    names = meta.get("class_names")
    if names is None or list(names) != list(protocol.detection_classes):
        raise UserError(f"{where}: meta.class_names {names!r} differ from protocol {protocol.name}'s "
                         f"detection classes {list(protocol.detection_classes)}")
    grid = meta.get("grid")
    g = protocol.grid
    want = {"range_min": list(g.range_min), "range_max": list(g.range_max), "voxel_size": g.voxel_size,
            "shape": list(g.shape)}
    if not isinstance(grid, dict):
        raise UserError(f"{where}: meta.grid must be a dict with {sorted(want)}")
    for k, v in want.items():
        got = grid.get(k)
        ok = got is not None and np.allclose(np.asarray(got, float), np.asarray(v, float), atol=1e-6)
        if not ok or (k == "shape" and list(map(int, got)) != v):
            raise UserError(f"{where}: meta.grid.{k} is {got!r}, protocol {protocol.name} has {v!r}")


def read_infos_tokens(path: str | os.PathLike) -> list[str]:
    """Sample tokens of an mmdet3d infos .pkl, in the order the released dataset sorts them (timestamp)."""
    data = safe_load(path)
    infos = data.get("infos") if isinstance(data, dict) else data
    if not isinstance(infos, list) or not all(isinstance(i, dict) for i in infos):
        raise UserError(f"{path}: not an infos file (expected a dict with a list 'infos')")
    for i, info in enumerate(infos):
        if "token" not in info or "timestamp" not in info:
            raise UserError(f"{path}: infos[{i}] lacks 'token' or 'timestamp'")
    return [str(i["token"]) for i in sorted(infos, key=lambda e: e["timestamp"])]


def from_guide_dump(dump: list, tokens: list[str], protocol: Protocol, where: str) -> PredictionFile:
    """Map the released dump (one dict per sample, in the infos' timestamp order) to tokens.

    Per sample ``img_bbox`` holds ``occ_pred_occ`` (list of (M, 3) ``np.argwhere`` index arrays
    in the 200x200x16 grid, already AND-ed with mask_camera), ``occ_pred_scores``,
    ``occ_pred_category`` (GUIDE class order) and the boxes ``boxes_3d`` ([x, y, z, l, w, h,
    yaw, vx, vy, ...] ego frame), ``scores_3d``, ``labels_3d``, ``cls_scores``, ``instance_ids``.
    """
    if len(dump) != len(tokens):
        raise UserError(f"{where}: {len(dump)} results but the infos list {len(tokens)} samples")
    results = {}
    for i, (item, token) in enumerate(zip(dump, tokens)):
        at = f"{where}: results[{i}] (sample {token})"
        if not isinstance(item, dict):
            raise UserError(f"{at}: expected a dict")
        r = item.get("img_bbox", item.get("pts_bbox", item))
        missing = [k for k in ("occ_pred_occ", "occ_pred_scores", "occ_pred_category") if k not in r]
        if missing:
            raise UserError(f"{at}: lacks {missing} (was it made with eval_occ=True?)")
        entry = {"labels": np.asarray(r["occ_pred_category"]), "scores": np.asarray(r["occ_pred_scores"]),
                 "voxels": list(r["occ_pred_occ"])}
        if "boxes_3d" in r and "labels_3d" in r and "scores_3d" in r:
            boxes = np.asarray(r["boxes_3d"], dtype=np.float64)
            det = {"boxes": boxes[:, :9] if boxes.ndim == 2 else boxes, "labels": np.asarray(r["labels_3d"]),
                   "scores": np.asarray(r["scores_3d"])}
            if "cls_scores" in r:
                det["cls_scores"] = np.asarray(r["cls_scores"])
            if "instance_ids" in r:
                det["track_ids"] = np.asarray(r["instance_ids"])
            entry["detections"] = det
        results[token] = entry
    meta = {"format": "guide-dump", "n_samples": len(dump)}
    return PredictionFile(results, protocol, where, meta, source="guide-dump")


# --------------------------------------------------------------------------------------------- validation


def _int_array(x, at: str, field: str, ndim: int = 1) -> np.ndarray:
    a = np.asarray(x)
    if a.size == 0:
        return np.zeros((0,) * ndim if ndim == 1 else (0, 3), np.int64)
    if a.dtype.kind not in "iu" or a.ndim != ndim:
        raise UserError(f"{at}: field {field} must be a {ndim}-d integer array, got dtype {a.dtype} "
                         f"shape {a.shape}")
    return a.astype(np.int64, copy=False)


# Predicted instances a sample may hold. The released GUIDE keeps its top 300 queries (900 at
# most); the bound keeps one sample's scoring and analysis memory to a few hundred MB instead of
# letting a runaway file (10^7 instances: ~12 GB) take the machine.
MAX_INSTANCES_PER_SAMPLE = 100_000


def _labels_scores(entry, n_classes: int, at: str) -> tuple[np.ndarray, np.ndarray]:
    n = len(entry["labels"]) if hasattr(entry["labels"], "__len__") else 0
    if n > MAX_INSTANCES_PER_SAMPLE:
        raise UserError(f"{at}: field labels has {n} instances; guide-bench scores at most "
                        f"{MAX_INSTANCES_PER_SAMPLE} a sample (keep the top-scoring ones)")
    labels = _int_array(entry["labels"], at, "labels")
    scores = np.asarray(entry["scores"])
    if scores.size == 0:
        scores = np.zeros(0)
    if scores.ndim != 1 or scores.dtype.kind not in "fiu":
        raise UserError(f"{at}: field scores must be a 1-d float array, got dtype {scores.dtype} "
                         f"shape {scores.shape}")
    scores = scores.astype(np.float64, copy=False)
    if len(labels) != len(scores):
        raise UserError(f"{at}: fields labels ({len(labels)}) and scores ({len(scores)}) differ in length")
    if len(labels) and (labels.min() < 0 or labels.max() >= n_classes):
        bad = labels[(labels < 0) | (labels >= n_classes)][0]
        raise UserError(f"{at}: field labels has {bad}, outside the {n_classes} detection classes")
    if not np.all(np.isfinite(scores)):
        raise UserError(f"{at}: field scores has NaN or infinite values")
    return labels, scores


def sample_from_entry(entry, protocol: Protocol, at: str, voxelizer: Callable | None = None,
                      grid: Grid | None = None) -> SamplePrediction:
    """Validate one sample's raw entry and convert it to flat, sorted, unique voxel arrays.

    Voxel indices are into ``grid`` (default the protocol's; a finer one for splatted Gaussians)."""
    if not isinstance(entry, dict):
        raise UserError(f"{at}: expected a dict with labels, scores and voxels")
    unknown = sorted(set(entry) - _SAMPLE_KEYS)
    if unknown:
        raise UserError(f"{at}: unknown field(s) {unknown}; allowed {sorted(_SAMPLE_KEYS)}")
    for k in ("labels", "scores"):
        if k not in entry:
            raise UserError(f"{at}: missing field {k}")
    given = [k for k in _VOXEL_KEYS if entry.get(k) is not None]
    if len(given) == 2 and "gaussians" in given:
        # voxels and the raw Gaussians they came from (predict --gaussians): --splat picks these
        given = ["gaussians"] if voxelizer is not None else [k for k in given if k != "gaussians"]
    if len(given) != 1:
        raise UserError(f"{at}: give exactly one of {list(_VOXEL_KEYS)} (got {given})")
    if "voxel_offsets" in entry and given[0] not in ("voxel_index", "gaussians"):
        raise UserError(f"{at}: field voxel_offsets goes with voxel_index only")
    labels, scores = _labels_scores(entry, len(protocol.detection_classes), at)
    shape = (grid or protocol.grid).shape
    if given[0] == "gaussians":
        if voxelizer is None:
            raise UserError(f"{at}: this prediction carries Gaussians; pass --splat")
        try:
            voxels = voxelizer(entry["gaussians"], labels)
        except ValueError as e:  # the splat's own message names the instance and Gaussian, not the file
            raise UserError(f"{at}: {e}") from None
        off, vox = _from_voxel_list(voxels, len(labels), shape, at, "gaussians (splatted)")
    elif given[0] == "voxels":
        off, vox = _from_voxel_list(entry["voxels"], len(labels), shape, at, "voxels")
    elif given[0] == "voxel_index":
        off, vox = _from_packed(entry["voxel_index"], entry.get("voxel_offsets"), len(labels), shape, at)
    else:
        off, vox = _from_instance_grid(entry["instance_grid"], len(labels), shape, at)
    return SamplePrediction(labels, scores, off, vox)


def _from_voxel_list(voxels, n: int, shape, at: str, field: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(voxels, (list, tuple)):
        raise UserError(f"{at}: field {field} must be a list of {n} index arrays, "
                         f"got {type(voxels).__name__}")
    if len(voxels) != n:
        raise UserError(f"{at}: field {field} has {len(voxels)} entries but labels has {n}")
    arrs = [np.asarray(a) for a in voxels]
    lens = np.fromiter((a.shape[0] if a.ndim else -1 for a in arrs), np.int64, count=n)
    if np.any(lens < 0):
        raise UserError(f"{at}: field {field}[{int(np.argmax(lens < 0))}] is a scalar, not an index array")
    off = np.zeros(n + 1, np.int64)
    np.cumsum(lens, out=off[1:])
    full = [a for a in arrs if a.size]
    if not full:
        return off, np.zeros(0, np.int64)
    ndims = {a.ndim for a in full}
    if len(ndims) != 1:
        raise UserError(f"{at}: field {field} mixes linear indices and (M, 3) index arrays")
    try:
        flat = np.concatenate(full)
    except ValueError:
        raise UserError(f"{at}: field {field} arrays must be (M,) linear or (M, 3) indices") from None
    if flat.dtype.kind not in "iu":
        raise UserError(f"{at}: field {field} must hold integer voxel indices, got dtype {flat.dtype}")
    V = int(np.prod(shape))
    if flat.ndim == 2:
        if flat.shape[1] != 3:
            raise UserError(f"{at}: field {field} index arrays must be (M, 3), got (M, {flat.shape[1]})")
        lim = np.asarray(shape)
        if flat.min() < 0 or np.any(flat.max(axis=0) >= lim):
            inst = _instance_of_bad(off, np.any((flat < 0) | (flat >= lim), axis=1))
            raise UserError(f"{at}: field {field}[{inst}] has voxel indices outside the grid {tuple(shape)}")
        flat = (flat[:, 0].astype(np.int64) * shape[1] + flat[:, 1]) * shape[2] + flat[:, 2]
    else:
        flat = flat.astype(np.int64, copy=False)
        if flat.min() < 0 or flat.max() >= V:
            inst = _instance_of_bad(off, (flat < 0) | (flat >= V))
            raise UserError(f"{at}: field {field}[{inst}] has voxel indices outside 0..{V - 1}")
    if not _segments_strictly_increasing(off, flat):
        off, flat = _sort_unique_segments(off, flat)
    return off, flat


def _from_packed(index, offsets, n: int, shape, at: str) -> tuple[np.ndarray, np.ndarray]:
    """The writer's compact form: instance i owns ``voxel_index[voxel_offsets[i]:voxel_offsets[i+1]]``."""
    if offsets is None:
        raise UserError(f"{at}: field voxel_index needs voxel_offsets")
    off = _int_array(offsets, at, "voxel_offsets")
    vox = _int_array(index, at, "voxel_index")
    if off.shape != (n + 1,) or off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] != len(vox):
        raise UserError(f"{at}: field voxel_offsets must be {n + 1} non-decreasing offsets from 0 to "
                         f"len(voxel_index) = {len(vox)}")
    V = int(np.prod(shape))
    if len(vox) and (vox.min() < 0 or vox.max() >= V):
        inst = _instance_of_bad(off, (vox < 0) | (vox >= V))
        raise UserError(f"{at}: field voxel_index (instance {inst}) has voxel indices outside 0..{V - 1}")
    if not _segments_strictly_increasing(off, vox):
        off, vox = _sort_unique_segments(off, vox)
    return off, vox


def _instance_of_bad(off: np.ndarray, bad: np.ndarray) -> int:
    return int(np.searchsorted(off, int(np.argmax(bad)), side="right") - 1)


@njit(cache=True)
def _segments_strictly_increasing(off, vox):
    for n in range(len(off) - 1):
        for k in range(off[n] + 1, off[n + 1]):
            if vox[k] <= vox[k - 1]:
                return False
    return True


@njit(cache=True)
def _sort_unique_segments(off, vox):
    new_off = np.zeros(len(off), np.int64)
    out = np.empty(len(vox), np.int64)
    m = 0
    for n in range(len(off) - 1):
        seg = np.sort(vox[off[n]:off[n + 1]])
        for k in range(len(seg)):
            if k == 0 or seg[k] != seg[k - 1]:
                out[m] = seg[k]
                m += 1
        new_off[n + 1] = m
    return new_off, out[:m].copy()


def _from_instance_grid(grid, n: int, shape, at: str) -> tuple[np.ndarray, np.ndarray]:
    g = np.asarray(grid)
    if g.shape != tuple(shape) or g.dtype.kind not in "iu":
        raise UserError(f"{at}: field instance_grid must be an integer array of shape {tuple(shape)}, "
                         f"got dtype {g.dtype} shape {g.shape}")
    flat = g.reshape(-1)
    vox = np.flatnonzero(flat >= 0)
    inst = flat[vox].astype(np.int64)
    if len(inst) and inst.max() >= n:
        raise UserError(f"{at}: field instance_grid has instance index {int(inst.max())} "
                         f"but only {n} labels")
    order = np.argsort(inst, kind="stable")
    off = np.zeros(n + 1, np.int64)
    np.cumsum(np.bincount(inst, minlength=n), out=off[1:])
    return off, vox[order].astype(np.int64)


def validate_detections(det, protocol: Protocol, at: str) -> dict:
    """Check an optional ``detections`` entry; return it as numpy arrays (boxes float64 (D, 9))."""
    if not isinstance(det, dict):
        raise UserError(f"{at}: field detections must be a dict")
    unknown = sorted(set(det) - _DET_KEYS)
    missing = sorted({"boxes", "labels", "scores"} - set(det))
    if unknown or missing:
        raise UserError(f"{at}: field detections has unknown keys {unknown} / lacks {missing}")
    boxes = np.asarray(det["boxes"], dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 9)
    if boxes.ndim != 2 or boxes.shape[1] != 9:
        raise UserError(f"{at}: field detections.boxes must be (D, 9) [x,y,z,l,w,h,yaw,vx,vy], "
                         f"got {boxes.shape}")
    if not np.all(np.isfinite(boxes)):
        raise UserError(f"{at}: field detections.boxes has NaN or infinite values")
    labels, scores = _labels_scores(det, len(protocol.detection_classes), f"{at} detections")
    out = {"boxes": boxes, "labels": labels, "scores": scores}
    for k in ("cls_scores", "track_ids"):
        if k in det:
            a = np.asarray(det[k])
            if a.shape != (len(boxes),):
                raise UserError(f"{at}: field detections.{k} has shape {a.shape}, expected ({len(boxes)},)")
            if k == "cls_scores" and (a.dtype.kind not in "fiu" or not np.all(np.isfinite(a))):
                raise UserError(f"{at}: field detections.cls_scores must be finite numbers")
            out[k] = a
    if len(labels) != len(boxes):
        raise UserError(f"{at}: detections.boxes ({len(boxes)}) and labels ({len(labels)}) differ in length")
    return out


# --------------------------------------------------------------------------------------------- writing


def file_meta(protocol: Protocol) -> dict:
    g = protocol.grid
    return {"format": FORMAT, "version": VERSION,
            "grid": {"range_min": list(g.range_min), "range_max": list(g.range_max),
                     "voxel_size": g.voxel_size, "shape": list(g.shape)},
            "class_names": list(protocol.detection_classes), "protocol": protocol.name}


class PredictionWriter:
    """Collect a run's predictions and write them atomically on a clean exit::

        with PredictionWriter("preds.pkl", load_protocol()) as w:
            for token, labels, scores, voxels in my_model_outputs():
                w.add(token, labels, scores, voxels)

    ``voxels``: a list of N index arrays (linear C-order or (M, 3)); they are checked and
    stored packed (``voxel_offsets`` + ``voxel_index``, sorted unique int32 linear indices).
    ``add(..., detections={"boxes": (D, 9), "labels": (D,), "scores": (D,)[, "cls_scores":
    (D,)][, "track_ids": (D,)]})`` adds the sample's boxes (ego frame x, y, z, l, w, h, yaw,
    vx, vy) for the nuScenes detection and tracking scores (docs/detection.md).
    An exception inside the block writes nothing.
    """

    def __init__(self, path: str | os.PathLike, protocol: Protocol, meta: dict | None = None):
        self.path = Path(path)
        if not isinstance(protocol, Protocol):  # e.g. a name: load it first (core.protocol.load_protocol)
            raise UserError(f"PredictionWriter: protocol must be a loaded Protocol, got {protocol!r}")
        self.protocol = protocol
        self.results: dict = {}
        # extra meta fields (e.g. "model": {"config", "weights", "checkpoint"}); readers ignore unknown ones
        self.extra_meta = dict(meta or {})

    def add_entries(self, entries: dict) -> None:
        """Entries already in the written form (read back from another file of this format)."""
        dup = [t for t in entries if t in self.results]
        if dup:
            raise UserError(f"{self.path}: sample {dup[0]} added twice")
        self.results.update(entries)

    def add(self, sample_token: str, labels, scores, voxels, detections: dict | None = None,
            gaussians: dict | None = None) -> None:
        token = str(sample_token)
        at = f"{self.path}: sample {token}"
        if token in self.results:
            raise UserError(f"{at}: added twice")
        raw = {"labels": labels, "scores": scores, "voxels": list(voxels)}
        pred = sample_from_entry(raw, self.protocol, at)
        # packed (one index array per sample): a million small arrays would cost 3x in memory
        entry = {"labels": pred.labels.astype(np.int64), "scores": pred.scores.astype(np.float64),
                 "voxel_offsets": pred.vox_offsets.astype(np.int64),
                 "voxel_index": pred.vox_index.astype(np.int32)}
        if detections is not None:
            entry["detections"] = validate_detections(detections, self.protocol, at)
        if gaussians is not None:
            entry["gaussians"] = {k: np.asarray(v) for k, v in gaussians.items()}
            n = len(entry["labels"])
            if any(len(v) != n for v in entry["gaussians"].values()):
                raise UserError(f"{at}: field gaussians must have {n} instances like labels")
        self.results[token] = entry

    def write(self) -> None:
        with atomic_write(self.path) as f:
            meta = {**self.extra_meta, **file_meta(self.protocol)}
            pickle.dump({"meta": meta, "results": self.results}, f, protocol=4)
        log.info("wrote %d samples to %s", len(self.results), self.path)

    def __enter__(self) -> PredictionWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.write()


# --------------------------------------------------------------------------------------------- merging


def merge_prediction_files(files, out, protocol) -> int:
    """Combine prediction files of disjoint samples (same model) into ``out``; returns #samples."""
    from guide_bench.formats.dataset_id import check_same_dataset

    model_meta, writer, first = None, None, None
    for f in files:
        preds = read_predictions(f, protocol)
        m = preds.meta.get("model")
        if writer is None:
            model_meta, first = m, preds.meta
            keep = {k: preds.meta[k] for k in ("model", "dataset") if preds.meta.get(k)}
            writer = PredictionWriter(out, preds.protocol, meta=keep or None)
        elif _model_id(m) != _model_id(model_meta):
            raise UserError(f"{f}: made by another model ({_model_id(m)}) than {files[0]} "
                             f"({_model_id(model_meta)})")
        else:
            check_same_dataset(first, preds.meta, files[0], f)
        writer.add_entries(preds.results)
    writer.write()
    return len(writer.results)


def _model_id(m):
    if not isinstance(m, dict):
        return None
    return (m.get("config"), m.get("weights"), m.get("checkpoint_sha256"), m.get("gaussians"),
            m.get("voxels_from"), m.get("temporal"), m.get("occ_threshold"), m.get("quirks"))
