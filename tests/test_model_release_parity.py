"""The whole head against a restatement of the released orchestration (issue 30): float64,
quirks "release", three frames of one scene: a first frame, a second 0.5 s later with ego
motion, a third after a 3 s gap (the release keeps attending to the stale cache).
benchmarks/reference/guide_head.py restates the released files; both read the same parameters
and the same image features.

Two configs. ``tiny`` (128 dims, 4 groups, 3 levels, 1 + 2 decoders, 96 / 32 queries, 8
Gaussians). ``official-width``: the ``official`` config with every width the head's wiring
depends on unchanged (embed dims 256, 8 DFG groups, 8 attention heads on 512, 4 feature levels
at strides 4..32, 1 + 5 decoders = the released 49-layer operation order, 32 Gaussians per
instance, 7 fixed + 6 / 2 learnable key points, the encoder splits 128/32/32/64 and 128/96/32,
10 classes, the released ranges, units and constants). Reduced, for time only (three frames
through both in ~20 s on one thread, the dense reference DFG being the cost): 48 queries with
32 cached (the official 900 / 600 has the same 2 / 3 ratio; the release's ``num_anchor``,
``num_temp_instances`` and the Gaussian refinement's ``n`` are config values, so this is the
released code at another config; the decoder's ``num_output`` 300 becomes 48); a 128x64 input and
a ResNet-18 layout of width 16 in place of ResNet-50 (the backbone is not part of the compared
head: both read the same feature maps, of the FPN's official 256 channels at 4 levels). What
the widths add over ``tiny``: the 4th level, 8 groups, 5 Gaussian decoders (a longer chain of
refinements, the temporal embeddings updated four more times) and 48 x 32 = 1536 Gaussian
sites in the SubM conv."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from benchmarks.reference.guide_head import ReleasedHead, released_decode  # noqa: E402
from guide_bench.model import build_model, load_config  # noqa: E402
from guide_bench.model.deformable import FeatureTables  # noqa: E402
from guide_bench.model.postprocess import decode, occupancy_mask  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from model_helpers import tiny_batch  # noqa: E402

RTOL = 1e-9
# absolute floor, relative to the largest magnitude of the compared tensor: a value near 0 (a
# logit, a sine, a velocity of ~1e-12) is the difference of terms of the tensor's own scale, so
# its rounding error is ~1e-16 of that scale, not of itself; 1e-12 of the scale keeps a 4000x
# margin over float64 rounding and is far below any wiring error
ATOL_SCALE = 1e-12
FRAMES = ((0.0, (0.0, 0.0, 0.0)), (0.5, (0.2, 4.0, 1.0)), (3.5, (0.5, 20.0, 6.0)))  # t, (yaw, x, y)


def _pose(yaw, x, y):
    t = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = [x, y]
    return t


def _batch(cfg, i):
    ts, pose = FRAMES[i]
    batch = tiny_batch(cfg, ts, seed=i, scene="s")
    T = _pose(*pose)
    batch["img"] = batch["img"].double()
    batch["projection_mat"] = batch["projection_mat"].double()
    batch["image_wh"] = batch["image_wh"].double()
    batch["T_global"] = torch.tensor(T[None])
    batch["T_global_inv"] = torch.tensor(np.linalg.inv(T)[None])
    return batch


WORST: dict[str, float] = {}  # per output family, the largest relative difference (printed with -s)


def _close(got, want, what):
    got, want = torch.as_tensor(got).double(), torch.as_tensor(want).double()
    assert got.shape == want.shape and want.numel(), what
    atol = ATOL_SCALE * float(want.abs().max())
    err = (got - want).abs()
    rel = float((err / torch.clamp(want.abs(), min=atol / RTOL)).max())
    family = what.split("[")[0]
    WORST[family] = max(WORST.get(family, 0.0), rel)
    assert bool((err <= RTOL * want.abs() + atol).all()), f"{what}: max rel {rel:.3g}"


def _equal(got, want, what):
    assert np.array_equal(np.asarray(got), np.asarray(want)), what


def _compare_layers(out, ref, f):
    assert len(out["layers"]) == len(ref["prediction"])
    for j, lay in enumerate(out["layers"]):
        tag = f"[frame {f}, layer {j}]"
        _close(lay["cls"], ref["classification"][j], "cls" + tag)
        _close(lay["box"], ref["prediction"][j], "box" + tag)
        _close(lay["quality"], ref["quality"][j], "quality" + tag)
        gs = ref["prediction_gs"][j]
        if isinstance(gs, str):          # the release's "no_gs" marker of the instance layer
            assert lay["gs_mean"] is None
            continue
        # guide_bench's means are the box centre plus the release's relative offsets
        _close(lay["gs_mean"], ref["prediction"][j][..., None, :3] + gs[..., :3], "gs_mean" + tag)
        _close(lay["gs_scale"], gs[..., 3:6], "gs_scale" + tag)
        _close(lay["gs_quat"], gs[..., 6:10], "gs_quat" + tag)


def _compare_bank(bank, rb, out, ref, f):
    tag = f"[frame {f}]"
    _close(bank.cached_feature, rb.cached_feature, "cache_feature" + tag)
    _close(bank.cached_anchor, rb.cached_anchor, "cache_anchor" + tag)
    _close(bank.confidence, rb.confidence, "cache_confidence" + tag)
    _close(bank.temp_confidence, rb.temp_confidence, "cache_confidence" + tag)
    _equal(bank.mask is None, rb.mask is None, "mask" + tag)
    if rb.mask is not None:
        _equal(bank.mask.numpy(), rb.mask.numpy(), "mask" + tag)
    _equal(out["track_ids"].numpy(), ref["instance_id"].numpy(), "track ids" + tag)
    _equal(bank.instance_id.numpy(), rb.instance_id.numpy(), "kept ids" + tag)
    assert bank.prev_id == rb.prev_id


def _compare_decoded(out, ref, f):
    got, want = decode(out, quirks="release")[0], released_decode(ref)[0]
    tag = f"[frame {f}]"
    _close(got["boxes"], want["boxes_3d"], "post_boxes" + tag)
    _close(got["scores"], want["scores_3d"], "post_scores" + tag)
    _close(got["cls_scores"], want["cls_scores"], "post_cls_scores" + tag)
    _equal(got["labels"], want["labels_3d"].numpy(), "labels" + tag)
    _equal(got["track_ids"], want["instance_ids"].numpy(), "post track ids" + tag)
    gs = want["gs"]
    _close(got["gs_means"], want["boxes_3d"][:, None, :3] + gs[..., :3], "post_gs" + tag)
    _close(got["gs_scales"], gs[..., 3:6], "post_gs" + tag)
    _close(got["gs_quats"], gs[..., 6:10], "post_gs" + tag)
    _equal(occupancy_mask(got), want["occ"].numpy(), "occupancy selection" + tag)


def _official_width() -> dict:
    """The official widths with fewer queries, a small image and a light backbone (see above)."""
    d = load_config("official").to_dict()
    d.update(name="official-width", num_queries=48, num_cached=32, image_size=(128, 64),
             backbone_depth=18, backbone_width=16)
    return d


CONFIGS = {"tiny": "tiny", "official-width": _official_width()}


def build(config):
    """The model in float64 with a fixed seed, quirks "release"."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    m = build_model(load_config(config)).double().eval()
    m.set_quirks("release")
    bank = m.head.det_head.instance_bank
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():   # non-zero query and Gaussian features, so their residuals count
        bank.instance_feature.copy_(torch.randn(bank.instance_feature.shape, generator=g, dtype=torch.double))
        bank.gs_feature.copy_(torch.randn(bank.gs_feature.shape, generator=g, dtype=torch.double) * 0.5)
        # the release's classifier bias init (prior 0.01) and wider logits: confidences spread over
        # ~(0.03, 0.93) (official-width ~(0.03, 0.74)), so the decayed cached confidence wins in
        # some slots (frames 2 / 3, of 32: tiny 24 / 18, official-width 3 / 15) and only some
        # instances pass the occupancy threshold (tiny ~40 of 96, official-width ~20 of 48)
        for layer in m.head.det_head.layers:
            if hasattr(layer, "cls_layers"):
                layer.cls_layers[-1].bias.fill_(-math.log(99))
                layer.cls_layers[-1].weight.mul_(4.0)
    return m


@pytest.mark.parametrize("config", list(CONFIGS))
def test_three_frames_agree_with_the_released_orchestration(config):
    model = build(CONFIGS[config])
    cfg = model.cfg
    ref_head = ReleasedHead(model)
    temporal = []
    WORST.clear()
    with torch.no_grad():
        for f in range(len(FRAMES)):
            batch = _batch(cfg, f)
            out = model(batch)
            tables = FeatureTables(model.extract_features(batch["img"]), 1, cfg.num_cameras, cfg.num_groups)
            ref = ref_head.forward(tables, batch)
            temporal.append(out["num_temporal"])
            _compare_layers(out, ref, f)
            _compare_bank(model.head.det_head.instance_bank, ref_head.bank, out, ref, f)
            _compare_decoded(out, ref, f)
    # frame 2 fuses the cache; frame 3 (3 s gap) still attends to it under the release's rules
    assert temporal == [0, cfg.num_cached, cfg.num_cached]
    assert ref_head.bank.mask.tolist() == [False]
    print(f"\n{config}: max relative difference " + ", ".join(f"{k} {v:.2g}" for k, v in WORST.items()))
