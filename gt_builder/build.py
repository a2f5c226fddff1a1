"""Per-sample instance GT (docs/protocol.md section 2), in the `guide` or `sparseocc` convention,
the labels.npz it writes, and the sample's part of the compact GT store."""

from __future__ import annotations

import zipfile
import zlib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from gt_builder.box_geometry import ego_box_geometry
from gt_builder.kernels import run_passes
from gt_builder.loaders import SampleInput, box_classes
from guide_bench.core.errors import UserError
from guide_bench.core.fileio import write_npz
from guide_bench.core.geometry import voxel_centres
from guide_bench.core.protocol import Protocol
from guide_bench.formats.occ3d import Occ3DLabels

CONVENTIONS = ("guide", "sparseocc")
# Key order of the files each released tool writes.
_KEYS = {
    "guide": ("mask_lidar", "mask_camera", "semantics", "instances"),
    "sparseocc": ("semantics", "mask_lidar", "mask_camera", "instances"),
}
_INSTANCE_DTYPE = {"guide": np.int64, "sparseocc": np.uint8}
NONE_ID = {"guide": -1, "sparseocc": 0}
UINT8_MAX_ID = 255


@dataclass(frozen=True)
class BuiltSample:
    semantics: np.ndarray  # uint8 grid (general objects relabelled 18 + k in `guide`)
    instances: np.ndarray  # int64 (-1 none) for `guide`, uint8 (0 none) for `sparseocc`
    mask_lidar: np.ndarray
    mask_camera: np.ndarray
    box_id: np.ndarray  # (N,) per annotation: its id in the grid, NONE_ID if it took no voxel
    det_label: np.ndarray  # (N,) per annotation: detection label, -1 none (BoxClasses.det_label)
    box7: np.ndarray  # (N, 7) per annotation: [x, y, z, l, w, h, yaw] in the ego frame


def _centres(protocol: Protocol):
    return _centres_cached(protocol.grid, protocol.build_gt.centres_dtype)


@cache
def _centres_cached(grid, dtype):
    return voxel_centres(grid, dtype)


def check_convention(convention: str, pass2_rule: str | None) -> None:
    if convention not in CONVENTIONS:
        raise UserError(f"unknown convention {convention!r}; choose one of {list(CONVENTIONS)}")
    if pass2_rule not in (None, "last", "nearest"):
        raise UserError(f"unknown pass-2 rule {pass2_rule!r}; choose 'last' or 'nearest'")
    if convention == "sparseocc" and pass2_rule not in (None, "nearest"):
        raise UserError("the sparseocc convention always uses the nearest box centre in pass 2")


