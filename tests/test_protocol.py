import json
from importlib import resources

import pytest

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
    with pytest.raises(TypeError, match=r"grid.voxel_size: expected a number"):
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
