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


def test_a_text_file_or_truncated_zip_says_what_it_is(tmp_path):
    text = tmp_path / "x.pth"
    text.write_text("12345678")
    with pytest.raises(ValueError) as e:
        ckpt.read_state_dict(text)
    assert str(e.value) == (f"{text}: not a torch checkpoint (neither a torch zip archive nor a pickle; "
                            "8 bytes starting b'12345678')")
    good = tmp_path / "good.pth"
    torch.save({"a": torch.zeros(3)}, good)
    cut = tmp_path / "cut.pth"
    cut.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ValueError) as e:
        ckpt.read_state_dict(cut)
    assert str(e.value).startswith(f"{cut}: truncated or corrupt torch checkpoint")
    assert "weights_only" not in str(e.value)


def test_refusal_names_the_global_and_never_relays_the_unsafe_advice(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"state_dict": {"a": torch.zeros(1)}, "meta": {"x": _Evil()}}, path, pickle_module=pickle)
    with pytest.raises(ValueError) as e:
        ckpt.read_state_dict(path)
    msg = str(e.value)
    assert "posix.system" in msg and "weights_only" not in msg and "\n" not in msg


def test_header_is_read_without_the_tensors(tmp_path, monkeypatch):
    import safetensors.torch

    model = build_model("tiny")
    path = tmp_path / "m.safetensors"
    ckpt.save_checkpoint(model, path, {"training": '{"clip_len": 3}'})
    monkeypatch.setattr(safetensors.torch, "load", lambda *a: pytest.fail("loaded the tensors"))
    monkeypatch.setattr(safetensors.torch, "load_file", lambda *a: pytest.fail("loaded the tensors"))
    meta, entries = ckpt.read_header(path)
    assert meta["format"] == ckpt.FORMAT and set(entries) == set(model.state_dict())
    assert ckpt.config_of_checkpoint(path) == model.cfg and ckpt.temporal_of_checkpoint(path) is True
    # the header of a file cut inside its tensor data already says it is truncated
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(path.read_bytes()[:-4])
    with pytest.raises(ValueError, match=r"cut.safetensors: truncated safetensors file \(\d+ bytes, its"):
        ckpt.read_header(cut)


def test_written_safetensors_read_back_by_the_library_exactly(tmp_path):
    from safetensors import safe_open

    g = torch.Generator().manual_seed(0)
    tensors = {"b.f16": torch.randn(3, 2, generator=g).half(), "a.f32": torch.randn(5, generator=g),
               "c.i64": torch.arange(4), "d.bool": torch.tensor([True, False, True]),
               "e.u8": torch.arange(3).byte(),
               "f.bf16": torch.randn(2, generator=g).bfloat16()}
    path = tmp_path / "t.safetensors"
    ckpt.write_safetensors(path, tensors, {"z": "1", "a": "2"})
    with safe_open(str(path), framework="pt") as f:
        assert f.metadata() == {"z": "1", "a": "2"}
        for k, v in tensors.items():
            got = f.get_tensor(k)
            assert got.dtype == v.dtype and torch.equal(got, v), k
    assert ckpt.read_header(path)[0] == {"a": "2", "z": "1"}


def test_ship_writes_float16_with_the_config_and_the_same_bytes_twice(tmp_path):
    from guide_bench.cli import run

    model = build_model("tiny")
    src = tmp_path / "model.safetensors"
    ckpt.save_checkpoint(model, src, {"training": '{"step": 3}'})
    outs = [tmp_path / "a.safetensors", tmp_path / "b.safetensors"]
    for out in outs:
        assert run(["ship", str(src), str(out), "--note", '{"temporal": false}']) == 0
    assert outs[0].read_bytes() == outs[1].read_bytes()
    sd, meta = ckpt.read_state_dict(outs[0])
    assert meta["dtype"] == "float16" and meta["temporal"] == "false"
    assert meta["source"] == "model.safetensors"
    assert all(v.dtype == torch.float16 for v in sd.values() if v.is_floating_point())
    assert ckpt.config_of_checkpoint(outs[0]) == model.cfg
    other = build_model("tiny")
    ckpt.load_weights(other, outs[0])                                   # float16 -> the float32 model
    for (k, a), b in zip(other.state_dict().items(), model.state_dict().values()):
        assert torch.equal(a, b.half().to(b.dtype)) if b.is_floating_point() else torch.equal(a, b), k
    assert run(["ship", str(src), str(outs[0]), "--note", "{oops"]) == 1


def test_evaluate_run_is_a_subcommand(tmp_path, capsys):
    from guide_bench.cli import COMMANDS, run

    assert {"ship", "evaluate-run"} <= set(COMMANDS)
    assert run(["evaluate-run", str(tmp_path), "--nusc", str(tmp_path), "--gt", str(tmp_path)]) == 1
    assert "no checkpoints/ directory" in capsys.readouterr().err


def test_one_to_batch_for_predict_and_training_frames():
    from guide_bench.model.data import IMAGENET_MEAN, IMAGENET_STD, to_batch

    rng = np.random.default_rng(0)
    t = np.eye(4)
    t[:3, 3] = [10.0, -5.0, 1.0]
    frame = {"img": rng.integers(0, 256, (6, 4, 8, 3), dtype=np.uint8),
             "projection_mat": np.eye(4)[None].repeat(6, 0),
             "image_wh": np.tile([8.0, 4.0], (6, 1)), "T_global": t, "timestamp": 1.5, "scene_token": "s",
             "sample_token": "k"}
    train_batch = to_batch([frame], scene_suffix="#0.1")
    predict_batch = to_batch([{**frame, "T_global_inv": np.linalg.inv(t)}])
    want = (frame["img"].astype(np.float32) - IMAGENET_MEAN) / IMAGENET_STD      # [6, H, W, 3]
    assert np.array_equal(train_batch["img"][0].permute(0, 2, 3, 1).numpy(), want)
    assert torch.equal(train_batch["img"], predict_batch["img"])
    assert torch.allclose(train_batch["T_global_inv"][0, :3, 3], torch.tensor([-10.0, 5.0, -1.0]))
    assert train_batch["scene"] == ["s#0.1"] and predict_batch["scene"] == ["s"]


def _st(header: bytes, n: int | None = None) -> bytes:
    """A safetensors-like file: little-endian header length (``n`` or the true one), header."""
    return (len(header) if n is None else n).to_bytes(8, "little") + header


@pytest.mark.parametrize("blob, message", [
    (b"abc", "not a safetensors file (3 bytes; truncated?)"),
    (_st(b"{}", 10**9), "truncated safetensors file (the header says 1000000000 bytes, the file has 2 after "
                        "the length)"),
    (_st(b"[]"), "not a safetensors file (its header is not a JSON object)"),
    (_st(b"{x"), "not a safetensors file (its header is not JSON)"),
    (_st(b'{"a": {"x": 1}}'), "not a safetensors file (a tensor entry without data_offsets)"),
    (_st(b'{"a": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}}'),
     "truncated safetensors file (70 bytes, its tensors need 86)"),   # 8 + 62 + 16
])
def test_hand_built_bad_safetensors_headers(tmp_path, blob, message):
    path = tmp_path / "m.safetensors"
    path.write_bytes(blob)
    for read in (ckpt.read_header, ckpt.read_state_dict, ckpt.config_of_checkpoint):
        with pytest.raises(ValueError) as e:
            read(path)
        assert str(e.value) == f"{path}: {message}"