def build_sample(sample: SampleInput, labels: Occ3DLabels, protocol: Protocol,
                 convention: str = "guide", pass2_rule: str | None = None) -> BuiltSample:
    """Instance grid of one sample; ``pass2_rule`` None takes the protocol's (guide) rule."""
    check_convention(convention, pass2_rule)
    bg = protocol.build_gt
    shape = labels.semantics.shape
    cls = box_classes(sample.names, protocol, sample.where)
    boxes = ego_box_geometry(sample)
    sem = labels.semantics.reshape(-1).copy()
    n = len(sample.names)
    if convention == "guide":
        use = np.arange(n)
        cand = sem < bg.candidate_semantics_below
        enlarge, nearest, sequential = bg.pass2_enlarge_m, (pass2_rule or bg.pass2_rule) == "nearest", False
        code = cls.general_code
        best_dtype = np.float64
    else:  # SparseOcc: only the detection classes get boxes; stuff gets one id per class
        use = np.flatnonzero(sparseocc_box_mask(sample.names, protocol))
        cand = sem < bg.free_semantics_from
        enlarge, nearest, sequential = bg.sparseocc_pass2_enlarge_m, True, True
        code = np.full(n, -1, np.int64)
        best_dtype = np.float32  # its tool keeps the best distance in a float32 array
    none = NONE_ID[convention]
    box_id = np.full(n, none, np.int64)
    sel = lambda a: np.ascontiguousarray(a[use])  # noqa: E731
    sem, inst, ids, next_id = run_passes(
        sem, cand, _centres(protocol),
        sel(boxes.geometry()), sel(boxes.index_ranges(protocol.grid)),
        sel(boxes.geometry(enlarge)), sel(boxes.index_ranges(protocol.grid, enlarge)),
        sel(boxes.centre), sel(cls.occ_class), sel(code), sel(sample.instance_inds),
        none, sequential, nearest, best_dtype,
    )
    box_id[use] = ids
    if convention == "sparseocc":
        inst, next_id = _sparseocc_stuff(sem, inst, protocol, next_id)
        if next_id - 1 > UINT8_MAX_ID:
            raise UserError(
                f"{sample.where}: the sparseocc convention stores instance ids as uint8, but this "
                f"sample needs {next_id - 1} ids (boxes plus stuff classes) > {UINT8_MAX_ID}; the "
                "released SparseOcc tool would wrap them silently. Use --convention guide."
            )
    instances = inst.astype(_INSTANCE_DTYPE[convention], copy=False).reshape(shape)
    return BuiltSample(sem.reshape(shape), instances, labels.mask_lidar, labels.mask_camera, box_id,
                       cls.det_label, boxes.box7)


def sparseocc_box_mask(names: np.ndarray, protocol: Protocol) -> np.ndarray:
    """Boxes SparseOcc's tool uses: it looks each name up among Occ3D's class names, so only the
    detection names count; raw nuScenes categories (``vehicle.car``) and the general
    categories are skipped."""
    return np.isin(np.asarray(names, dtype=str), list(protocol.detection_classes))


def sparseocc_skipped_raw(samples, protocol: Protocol) -> int:
    """Boxes with a raw nuScenes category of a detection class, which the sparseocc convention
    skips (the general categories are never boxes there)."""
    raw = list(protocol.category_to_detection)
    return int(sum(np.isin(np.asarray(s.names, dtype=str), raw).sum() for s in samples))


def _sparseocc_stuff(sem, inst, protocol: Protocol, next_id: int):
    """Every non-detection, non-free Occ3D class present in the sample gets one id, in class order."""
    free = protocol.build_gt.free_semantics_from
    det = {protocol.occ3d_index(c) for c in protocol.detection_classes}
    present = np.bincount(sem, minlength=len(protocol.occ3d_classes)) > 0
    table = np.zeros(max(len(present), 256), np.int64)
    for c in range(free):
        if c not in det and present[c]:
            table[c] = next_id
            next_id += 1
    stuff = table[sem]
    inst = np.where(stuff > 0, stuff, inst)
    return inst, next_id


# ----------------------------------------------------------------------------- files


def output_path(out_dir: Path, sample: SampleInput, convention: str) -> Path:
    """GUIDE: <out>/<scene>/<lidar_token>/labels.npz; SparseOcc: <out>/<scene>/<sample_token>/..."""
    leaf = sample.lidar_token if convention == "guide" else sample.token
    return Path(out_dir) / sample.scene_name / leaf / "labels.npz"


def write_labels(path: Path, built: BuiltSample, convention: str, compresslevel: int = 1) -> None:
    """A labels.npz readable by ``np.load``, atomic and byte-reproducible (fileio.write_npz)."""
    write_npz(path, {key: getattr(built, key) for key in _KEYS[convention]}, compresslevel)


