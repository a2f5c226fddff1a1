"""Instance bank: ego-motion projection, resets, track ids (docs/model.md, "Semantics kept from
the release")."""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from guide_bench.model import state as S  # noqa: E402
from guide_bench.model.config import load_config  # noqa: E402
from guide_bench.model.instance_bank import InstanceBank  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))

CFG = dataclasses.replace(load_config("tiny"), num_queries=4, num_cached=2, embed_dims=128)


def _pose(yaw, x, y):
    c, s = math.cos(yaw), math.sin(yaw)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = [x, y]
    return t


def _metas(T, ts, scene="s"):
    return {"T_global": torch.tensor(T[None]), "T_global_inv": torch.tensor(np.linalg.inv(T)[None]),
            "timestamp": torch.tensor([ts], dtype=torch.float64), "scene": [scene]}


def _cache_one(bank, anchor_rows, T, ts, scene="s"):
    anchor = torch.zeros(1, 4, 11)
    anchor[0, :len(anchor_rows)] = torch.tensor(anchor_rows, dtype=torch.float32)
    cls = torch.full((1, 4, 10), -5.0)
    cls[0, 0, 0], cls[0, 1, 3] = 3.0, 2.0                          # slots 0, 1 are the top 2
    bank.cache(torch.zeros(1, 4, 128), anchor, cls, _metas(T, ts, scene))
    return cls


def test_static_world_point_stays_put_under_ego_motion():
    bank = InstanceBank(CFG)
    T1, T2 = _pose(0.3, 100.0, 50.0), _pose(0.9, 104.0, 53.0)
    world = np.array([110.0, 55.0, 1.0, 1.0])
    p1 = np.linalg.inv(T1) @ world
    yaw_w = 0.7                                                     # heading in the world frame
    yaw1 = yaw_w - 0.3
    row = [*p1[:3], 0.5, 0.2, 0.1, math.sin(yaw1), math.cos(yaw1), 0, 0, 0]
    _cache_one(bank, [row, row], T1, 10.0)
    *_, temp_feat, temp_anchor, dt = bank.get(1, _metas(T2, 10.5))
    p2 = np.linalg.inv(T2) @ world
    a = temp_anchor[0, 0]
    assert np.allclose(a[:3].numpy(), p2[:3], atol=1e-4)
    assert math.atan2(a[S.SIN], a[S.COS]) == pytest.approx(yaw_w - 0.9, abs=1e-5)
    assert a[S.SIZE].tolist() == pytest.approx([0.5, 0.2, 0.1])
    assert dt.item() == pytest.approx(0.5)


def test_moving_object_is_advanced_by_v_dt_then_transformed():
    bank = InstanceBank(CFG)
    T = _pose(0.0, 0.0, 0.0)
    row = [1.0, 2.0, 0.0, 0, 0, 0, 0, 1, 4.0, -2.0, 0.0]
    _cache_one(bank, [row, row], T, 0.0)
    *_, temp_anchor, dt = bank.get(1, _metas(T, 0.25))
    assert temp_anchor[0, 0, :3].tolist() == pytest.approx([2.0, 1.5, 0.0])
    assert temp_anchor[0, 0, S.VEL].tolist() == pytest.approx([4.0, -2.0, 0.0])
    assert dt.item() == pytest.approx(0.25)


@pytest.mark.parametrize("ts, scene", [(12.5, "s"), (10.5, "other")])
def test_gap_over_2s_or_new_scene_resets(ts, scene):
    bank = InstanceBank(CFG)
    T = _pose(0.0, 0.0, 0.0)
    _cache_one(bank, [[0] * 11], T, 10.0)
    *_, temp_feat, temp_anchor, dt = bank.get(1, _metas(T, ts, scene))
    assert temp_feat is None and temp_anchor is None
    assert dt.item() == pytest.approx(CFG.default_time_interval)


def test_track_ids_persist_for_cached_slots_and_are_fresh_elsewhere():
    bank = InstanceBank(CFG)
    T = _pose(0.0, 0.0, 0.0)
    bank.get(1, _metas(T, 0.0))
    cls = _cache_one(bank, [[0] * 11] * 4, T, 0.0)
    ids1 = bank.track_ids(cls)
    assert ids1[0].tolist() == [0, 1, 2, 3]
    # next frame: the 2 cached instances (ids 0, 1) come first after the update
    inst, anchor, *_ = bank.get(1, _metas(T, 0.5))
    bank.update(inst, anchor, torch.zeros(1, 4, 10))
    cls2 = torch.zeros(1, 4, 10)
    cls2[0, 1, 0] = 5.0                                             # slot 1 (id 1) the most confident
    cls2[0, 3, 0] = 4.0
    bank.cache(torch.zeros(1, 4, 128), torch.zeros(1, 4, 11), cls2, _metas(T, 0.5))
    ids2 = bank.track_ids(cls2)
    assert ids2[0].tolist() == [0, 1, 4, 5]
    # ids re-ordered with the top-2 cache: slot 1 (id 1) then slot 3 (id 5)
    assert bank.instance_id[0].tolist() == [1, 5, -1, -1]


