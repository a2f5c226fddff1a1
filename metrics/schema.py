"""The metrics summary's schema: its name and version, and the dotted paths of its numbers.

One place for both: ``metrics_summary.json`` is written with these names (metrics.summary,
``OccupancyResult.summary``), the bootstrap keys its intervals by these paths
(``bootstrap.ci95["occupancy.mAP_occ.10"]``), and score's printed table, compare and the
reports look numbers and intervals up with them.
"""

from __future__ import annotations

from guide_bench.formats.run_dir import DETAILS_SCHEMA, SUMMARY_SCHEMA  # noqa: F401 (one place: the run dir)

SCHEMA_VERSION = 1
READABLE_VERSIONS = (1,)  # summary versions the reports read


def thr_key(t: float) -> str:
    """An IoU threshold as a JSON key: 0.1 -> "0.1"."""
    return f"{t:g}"


def key(path: tuple[str, ...]) -> str:
    """The dotted key of a path into the summary (what ``bootstrap.ci95`` is keyed by)."""
    return ".".join(path)


def map_path(class_set: str, t: float) -> tuple[str, ...]:
    return ("occupancy", "mAP", class_set, thr_key(t))


def map_occ_path(class_set: str) -> tuple[str, ...]:
    return ("occupancy", "mAP_occ", class_set)


def ap_path(class_name: str, t: float) -> tuple[str, ...]:
    return ("occupancy", "AP", class_name, thr_key(t))


def miou_name(n_classes: int) -> str:
    """The summary name of the mean IoU over the protocol's mIoU classes: "mIoU_10"."""
    return f"mIoU_{n_classes}"


GENERAL_MIOU = "general"  # the mean IoU over the general-obstacle classes


def miou_path(name: str) -> tuple[str, ...]:
    """``name``: :func:`miou_name` or :data:`GENERAL_MIOU`."""
    return ("occupancy", "miou", name)


def miou_class_path(class_name: str) -> tuple[str, ...]:
    return ("occupancy", "miou", "per_class", class_name)


def crowding_map_name(t: float) -> str:
    """The summary name of a crowding level's mAP at the crowding threshold: "mAP_0.1"."""
    return f"mAP_{thr_key(t)}"


def crowding_path(level: str, name: str) -> tuple[str, ...]:
    """``name``: :func:`crowding_map_name` or "n_samples"."""
    return ("occupancy", "crowding", level, name)


def headline_values(result) -> dict[str, float]:
    """The headline numbers of an ``OccupancyResult`` (NaN kept) keyed by their dotted path:
    mAP per class set and threshold, mAP_occ per class set, the mIoUs, crowding mAP per level,
    and the AP of every class at every threshold (the report's per-class error bars)."""
    out = {}
    for cs, per_t in result.mAP.items():
        for t, v in per_t.items():
            out[key(map_path(cs, t))] = v
        out[key(map_occ_path(cs))] = result.mAP_occ[cs]
    for name, v in result.miou.items():
        out[key(miou_path(name))] = v
    leaf = crowding_map_name(result.crowding_threshold)
    for level, d in result.crowding.items():
        out[key(crowding_path(level, leaf))] = d["mAP"]
    for c, per_t in result.per_class.items():
        for t, r in per_t.items():
            out[key(ap_path(c, t))] = r.ap
    return out
