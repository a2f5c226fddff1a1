"""Directories of per-sample semantic occupancy predictions (docs/formats.md, "Semantic predictions").

Four layouts, recognised from the directory's contents:

- ``token_npz``: ``<sample_token>.npz`` (SparseOcc, the challenge kit's submission, FlashOCC ...);
- ``fbocc_npz``: ``<scene_name>_<sample_token>.npz`` (FB-OCC's evaluation script);
- ``occ3d_tree``: ``<scene_name>/<sample_token>/labels.npz`` (the Occ3D GT layout);
- ``sparse_npy``: ``<sample_token>.npy``, an ``[N, 4]`` array of rows ``(x, y, z, label)``: voxel
  indices into the ``[x, y, z]`` grid and the Occ3D label (SurroundOcc's sparse layout, with
  Occ3D's label ids); voxels not listed are free.

In an .npz the semantic grid is the field ``pred``, ``arr_0`` or ``semantics`` (exactly one of them
may be present, else ``pred_key`` must choose), or ``pano_sem`` when none of them is; an instance
grid is read from ``pano_inst`` or ``instances`` when present. A grid is the protocol's shape or the
same voxels flat (C order, as SparseOcc reshapes it); labels 0..17 or 255 (nothing predicted).
Every refusal is a ValueError naming the file, the sample and the field.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import read_npy_file
from guide_bench.formats.occ3d import read_npz_fields

SEMANTIC_KEYS = ("pred", "arr_0", "semantics")  # the fields methods write their semantic grid to
FALLBACK_KEY = "pano_sem"  # SparseOcc's panoptic semantics, used when none of the above is there
INSTANCE_KEYS = ("pano_inst", "instances")
LAYOUTS = ("token_npz", "fbocc_npz", "occ3d_tree", "sparse_npy")


class SemanticPredictions:
    """One directory of per-sample predictions: ``tokens`` (sorted), ``get(token)``. Reads are
    independent of each other (safe from several threads)."""

    def __init__(self, root: Path, layout: str, files: dict[str, Path], shape, pred_key=None,
                 n_classes: int = 18, ignore: int = 255):
        self.root, self.layout, self.files = root, layout, files
        self.shape = tuple(int(s) for s in shape)
        self.pred_key, self.free, self.ignore = pred_key, n_classes - 1, ignore
        self.tokens = sorted(files)

    def __len__(self) -> int:
        return len(self.tokens)

    def __contains__(self, token: str) -> bool:
        return token in self.files

    def path_of(self, token: str) -> Path | None:
        return self.files.get(token)

    def get(self, token: str):
        """``(semantics uint8 grid, instances int64 grid or None)`` of a sample, None if absent."""
        path = self.files.get(token)
        if path is None:
            return None
        where = f"{path} (sample {token})"
        if self.layout == "sparse_npy":
            return self._sparse(path, where), None
        wanted = (self.pred_key,) if self.pred_key else (*SEMANTIC_KEYS, FALLBACK_KEY)
        arrays, names = read_npz_fields(path, where, (*wanted, *INSTANCE_KEYS), "not a readable .npz")
        key = self._semantic_key(arrays, names, where)
        sem = self._labels(self._grid(arrays[key], key, where), f"field {key}", where)
        inst_key = next((k for k in INSTANCE_KEYS if k in arrays), None)
        inst = None if inst_key is None else self._grid(arrays[inst_key], inst_key, where).astype(np.int64)
        return sem, inst

    def _semantic_key(self, arrays, names, where) -> str:
        if self.pred_key:
            if self.pred_key not in arrays:
                raise UserError(f"{where}: no field {self.pred_key!r} (has {names})")
            return self.pred_key
        found = [k for k in SEMANTIC_KEYS if k in arrays]
        if len(found) > 1:
            raise UserError(f"{where}: fields {found} could each be the prediction; choose one (--pred-key)")
        if found:
            return found[0]
        if FALLBACK_KEY in arrays:
            return FALLBACK_KEY
        raise UserError(f"{where}: no semantic field {list(SEMANTIC_KEYS)} (has {names})")

    def _grid(self, a: np.ndarray, key: str, where: str) -> np.ndarray:
        n = int(np.prod(self.shape))
        if a.dtype.kind not in "ui" or not (tuple(a.shape) == self.shape or a.shape == (n,)):
            raise UserError(f"{where}: field {key} is {a.dtype}{tuple(a.shape)}, expected an integer grid "
                             f"{self.shape} (or {n} voxels flat)")
        return a.reshape(self.shape)

    def _labels(self, a: np.ndarray, what: str, where: str) -> np.ndarray:
        if a.size and (a.min() < 0 or a.max() > self.free):
            bad = (a < 0) | ((a > self.free) & (a != self.ignore))
            if bad.any():
                raise UserError(f"{where}: {what} has label {int(a[bad].flat[0])}, expected 0..{self.free} "
                                 f"or {self.ignore}")
        return a.astype(np.uint8)

    def _sparse(self, path: Path, where: str) -> np.ndarray:
        try:
            a = read_npy_file(path)
        except (OSError, EOFError, ValueError) as e:
            raise UserError(f"{where}: not a readable .npy ({e})") from None
        if a.ndim != 2 or a.shape[1] != 4 or a.dtype.kind not in "uif":
            raise UserError(f"{where}: sparse prediction is {a.dtype}{a.shape}, expected [N, 4] rows "
                             "(x, y, z, label)")
        rows = a.astype(np.int64)
        if a.dtype.kind == "f" and not (np.isfinite(a).all() and (rows == a).all()):
            raise UserError(f"{where}: sparse prediction has non-integer values")
        ijk, lab = rows[:, :3], rows[:, 3]
        outside = ((ijk < 0) | (ijk >= self.shape)).any(axis=1)
        if outside.any():
            raise UserError(f"{where}: sparse row {int(np.flatnonzero(outside)[0])} index "
                             f"{ijk[outside][0].tolist()} is outside the grid {self.shape}")
        lab = self._labels(lab, "the label column", where)
        flat = np.ravel_multi_index(tuple(ijk.T), self.shape)
        uniq, first, count = np.unique(flat, return_index=True, return_counts=True)
        if len(uniq) != len(flat):
            row = int(first[np.argmax(count > 1)])
            raise UserError(f"{where}: sparse prediction lists voxel {ijk[row].tolist()} twice")
        grid = np.full(int(np.prod(self.shape)), self.free, np.uint8)
        grid[flat] = lab
        return grid.reshape(self.shape)

    def match_tokens(self, gt_tokens, allow_missing: bool = False) -> list[str]:
        """Check the predictions against the GT's samples: a prediction for a sample not in the GT
        is refused; a GT sample without a prediction too, unless ``allow_missing`` (then the
        missing ones are returned, for the caller to score as all free)."""
        gt = set(gt_tokens)
        extra = [t for t in self.tokens if t not in gt]
        if extra:
            raise UserError(f"{self.files[extra[0]]}: sample {extra[0]} is not in the GT "
                             f"({len(extra)} prediction files are not)")
        missing = sorted(gt - set(self.files))
        if missing and not allow_missing:
            raise UserError(f"{self.root}: no prediction for {len(missing)} GT samples, e.g. {missing[0]} "
                            "(--gt GT_STORE scores the samples of the store's split only; --allow-missing "
                            "scores the missing ones as all free)")
        return missing


def open_semantic_predictions(path, shape, pred_key: str | None = None, n_classes: int = 18,
                              ignore: int = 255) -> SemanticPredictions:
    """The predictions of a directory in any of the :data:`LAYOUTS` (recognised from its files)."""
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"semantic prediction directory {root} does not exist")
    if not root.is_dir():
        raise UserError(f"{root}: expected a directory of per-sample prediction files")
    found = _scan(root)
    layouts = [k for k, v in found.items() if v]
    if not layouts:
        raise UserError(f"{root}: no prediction files (<token>.npz, <scene>_<token>.npz, "
                         "<scene>/<token>/labels.npz or <token>.npy)")
    if len(layouts) > 1:
        raise UserError(f"{root}: mixes prediction layouts {layouts}; keep one per directory")
    layout = layouts[0]
    files = {}
    for token, p in found[layout]:
        if token in files:
            raise UserError(f"{root}: sample {token} has two files, {files[token]} and {p}")
        files[token] = p
    return SemanticPredictions(root, layout, files, shape, pred_key, n_classes, ignore)


def _scan(root: Path) -> dict[str, list[tuple[str, Path]]]:
    found = {k: [] for k in LAYOUTS}
    for e in os.scandir(root):
        if e.name.startswith("."):
            continue
        p = Path(e.path)
        if e.is_dir():
            for t in os.scandir(e.path):
                if t.is_dir() and os.path.isfile(os.path.join(t.path, "labels.npz")):
                    found["occ3d_tree"].append((t.name, p / t.name / "labels.npz"))
        elif e.name.endswith(".npz"):
            scene, _, token = p.stem.rpartition("_")  # sample tokens have no underscore
            found["fbocc_npz" if scene else "token_npz"].append((token, p))
        elif e.name.endswith(".npy"):
            found["sparse_npy"].append((p.stem, p))
    return found
