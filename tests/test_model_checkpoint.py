"""Checkpoints: strict load of the released names/shapes, torchvision ResNet names, bad files."""

from __future__ import annotations

import ast
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from guide_bench.model import build_model  # noqa: E402
from guide_bench.model import checkpoint as ckpt  # noqa: E402
from guide_bench.model.backbone import ResNet  # noqa: E402

SPEC = Path(__file__).parent / "data" / "guide_state_dict.tsv"


def _spec():
    rows = []
    for line in SPEC.read_text().splitlines():
        name, shape, dtype = line.split("\t")
        rows.append((name, tuple(ast.literal_eval(shape)), dtype))
    return rows


def _random_state(rows, seed=0):
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for name, shape, dtype in rows:
        if dtype == "int64":
            sd[name] = torch.randint(0, 100, shape, generator=g)
        else:
            sd[name] = torch.randn(shape, generator=g)
    return sd


@pytest.fixture(scope="module")
def official():
    return build_model("official")


def test_official_has_exactly_the_released_names_and_shapes(official):
    rows = _spec()
    assert len(rows) == 964
    own = official.state_dict()
    assert list(own) == [r[0] for r in rows] or sorted(own) == sorted(r[0] for r in rows)
    for name, shape, dtype in rows:
        assert tuple(own[name].shape) == shape and str(own[name].dtype) == f"torch.{dtype}", name
    assert len(official.head.det_head.layers) == 49
    assert 88e6 < sum(p.numel() for p in official.parameters()) < 92e6


def test_strict_load_of_a_random_mmcv_checkpoint(official, tmp_path):
    sd = _random_state(_spec())
    path = tmp_path / "guide_gs32.pth"
    meta = {"mmcv_version": "1.7.0", "CLASSES": ("car",), "epoch": 100, "hist": np.arange(3)}
    torch.save({"meta": meta, "state_dict": {f"module.{k}": v for k, v in sd.items()}}, path)
    got = ckpt.load_weights(official, path)
    assert got["epoch"] == 100
    own = official.state_dict()
    for k in ("img_backbone.conv1.weight", "head.det_head.layers.7.layer.weight",
              "head.det_head.instance_bank.anchor", "img_backbone.bn1.num_batches_tracked"):
        assert torch.equal(own[k], sd[k])


def test_torchvision_resnet_names_load_into_the_backbone():
    rows = [(n[len("img_backbone."):], s, d) for n, s, d in _spec() if n.startswith("img_backbone.")]
    sd = _random_state(rows)
    sd["fc.weight"], sd["fc.bias"] = torch.zeros(1000, 2048), torch.zeros(1000)
    net = ResNet(50)
    ckpt.load_resnet_weights(net, sd)
    assert torch.equal(net.layer3[5].conv2.weight,
                       sd["layer3.5.conv2.weight"])


def test_wrong_shapes_and_missing_keys_name_the_first_mismatches(tmp_path):
    model = build_model("tiny")
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    sd["head.det_head.fc_before.weight"] = torch.zeros(3, 3)
    del sd["img_neck.fpn_convs.0.conv.bias"]
    sd["extra.weight"] = torch.zeros(1)
    path = tmp_path / "bad.pth"
    torch.save(sd, path)
    with pytest.raises(ValueError) as e:
        ckpt.load_weights(model, path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg
    assert "1 missing key(s): img_neck.fpn_convs.0.conv.bias" in msg
    assert "1 unexpected key(s): extra.weight" in msg
    assert "head.det_head.fc_before.weight (3, 3) vs model (256, 128)" in msg


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_a_pickle_that_would_run_code_is_refused(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"state_dict": {"a": torch.zeros(1)}, "meta": {"x": _Evil()}}, path, pickle_module=pickle)
    with pytest.raises(ValueError, match="refused"):
        ckpt.read_state_dict(path)


def test_not_a_checkpoint_and_missing_file(tmp_path):
    p = tmp_path / "x.pth"
    p.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="x.pth"):
        ckpt.read_state_dict(p)
    with pytest.raises(FileNotFoundError):
        ckpt.read_state_dict(tmp_path / "none.pth")


def test_safetensors_round_trip_embeds_config_and_classes(tmp_path):
    model = build_model("tiny")
    path = tmp_path / "m.safetensors"
    ckpt.save_checkpoint(model, path, {"step": 7})
    sd, meta = ckpt.read_state_dict(path)
    assert meta["format"] == ckpt.FORMAT and meta["step"] == "7" and "traffic_cone" in meta["class_names"]
    cfg = ckpt.config_of_checkpoint(path)
    assert cfg == model.cfg
    other = build_model(cfg)
    ckpt.load_weights(other, path)
    assert all(torch.equal(a, b) for a, b in zip(other.state_dict().values(), model.state_dict().values()))
