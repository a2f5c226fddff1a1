"""The training loop: resume gives the same numbers, NaN stops cleanly, DDP = one process."""

from __future__ import annotations

import csv
import os
import socket

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from guide_bench.core.protocol import load_protocol  # noqa: E402
from guide_bench.model import train as T  # noqa: E402
from guide_bench.model.train_data import TrainCache, clips, kmeans_anchors  # noqa: E402
from tests.train_helpers import FakeConfig, FakeGUIDE, make_cache  # noqa: E402

P = load_protocol()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return make_cache(tmp_path_factory.mktemp("train"))


def opts(cache, out, **kw):
    base = dict(cache=str(cache.path), out=str(out), config="fake", steps=4, warmup=2, ckpt_every=2,
                lr=1e-3, progress=False, threads=1, seed=3)
    base.update(kw)
    return T.TrainOptions(**base)


def rows(run):
    with open(run / "train_log.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_cache_roundtrip(cache):
    c = TrainCache(cache.path)
    assert len(c) == 6 and c.images.shape == (6, 6, 16, 32, 3)
    fr = c.frame(0)
    assert fr["gt"].targets.shape[1] == 10 and (fr["depth"] >= 0).all() and (fr["depth"] > 0).any()
    assert clips(c.scene, c.meta["timestamp"], 2) == [[0, 1], [2], [3, 4], [5]]


def test_kmeans_anchors_are_centres():
    x = np.concatenate([np.zeros((20, 3)), np.full((20, 3), 10.0)])
    a = kmeans_anchors(x, 2, seed=0)
    assert sorted(a[:, 0].tolist()) == [0.0, 10.0]
    assert (a[:, 7] == 1).all() and (a[:, 3:7] == 0).all()


def test_resume_continues_to_the_same_numbers(cache, tmp_path):
    full = tmp_path / "full"
    T.train(opts(cache, full), P, model_factory=FakeGUIDE, config=FakeConfig())
    part = tmp_path / "part"
    T.train(opts(cache, part, steps=4), P, model_factory=FakeGUIDE, config=FakeConfig(),
            on_step=_stop_after(2))  # killed after the checkpoint at step 2
    assert len(rows(part)) == 2
    T.train(opts(cache, part, extra={"resume": True}), P, model_factory=FakeGUIDE, config=FakeConfig())
    a, b = rows(full), rows(part)
    assert [r["step"] for r in b] == ["1", "2", "3", "4"]
    for ra, rb in zip(a, b):
        for k in ra:
            if k not in ("steps_per_s",):
                assert ra[k] == rb[k], (k, ra, rb)
    assert (part / "loss_curve.png").exists()
    assert (part / "checkpoints" / "step_000004" / "model.safetensors").exists()


class _Stop(Exception):
    pass


def _stop_after(n):
    return lambda step, terms: _raise_if(step, n)


def _raise_if(step, n):
    if step == n:
        raise _Stop()


@pytest.fixture(autouse=True)
def _swallow_stop(monkeypatch):
    real = T.train

    def wrapped(*a, **kw):
        try:
            return real(*a, **kw)
        except _Stop:
            return None

    monkeypatch.setattr(T, "train", wrapped)


def test_nan_loss_stops_naming_step_and_term_and_keeps_last_checkpoint(cache, tmp_path):
    run = tmp_path / "nan"
    with pytest.raises(T.TrainingDiverged, match=r"step 3: loss term cls_0 is nan.*step 2"):
        T.train(opts(cache, run, steps=6), P, model_factory=lambda c: FakeGUIDE(c, nan_at_call=3),
                config=FakeConfig())
    assert T.latest_checkpoint(run).name == "step_000002"
    assert len(rows(run)) == 2


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, cache_path, out):
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    o = T.TrainOptions(cache=cache_path, out=out, config="fake", steps=3, warmup=1, ckpt_every=3, lr=1e-3,
                       progress=False, threads=1, seed=3, accum=1, batch_size=1)
    T.train(o, P, model_factory=FakeGUIDE, config=FakeConfig())
    torch.distributed.destroy_process_group()


def test_two_ddp_processes_give_the_one_process_loss_curve(cache, tmp_path):
    one = tmp_path / "one"
    T.train(opts(cache, one, steps=3, warmup=1, ckpt_every=3, accum=2), P, model_factory=FakeGUIDE,
            config=FakeConfig())
    two = tmp_path / "two"
    torch.multiprocessing.spawn(_ddp_worker, args=(2, _free_port(), str(cache.path), str(two)), nprocs=2)
    a, b = rows(one), rows(two)
    assert len(a) == len(b) == 3
    for ra, rb in zip(a, b):
        for k in ra:
            if k not in ("steps_per_s",):
                assert float(ra[k]) == pytest.approx(float(rb[k]), rel=1e-4, abs=1e-6), k
    from safetensors.torch import load_file
    wa = load_file(str(one / "checkpoints" / "step_000003" / "model.safetensors"))
    wb = load_file(str(two / "checkpoints" / "step_000003" / "model.safetensors"))
    # parameters equal; BN running statistics are rank 0's own (DDP broadcasts its buffers)
    for k in wa:
        if "running_" not in k and "num_batches" not in k:
            assert torch.allclose(wa[k], wb[k], atol=1e-5), k


def small_guide_config():
    from guide_bench.model.config import load_config

    d = load_config("tiny").to_dict()
    d.update(name="tiny-test", image_size=[128, 64], num_queries=16, num_cached=8, num_gaussians=4)
    return load_config(d)


def test_real_guide_trains_two_steps_and_predict_reads_the_checkpoint(tmp_path):
    from guide_bench.model import checkpoint as ckpt
    from guide_bench.model.guide import GUIDE

    cache = make_cache(tmp_path / "c", 1, 2, w=128, h=64)
    cfg = small_guide_config()
    run = tmp_path / "run"
    T.train(opts(cache, run, steps=2, warmup=1, ckpt_every=2, config="tiny-test"), P, config=cfg)
    r = rows(run)
    assert len(r) == 2 and all(np.isfinite(float(x["total"])) for x in r)
    assert {"cls_0", "box_0", "cls_1", "cls_2", "vox", "depth"} <= set(r[0])
    path = run / "checkpoints" / "step_000002" / "model.safetensors"
    got = ckpt.config_of_checkpoint(path)
    assert got is not None and got.num_queries == 16
    ckpt.load_weights(GUIDE(got), path)  # strict
    assert ckpt.temporal_of_checkpoint(path) is False  # single-frame clips: predict runs it without the bank


def test_evaluate_run_reads_the_tracked_numbers_from_a_summary():
    from guide_bench.model.evaluate_run import metrics_row

    summary = {"n_samples": 160,
               "occupancy": {"mAP_occ": {"10": 0.25, "8": 0.3}, "AP": {"car": {"0.1": 0.5, "0.2": 0.4}}},
               "bootstrap": {"ci95": {"occupancy.mAP_occ.10": [0.2, 0.31]}},
               "detection": {"mAP": 0.18, "NDS": 0.22}}
    row = metrics_row(summary)
    assert row == {"mAP_occ10": 0.25, "mAP_occ10_lo": 0.2, "mAP_occ10_hi": 0.31, "car_AP_occ_0.1": 0.5,
                   "det_mAP": 0.18, "det_NDS": 0.22}
    assert metrics_row({"occupancy": {}})["det_mAP"] is None