def test_update_puts_cached_instances_first_then_top_current():
    bank = InstanceBank(CFG)
    T = _pose(0.0, 0.0, 0.0)
    _cache_one(bank, [[1.0] + [0] * 10, [2.0] + [0] * 10], T, 0.0)
    inst, anchor, *_ = bank.get(1, _metas(T, 0.5))
    cur = torch.zeros(1, 4, 11)
    cur[0, :, 0] = torch.tensor([10.0, 11.0, 12.0, 13.0])
    cls = torch.zeros(1, 4, 10)
    cls[0, 2, 0], cls[0, 0, 0] = 3.0, 2.0
    _, new_anchor = bank.update(torch.zeros(1, 4, 128), cur, cls)
    assert new_anchor[0, :, 0].tolist() == [1.0, 2.0, 12.0, 10.0]


def _released_get_update(cached_anchor, cached_feat, T, gap, cur_feat, cur_anchor):
    """The released bank on one sample after a gap: mask = |dt| <= 2 (no scene test); the
    cache is still projected (centre + v dt, then T) and returned; update keeps the current
    instances where the mask is false; time_interval falls back to the default."""
    mask = abs(gap) <= CFG.max_time_interval
    a = cached_anchor.clone()
    a[..., S.POS] = a[..., S.POS] + a[..., S.VEL] * gap
    a[..., S.POS] = a[..., S.POS] @ T[:3, :3].T + T[:3, 3]
    if mask:
        n = CFG.num_queries - CFG.num_cached
        cur_feat = torch.cat([cached_feat, cur_feat[:, :n]], 1)
        cur_anchor = torch.cat([a, cur_anchor[:, :n]], 1)
    dt = gap if (gap != 0 and mask) else CFG.default_time_interval
    return cached_feat, a, dt, cur_feat, cur_anchor


@pytest.mark.parametrize("gap, scene", [(3.0, "s"), (0.5, "other")])
def test_release_quirks_keep_and_project_the_stale_cache(gap, scene):
    bank = InstanceBank(CFG)
    bank.quirks = "release"
    T = _pose(0.0, 0.0, 0.0)
    row = [1.0, 2.0, 0.0, 0, 0, 0, 0, 1, 4.0, -2.0, 0.0]
    _cache_one(bank, [row, row], T, 10.0)
    cached_feat = bank.cached_feature.clone()
    cached_anchor = bank.cached_anchor.clone()
    *_, temp_feat, temp_anchor, dt = bank.get(1, _metas(T, 10.0 + gap, scene))
    cur_feat = torch.arange(4 * 128, dtype=torch.float32).reshape(1, 4, 128)
    cur_anchor = torch.arange(44, dtype=torch.float32).reshape(1, 4, 11)
    cls = torch.zeros(1, 4, 10)
    cls[0, :, 0] = torch.tensor([4.0, 3.0, 2.0, 1.0])            # the current top 2 are slots 0, 1
    feat, anchor = bank.update(cur_feat, cur_anchor, cls)
    want = _released_get_update(cached_anchor, cached_feat, torch.eye(4), gap, cur_feat, cur_anchor)
    assert torch.equal(temp_feat, want[0]) and torch.allclose(temp_anchor, want[1])
    assert temp_anchor[0, 0, :3].tolist() == pytest.approx([1.0 + 4 * gap, 2.0 - 2 * gap, 0.0])
    assert dt.item() == pytest.approx(want[2])
    assert torch.equal(feat, want[3]) and torch.equal(anchor, want[4])
    if gap > 2:   # the stale slots lose their confidence and ids
        assert bank.confidence.abs().sum() == 0


def test_fixed_quirks_drop_the_stale_cache_and_release_quirks_attend_to_it():
    from model_helpers import tiny_batch

    from guide_bench.model.guide import GUIDE

    torch.manual_seed(0)
    model = GUIDE(dataclasses.replace(load_config("tiny"), num_queries=12, num_cached=4,
                                      num_gaussians=2, num_gs_decoders=1)).eval()
    outs = {}
    for quirks in ("fixed", "release"):
        model.set_quirks(quirks)
        model.reset_temporal()
        with torch.no_grad():
            first = model(tiny_batch(model.cfg, ts=0.0))
            outs[quirks] = model(tiny_batch(model.cfg, ts=3.0))           # a 3 s gap
        assert not set(first["track_ids"][0].tolist()) & set(outs[quirks]["track_ids"][0].tolist())
    assert outs["fixed"]["num_temporal"] == 0 and outs["release"]["num_temporal"] == 4
    a, b = outs["fixed"]["layers"][-1]["cls"], outs["release"]["layers"][-1]["cls"]
    assert torch.equal(outs["fixed"]["layers"][0]["cls"], outs["release"]["layers"][0]["cls"])
    assert not torch.allclose(a, b)       # the stale cache reaches the outputs through temp_gnn
    with pytest.raises(ValueError, match="quirks"):
        model.set_quirks("paper")