def read_built(path: Path, convention: str, shape: tuple, sample: str) -> dict[str, np.ndarray]:
    """Read back a labels.npz this builder wrote; ValueError if it is not one (stale or broken)."""
    where = f"{path} (sample {sample})"
    try:
        with np.load(path, allow_pickle=False) as z:
            files = sorted(z.files)
            arrays = {k: z[k] for k in _KEYS[convention] if k in files}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, zlib.error) as e:
        raise UserError(f"{where}: unreadable ({e})") from None
    if files != sorted(_KEYS[convention]):
        raise UserError(f"{where}: has fields {files}, expected {sorted(_KEYS[convention])}")
    for k, a in arrays.items():
        want = _INSTANCE_DTYPE[convention] if k == "instances" else np.uint8
        if a.shape != shape or a.dtype != want:
            raise UserError(f"{where}: field {k} is {a.dtype}{a.shape}, expected {np.dtype(want)}{shape}")
    return arrays


# ----------------------------------------------------------------------------- store part


@dataclass(frozen=True)
class StorePart:
    """What the compact GT store keeps of one sample (docs/formats.md)."""

    token: str
    scene_name: str
    scene_token: str
    lidar_token: str
    timestamp: int
    ego2global_translation: np.ndarray
    ego2global_rotation: np.ndarray
    inst_label: np.ndarray
    inst_id: np.ndarray
    inst_ann_token: np.ndarray
    inst_box: np.ndarray
    inst_num_lidar_pts: np.ndarray
    vox_counts: np.ndarray
    vox_index: np.ndarray
    camera_bits: np.ndarray
    fg_index: np.ndarray
    fg_class: np.ndarray


def store_part(sample: SampleInput, built: BuiltSample, occ3d_semantics: np.ndarray,
               protocol: Protocol, convention: str) -> StorePart:
    """Evaluation GT instances of a sample (docs/protocol.md section 2): annotations with enough
    lidar points, a detection class and an id present in the grid once the voxels of free and
    above are cleared; voxels = (instances == id) & mask_camera (empty for a hidden GT)."""
    bg = protocol.build_gt
    none = NONE_ID[convention]
    inst = built.instances.reshape(-1)
    cam = built.mask_camera.reshape(-1).astype(bool)
    owned = np.flatnonzero(inst != none)  # few voxels: work on these, not on the grid
    owned = owned[built.semantics.reshape(-1)[owned] < bg.free_semantics_from]  # free and above: cleared
    owner = inst[owned].astype(np.int64)
    ids = np.where(np.isin(built.box_id, np.unique(owner)), built.box_id, none)
    enough_pts = sample.num_lidar_pts >= bg.eval_min_lidar_pts
    keep = np.flatnonzero((built.det_label >= 0) & enough_pts & (ids != none))
    seen = cam[owned]
    order = np.argsort(owner[seen], kind="stable")  # stable: voxels stay ascending per id
    vis_ids, vis_vox = owner[seen][order], owned[seen][order]
    lo = np.searchsorted(vis_ids, ids[keep], side="left")
    hi = np.searchsorted(vis_ids, ids[keep], side="right")
    is_fg = np.zeros(256, bool)
    is_fg[[protocol.occ3d_index(c) for c in protocol.miou.classes]] = True
    occ = occ3d_semantics.reshape(-1)
    fg = np.flatnonzero(cam & is_fg[occ])
    return StorePart(
        token=sample.token, scene_name=sample.scene_name, scene_token=sample.scene_token,
        lidar_token=sample.lidar_token, timestamp=sample.timestamp,
        ego2global_translation=np.asarray(sample.ego2global_translation, np.float64),
        ego2global_rotation=np.asarray(sample.ego2global_rotation, np.float64),
        inst_label=built.det_label[keep], inst_id=ids[keep], inst_ann_token=sample.ann_tokens[keep],
        inst_box=built.box7[keep],
        inst_num_lidar_pts=sample.num_lidar_pts[keep].astype(np.int64),
        vox_counts=(hi - lo).astype(np.int64),
        vox_index=np.concatenate([vis_vox[a:b] for a, b in zip(lo, hi)] + [np.zeros(0, np.int64)]),
        camera_bits=np.packbits(cam), fg_index=fg.astype(np.int64), fg_class=occ[fg].astype(np.uint8),
    )
