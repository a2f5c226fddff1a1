"""Pins the protocol loader: the shipped config round-trips, bad or unimplemented values are refused."""

import json
from importlib import resources

import pytest

from guide_bench.core.errors import UserError
from guide_bench.core.protocol import load_protocol, protocol_from_dict


def _raw():
    return json.loads((resources.files("guide_bench.core.protocols") / "guide-occ-v1.json").read_text())


def test_shipped_protocol_loads_and_round_trips():
    p = load_protocol()
    assert p.name == "guide-occ-v1"
    assert p.grid.shape == (200, 200, 16)
    assert p.to_dict() == _raw()
    assert p.class_set("8") == tuple(c for c in p.detection_classes if c not in ("barrier", "traffic_cone"))


def test_protocol_is_frozen():
    p = load_protocol()
    with pytest.raises(AttributeError):
        p.name = "x"
    with pytest.raises(TypeError):
        p.category_to_detection["vehicle.car"] = "truck"


def test_unknown_key_rejected():
    raw = _raw()
    raw["crowding"]["medium_max"] = 30
    with pytest.raises(ValueError, match=r"crowding: unknown keys \['medium_max'\]"):
        protocol_from_dict(raw)


def test_missing_key_and_bad_type_rejected():
    raw = _raw()
    del raw["occupancy_map"]["iou_thresholds"]
    with pytest.raises(ValueError, match="missing keys"):
        protocol_from_dict(raw)
    raw = _raw()
    raw["grid"]["voxel_size"] = "0.4"
    with pytest.raises(UserError, match=r"grid.voxel_size: expected a number"):
        protocol_from_dict(raw)


def test_unknown_class_name_rejected():
    raw = _raw()
    raw["occupancy_map"]["class_sets"]["8"].append("tram")
    with pytest.raises(ValueError, match="tram"):
        protocol_from_dict(raw)


@pytest.mark.parametrize("n,level", [(0, "low"), (20, "low"), (21, "medium"), (39, "medium"), (40, "high")])
def test_crowding_levels(n, level):
    assert load_protocol().crowding.level(n) == level


def test_scaled_grid():
    g = load_protocol().grid
    assert g.scaled(0.1).shape == (800, 800, 64)
    assert g.scaled(0.2).shape == (400, 400, 32)


def test_unknown_protocol_name():
    with pytest.raises(ValueError, match="unknown protocol 'nope'"):
        load_protocol("nope")


@pytest.mark.parametrize("section, key, value", [
    ("occupancy_map", "no_gt_class", "zero"),
    ("occupancy_map", "mask_predictions_with_camera", False),
    ("miou", "pixel_owner", "last"),
    ("build_gt", "centres_dtype", "float64"),
])
def test_unimplemented_values_refused(section, key, value):
    raw = _raw()
    raw[section][key] = value
    with pytest.raises(ValueError, match=rf"{section}\.{key} .* is not implemented"):
        protocol_from_dict(raw)


def test_every_config_key_is_read_by_the_code_or_pinned_by_the_loader():
    """A key nobody reads is a promise nobody keeps: each leaf key of the config appears in the
    code outside the loader's dataclass declarations, or in the loader's IMPLEMENTED_ONLY table."""
    from pathlib import Path

    from guide_bench.core import protocol as proto

    root = Path(__file__).resolve().parent.parent
    code = "\n".join(p.read_text() for pkg in ("guide_bench", "gt_builder", "metrics", "reports")
                     for p in (root / pkg).rglob("*.py") if p.name != "protocol.py")
    pinned = {key for _, key in proto.IMPLEMENTED_ONLY}
    sections = {k: v for k, v in _raw().items() if isinstance(v, dict)}
    unread = [f"{s}.{k}" for s, d in sections.items() if s not in ("grid", "category_to_detection")
              for k in d if k not in pinned and f".{k}" not in code]
    assert not unread
