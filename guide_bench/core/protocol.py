"""The evaluation protocol: one frozen, versioned config (docs/protocol.md), loaded from JSON.

Every constant of the protocol (grid, class lists, thresholds, crowding bins, splat rules)
lives in ``guide_bench/core/protocols/<name>.json`` and is read through :func:`load_protocol`.
Code never hard-codes them.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass
from functools import cache
from importlib import resources
from pathlib import Path

from guide_bench.core.errors import UserError

DEFAULT_PROTOCOL = "guide-occ-v1"


@dataclass(frozen=True)
class Grid:
    range_min: tuple[float, float, float]
    range_max: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int]

    @property
    def n_voxels(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    def scaled(self, voxel_size: float) -> Grid:
        """The same range at another voxel size (0.2 m, 0.1 m grids for splatting)."""
        shape = tuple(
            int(round((hi - lo) / voxel_size)) for lo, hi in zip(self.range_min, self.range_max)
        )
        return Grid(self.range_min, self.range_max, voxel_size, shape)


@dataclass(frozen=True)
class BuildGT:
    general_categories: tuple[str, ...]
    general_code_base: int
    general_occ3d_class: int
    candidate_semantics_below: int
    free_semantics_from: int
    pass2_enlarge_m: float
    pass2_rule: str
    centres_dtype: str
    sparseocc_pass2_enlarge_m: float
    eval_min_lidar_pts: int


@dataclass(frozen=True)
class OccupancyMAP:
    iou_thresholds: tuple[float, ...]
    tp_iou_strictly_greater: bool
    mask_predictions_with_camera: bool
    tie_order: str
    ap_recall_points: int
    ap_min_recall: float
    ap_min_precision: float
    class_sets: dict[str, tuple[str, ...]]
    no_gt_class: str


@dataclass(frozen=True)
class MIoU:
    classes: tuple[str, ...]
    general_classes: tuple[str, ...]
    pixel_owner: str


@dataclass(frozen=True)
class Crowding:
    low_max: int
    high_min: int
    iou_threshold: float
    class_set: str

    def level(self, n_instances: int) -> str:
        """Crowding level of a sample with ``n_instances`` evaluation GT instances."""
        if n_instances <= self.low_max:
            return "low"
        if n_instances >= self.high_min:
            return "high"
        return "medium"


@dataclass(frozen=True)
class Splat:
    default_threshold: float
    guide_cuda_support_voxel: float
    guide_cuda_class_thresholds: dict[str, float]
    guide_cuda_fill_classes: tuple[str, ...]
    guide_cuda_fill_scale: float
    guide_cuda_crop_voxels: tuple[int, int, int]
    guide_cuda_decoder_range: tuple[float, float, float, float, float, float]
    guide_cuda_mean_clamp_margin: float
    exact_tolerance: float


@dataclass(frozen=True)
class Detection:
    eval_config: str
    tracking_config: str
    tracking_min_score: float
    tracking_classes: tuple[str, ...]
    max_boxes_per_sample: int
    default_attributes: dict[str, str]


@dataclass(frozen=True)
class Analysis:
    """Error-analysis settings (docs/analysis.md); no effect on any protocol number.

    Bin edges e0 < e1 < ... < en give bins [e_i, e_i+1) and a last open bin [en, inf).
    """

    background_iou: float  # a false positive with IoU <= this against every GT is background
    distance_bins_m: tuple[float, ...]  # BEV distance from the ego (LIDAR_TOP keyframe ego frame)
    size_bins_voxels: tuple[float, ...]  # camera-visible voxels of the instance
    visibility_bins: tuple[float, ...]  # fraction of the instance inside mask_camera
    n_worst_samples: int  # samples the report lists and draws


MASK_MODES = ("camera", "lidar", "both", "none")  # which Occ3D visibility masks select the scored voxels


@dataclass(frozen=True)
class Semantic:
    """Occ3D semantic metrics (docs/occ3d_metrics.md): mIoU, geometry IoU, F-score, voxel PQ.

    The values are the released code's (the challenge kit's Metric_mIoU and Metric_FScore, SparseOcc's
    Metric_Panoptic). Distance bin edges e0 < ... < en give BEV rings [e_i, e_i+1) and [en, inf).
    """

    ignore_label: int  # GT voxels with this label are not scored; predicted, it means "nothing here"
    default_mask: str  # one of MASK_MODES
    fscore_threshold_acc_m: float  # a predicted point is accurate if a GT point is closer than this
    fscore_threshold_complete_m: float  # a GT point is complete if a predicted point is closer
    fscore_eps: float  # F = 2 / (1 / (acc + eps) + 1 / (completeness + eps))
    distance_bins_m: tuple[float, ...]  # BEV distance of the voxel centre from the ego
    panoptic_thing_classes: tuple[str, ...]  # split by instance; every other class is one segment
    panoptic_min_segment_voxels: int  # an unmatched segment smaller than this is neither FP nor FN
    panoptic_iou_above: float  # a (GT, predicted) segment pair is a TP when its IoU is above this
    panoptic_eps: float  # floor of the SQ and RQ denominators


@dataclass(frozen=True)
class Protocol:
    name: str
    version: int
    grid: Grid
    occ3d_classes: tuple[str, ...]
    detection_classes: tuple[str, ...]
    category_to_detection: dict[str, str]
    build_gt: BuildGT
    occupancy_map: OccupancyMAP
    miou: MIoU
    crowding: Crowding
    splat: Splat
    detection: Detection
    analysis: Analysis
    semantic: Semantic

    def __post_init__(self):
        _check_protocol(self)

    def occ3d_index(self, name: str) -> int:
        """Occ3D semantic index of a class name (section 1)."""
        return self.occ3d_classes.index(name)

    def class_set(self, key: str) -> tuple[str, ...]:
        if key not in self.occupancy_map.class_sets:
            raise UserError(
                f"unknown class set {key!r}; protocol {self.name} has "
                f"{sorted(self.occupancy_map.class_sets)}"
            )
        return self.occupancy_map.class_sets[key]

    def to_dict(self) -> dict:
        """The config as plain JSON data (what summaries embed)."""
        return _plain(self)


def _plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (dict, types.MappingProxyType)):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, tuple):
        return [_plain(v) for v in obj]
    return obj


# Config keys with one implemented value. The key is in the config so that a summary states the
# rule; any other value is refused here rather than silently scored the implemented way.
IMPLEMENTED_ONLY = {
    ("occupancy_map", "no_gt_class"): "nan_excluded",  # AP NaN, left out of the means, listed
    ("occupancy_map", "mask_predictions_with_camera"): True,
    ("miou", "pixel_owner"): "highest_score",  # a voxel is the class of its top-ranked prediction
    ("build_gt", "centres_dtype"): "float32",
}


def _check_protocol(p: Protocol) -> None:
    for (section, key), only in IMPLEMENTED_ONLY.items():
        got = getattr(getattr(p, section), key)
        if got != only or type(got) is not type(only):
            raise UserError(f"protocol {p.name}: {section}.{key} {got!r} is not implemented "
                             f"(guide-bench implements {only!r} only)")
    known = set(p.detection_classes)
    if not known <= set(p.occ3d_classes):
        raise UserError(f"protocol {p.name}: detection classes must be Occ3D class names")
    for where, names in [
        ("category_to_detection", p.category_to_detection.values()),
        ("miou.classes", p.miou.classes),
        ("detection.tracking_classes", p.detection.tracking_classes),
        ("splat.guide_cuda_class_thresholds", p.splat.guide_cuda_class_thresholds),
        ("semantic.panoptic_thing_classes", p.semantic.panoptic_thing_classes),
        *[(f"occupancy_map.class_sets[{k}]", v) for k, v in p.occupancy_map.class_sets.items()],
    ]:
        bad = sorted(set(names) - known)
        if bad:
            raise UserError(f"protocol {p.name}: {where} names unknown classes {bad}")
    if p.crowding.class_set not in p.occupancy_map.class_sets:
        raise UserError(f"protocol {p.name}: crowding.class_set {p.crowding.class_set!r} unknown")
    if p.build_gt.pass2_rule not in ("last", "nearest"):
        raise UserError(f"protocol {p.name}: build_gt.pass2_rule must be 'last' or 'nearest'")
    if p.occupancy_map.tie_order not in ("later_first", "earlier_first"):
        raise UserError(f"protocol {p.name}: occupancy_map.tie_order invalid")
    for key in ("distance_bins_m", "size_bins_voxels", "visibility_bins"):
        edges = getattr(p.analysis, key)
        if not edges or any(b <= a for a, b in zip(edges, edges[1:])):
            raise UserError(f"protocol {p.name}: analysis.{key} must be increasing bin edges")
    _check_semantic(p)


def _check_semantic(p: Protocol) -> None:
    s = p.semantic
    if p.occ3d_classes[-1] != "free":
        raise UserError(f"protocol {p.name}: the last Occ3D class must be 'free' (the semantic free id)")
    if not len(p.occ3d_classes) <= s.ignore_label <= 255:
        raise UserError(f"protocol {p.name}: semantic.ignore_label must be in {len(p.occ3d_classes)}..255")
    if s.default_mask not in MASK_MODES:
        raise UserError(f"protocol {p.name}: semantic.default_mask must be one of {list(MASK_MODES)}")
    edges = s.distance_bins_m
    if not edges or edges[0] < 0 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise UserError(f"protocol {p.name}: semantic.distance_bins_m must be increasing edges >= 0")
    positive = ("fscore_threshold_acc_m", "fscore_threshold_complete_m", "fscore_eps", "panoptic_eps")
    if any(getattr(s, k) <= 0 for k in positive) or s.panoptic_min_segment_voxels < 0:
        raise UserError(f"protocol {p.name}: semantic thresholds and eps must be > 0")
    if not 0 <= s.panoptic_iou_above < 1:
        raise UserError(f"protocol {p.name}: semantic.panoptic_iou_above must be in [0, 1)")


def _build(cls, value, where: str):
    """Turn parsed JSON into the typed, frozen dataclass ``cls``; reject unknown keys."""
    if dataclasses.is_dataclass(cls):
        if not isinstance(value, dict):
            raise UserError(f"{where}: expected an object, got {type(value).__name__}")
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(value) - set(names))
        missing = sorted(set(names) - set(value))
        if unknown:
            raise UserError(f"{where}: unknown keys {unknown}")
        if missing:
            raise UserError(f"{where}: missing keys {missing}")
        return cls(**{n: _build(hints[n], value[n], f"{where}.{n}") for n in names})
    origin = typing.get_origin(cls)
    args = typing.get_args(cls)
    if origin is tuple:
        if not isinstance(value, list):
            raise UserError(f"{where}: expected a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_build(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise UserError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_build(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise UserError(f"{where}: expected an object, got {type(value).__name__}")
        built = {str(k): _build(args[1], v, f"{where}[{k}]") for k, v in value.items()}
        return types.MappingProxyType(built)  # read-only: the config is shared and frozen
    if cls is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UserError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if not isinstance(value, cls) or (cls is int and isinstance(value, bool)):
        raise UserError(f"{where}: expected {cls.__name__}, got {value!r}")
    return value


def protocol_from_dict(data: dict, where: str = "protocol") -> Protocol:
    return _build(Protocol, data, where)


@cache
def load_protocol(name_or_path: str = DEFAULT_PROTOCOL) -> Protocol:
    """Load a protocol by name (a JSON shipped in the package) or from a JSON file path."""
    path = Path(name_or_path)
    if path.suffix == ".json" and path.exists():
        text, where = path.read_text(), str(path)
    else:
        res = resources.files("guide_bench.core.protocols") / f"{name_or_path}.json"
        if not res.is_file():
            shipped = sorted(
                p.name[:-5] for p in resources.files("guide_bench.core.protocols").iterdir()
                if p.name.endswith(".json")
            )
            raise UserError(f"unknown protocol {name_or_path!r}; shipped: {shipped}")
        text, where = res.read_text(), f"protocol {name_or_path}"
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise UserError(f"{where}: not valid JSON ({e})") from None
    return protocol_from_dict(data, where)
