"""``--scheduler``: build-gt and score on a Dask LocalCluster of 2 worker processes give the
serial run's bytes, survive a worker killed mid-scene, resume after an interrupted run, and
fail on a bad scene with the serial run's message. Skipped without the cluster extra."""

import dataclasses
import json
import logging
import os
import pickle
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from guide_bench.cli import main
from guide_bench.core.cluster import Shard, parse_scheduler, scene_shards
from guide_bench.core.protocol import load_protocol
from tests.build_gt_helpers import tree_bytes
from tests.metrics_helpers import random_case

P = load_protocol()


class Interrupt(Exception):
    pass


# ----------------------------------------------------------------------------- without dask


def test_parse_scheduler():
    assert parse_scheduler("local:2") == ("local", 2)
    assert parse_scheduler("tcp://10.0.0.5:8786") == ("remote", "tcp://10.0.0.5:8786")
    assert parse_scheduler("/shared/run/scheduler.json") == ("file", "/shared/run/scheduler.json")
    for bad in ("local:0", "local:x", "10.0.0.5:8786", "", "http://host:8786"):
        with pytest.raises(ValueError, match="--scheduler"):
            parse_scheduler(bad)


def test_bad_scheduler_is_one_line_before_any_work(tmp_path, capsys):
    rc = main(["build-gt", "--infos", str(tmp_path / "none.pkl"), "--occ3d", str(tmp_path),
               "--out", str(tmp_path / "out"), "--scheduler", "host:8786"])
    assert rc == 1 and "--scheduler 'host:8786': expected tcp://HOST:PORT" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_dask_is_imported_only_with_scheduler():
    code = ("import sys, guide_bench.cli, gt_builder.runner, guide_bench.commands.score\n"
            "import guide_bench.core.cluster, guide_bench.evaluation.cluster\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=os.getcwd()))
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr)


def test_the_kill_of_a_worker_slow_to_exit_at_shutdown_is_not_warned(caplog):
    from guide_bench.core.cluster import quiet_distributed

    nanny = logging.getLogger("distributed.nanny")
    with caplog.at_level(logging.WARNING, logger="distributed"), quiet_distributed():
        nanny.warning("Worker process still alive after %.1f seconds, killing", 4.0)
        nanny.warning("Worker exceeded 95% memory budget. Restarting")
    assert [r.getMessage() for r in caplog.records] == ["Worker exceeded 95% memory budget. Restarting"]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="distributed"):  # the filter is gone afterwards
        nanny.warning("Worker process still alive after 4.0 seconds, killing")
    assert len(caplog.records) == 1


def test_scene_shards_keep_serial_order_within_and_first_appearance_across():
    items = [("a", 1), ("b", 2), ("a", 3), ("c", 4), ("b", 5)]
    assert scene_shards(items, lambda x: x[0]) == [
        Shard("a", [("a", 1), ("a", 3)]), Shard("b", [("b", 2), ("b", 5)]), Shard("c", [("c", 4)])]


def test_scene_runs_cut_the_positions_where_the_scene_changes():
    from guide_bench.evaluation.cluster import scene_runs

    assert scene_runs(["a", "a", "b", "a", "a"]) == [Shard("a", [0, 1]), Shard("b", [2]), Shard("a", [3, 4])]
    assert scene_runs([]) == []


def test_a_worker_refuses_a_prediction_file_that_is_not_the_clients(tiny, preds, serial_gt):
    """walk_positions (what a worker runs) checks the files it opened against the client's sha256."""
    from guide_bench.evaluation import EvalOptions
    from guide_bench.evaluation.cluster import walk_positions

    o = EvalOptions(preds=preds, protocol=P, gt=serial_gt, occ3d=tiny / "gts", progress=False)
    with pytest.raises(ValueError, match=r"preds\.pkl: the prediction file this worker reads differs"):
        walk_positions([0], o, {"predictions": "0" * 64}, ("semantic",))
    (acc,) = walk_positions([0, 1], o, {}, ("semantic",))
    assert acc.result().n_samples == 2


def test_scene_shards_merged_in_any_order_equal_one_accumulate():
    """What score --scheduler does with the per-scene results, on interleaved scenes."""
    from metrics import accumulate
    from metrics.occupancy import OccupancyAccumulator
    from metrics.sample import EvalSample
    from tests.metrics_helpers import to_sample_predictions

    protocol = P
    store, raw = random_case(5, n_samples=10)
    store = dataclasses.replace(store, scene_name=np.array([f"scene-{k % 3}" for k in range(10)]))
    preds = to_sample_predictions(raw)
    whole = accumulate(store, preds, protocol)
    shards = scene_shards(range(10), lambda s: store.scene_name[s])
    client = OccupancyAccumulator(store, protocol)
    for sh in shards[::-1]:  # each shard on its own "worker", records sent back in any order
        worker = OccupancyAccumulator(store, protocol)
        for s in sh.items:
            token = str(store.sample_token[s])
            worker.update(EvalSample(s, token, str(store.scene_name[s]), preds.get(token)))
        client.add_shard(worker.shard())
    merged = client.in_position_order().result()
    assert len(whole.pred_sample) > 0
    for f in dataclasses.fields(whole):
        a, b = getattr(whole, f.name), getattr(merged, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), f.name
        else:
            assert a == b, f.name


# ----------------------------------------------------------------------------- on a LocalCluster


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as c:
        yield c


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    synth = pytest.importorskip("guide_bench.synth")
    root = tmp_path_factory.mktemp("tiny")
    synth.generate(root, P, "tiny", seed=0)
    return root


@pytest.fixture(scope="module")
def samples(tiny):
    from gt_builder.loaders import load_infos

    return load_infos(tiny / "nuscenes_infos_val.pkl", tiny / "gts", P)[0]


def build(samples, out, **kw):
    from gt_builder.runner import run_build

    return run_build(samples, out, split="val", source="infos", protocol=P, progress=False, **kw)


@pytest.fixture(scope="module")
def serial_gt(samples, tmp_path_factory):
    out = tmp_path_factory.mktemp("serial_gt")
    summary = build(samples, out, workers=1)
    assert summary.ok and summary.built == 12
    return out


@pytest.fixture(scope="module")
def preds(serial_gt, tmp_path_factory):
    from guide_bench.baseline import write_baseline
    from guide_bench.formats.gt_store import read_gt_store

    path = tmp_path_factory.mktemp("preds") / "preds.pkl"
    write_baseline(read_gt_store(serial_gt), path, P, seed=0)
    return path


def test_build_gt_on_cluster_equals_serial(cluster, samples, serial_gt, tmp_path):
    assert len({s.scene_name for s in samples}) == 2
    summary = build(samples, tmp_path / "gt", scheduler=cluster.scheduler_address)
    assert (summary.built, summary.skipped, summary.failed) == (12, 0, [])
    assert tree_bytes(tmp_path / "gt") == tree_bytes(serial_gt)


def _score(preds, gt, out, *extra):
    rc = main(["score", str(preds), "--gt", str(gt), "--out", str(out), "--no-progress",
               "--bootstrap", "5", *extra])
    summary = json.loads((out / "metrics_summary.json").read_text())
    summary.pop("eval_time_s")
    return rc, summary, (out / "metrics_details.json").read_bytes()


def test_score_on_cluster_equals_serial(cluster, preds, serial_gt, tmp_path):
    serial = _score(preds, serial_gt, tmp_path / "serial")
    dist = _score(preds, serial_gt, tmp_path / "dist", "--scheduler", cluster.scheduler_address)
    assert serial[0] == dist[0] == 0
    assert serial[1]["occupancy"]["mAP_occ"]["10"] > 0
    assert serial[1:] == dist[1:]


def test_score_gaussians_at_finer_voxel_size_on_cluster_equals_serial(cluster, tmp_path):
    """score --splat --voxel-size 0.2: the workers split the GT and splat on the fine grid."""
    from guide_bench.formats.gt_store import write_gt_store
    from tests.metrics_helpers import V, block, make_store
    from tests.test_splat_score import per_voxel_gaussians, write_preds

    cars = [block(100 + 6 * k, 104 + 6 * k, 100, 102, 2, 4) for k in range(3)]
    store = make_store([{"gts": [(0, c)], "cam": np.ones(V, bool), "scene": f"scene-{k % 2}"}
                        for k, c in enumerate(cars)])
    write_gt_store(tmp_path / "gt_store_t.npz", store)
    shapes = [block(150, 154, 100, 102, 2, 4), cars[1][:12], cars[2][:8]]  # a FP, IoU 0.75, IoU 0.5
    results = {f"tok{k:04d}": {"labels": [0], "scores": [0.9 - 0.1 * k], "gaussians": per_voxel_gaussians(v)}
               for k, v in enumerate(shapes)}
    preds = write_preds(tmp_path / "g.pkl", results)
    for vs in ("0.4", "0.2"):
        args = ("--splat", "exact", "--voxel-size", vs)
        serial = _score(preds, tmp_path, tmp_path / f"s{vs}", *args)
        dist = _score(preds, tmp_path, tmp_path / f"d{vs}", *args, "--scheduler", cluster.scheduler_address)
        assert serial[0] == dist[0] == 0 and serial[1:] == dist[1:]
        assert 0 < serial[1]["occupancy"]["AP"]["car"]["0.3"] < 1  # the FP ranks first


def _score_families(preds, out, *args):
    rc = main(["score", str(preds), "--out", str(out), "--no-progress", *args])
    summary = json.loads((out / "metrics_summary.json").read_text())
    summary.pop("eval_time_s")
    return rc, summary, (out / "metrics_details.json").read_bytes()


def test_occ3d_and_ray_families_on_cluster_equal_serial(cluster, tiny, preds, serial_gt, tmp_path):
    """Instance metrics, the Occ3D semantic metrics and RayIoU in one walk: each worker opens the
    inputs from their paths; the merged numbers and files are the serial run's."""
    args = ("--gt", str(serial_gt), "--occ3d", str(tiny / "gts"), "--ray", "--ray-origins",
            str(tiny / "nuscenes_infos_val.pkl"), "--bootstrap", "5")
    serial = _score_families(preds, tmp_path / "serial", *args)
    dist = _score_families(preds, tmp_path / "dist", *args, "--scheduler", cluster.scheduler_address)
    assert serial[0] == dist[0] == 0
    s = serial[1]
    assert s["occupancy"]["mAP_occ"]["10"] > 0
    assert 0 < s["semantic"]["mIoU"] < 1 and 0 < s["ray"]["RayIoU"] < 1
    assert serial[1:] == dist[1:]


def test_semantic_grids_on_cluster_equal_serial(cluster, tiny, serial_gt, tmp_path):
    """A directory of semantic grids with only --occ3d (no GT store) on the cluster."""
    from guide_bench.baseline_semantic import write_semantic_baseline
    from guide_bench.formats.gt_store import read_gt_store

    write_semantic_baseline(read_gt_store(serial_gt), tiny / "gts", tmp_path / "sem", seed=0, protocol=P)
    args = ("--occ3d", str(tiny / "gts"), "--mask", "both")
    serial = _score_families(tmp_path / "sem", tmp_path / "serial", *args)
    dist = _score_families(tmp_path / "sem", tmp_path / "dist", *args, "--scheduler",
                           cluster.scheduler_address)
    assert serial[0] == dist[0] == 0 and 0 < serial[1]["semantic"]["mIoU"] < 1
    assert serial[1:] == dist[1:]


def test_predict_on_cluster_equals_serial(cluster, tiny, tmp_path):
    """predict --scheduler: the scenes' parts written by the workers merge into the serial file.
    2 frames of each scene (the tiny model costs seconds per frame on a loaded CPU)."""
    pytest.importorskip("torch")
    from guide_bench.core.safe_pickle import safe_load
    from tests.model_helpers import write_camera_images

    write_camera_images(tiny)
    data = safe_load(tiny / "nuscenes_infos_val.pkl")
    infos = sorted(data["infos"], key=lambda i: i["timestamp"])
    keep = [i for k, i in enumerate(infos) if k % 6 in (0, 1)]
    assert len({i["scene_token"] for i in keep}) == 2
    with open(tmp_path / "infos.pkl", "wb") as f:
        pickle.dump(dict(data, infos=keep), f)
    outs = []
    for name, extra in (("serial", []), ("dist", ["--scheduler", cluster.scheduler_address])):
        out = tmp_path / f"{name}.pkl"
        assert main(["predict", "--random-weights", "--config", "tiny", "--infos",
                     str(tmp_path / "infos.pkl"), "--data-root", str(tiny), "--out", str(out),
                     "--threads", "1", "--no-progress", *extra]) == 0
        outs.append(out.read_bytes())
        assert not (tmp_path / f"{name}.pkl.parts").exists()
    assert outs[0] == outs[1]
    assert len(safe_load(tmp_path / "dist.pkl")["results"]) == 4


def test_bad_scene_fails_like_serial(cluster, preds, serial_gt, tmp_path, capsys):
    from guide_bench.core.safe_pickle import safe_load
    from guide_bench.formats.gt_store import read_gt_store

    data = safe_load(preds)
    store = read_gt_store(serial_gt)
    bad = str(store.sample_token[8])  # the second scene
    data["results"][bad]["labels"] = np.full_like(data["results"][bad]["labels"], 99)
    with open(tmp_path / "bad.pkl", "wb") as f:
        pickle.dump(data, f)
    errors = []
    for extra in ([], ["--scheduler", cluster.scheduler_address]):
        rc = main(["score", str(tmp_path / "bad.pkl"), "--gt", str(serial_gt), "--out", str(tmp_path / "o"),
                   "--no-progress", *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 1
        errors.append(err[-1])
    assert errors[0] == errors[1]
    assert f"sample {bad}: field labels has 99" in errors[0]


def test_bad_sample_fails_build_like_serial(cluster, samples, tmp_path):
    some = [s for s in samples if s.timestamp in sorted(x.timestamp for x in samples)[4:8]]
    some[-1] = dataclasses.replace(some[-1], labels_path=str(tmp_path / "missing" / "labels.npz"))
    serial = build(some, tmp_path / "a", workers=1)
    dist = build(some, tmp_path / "b", scheduler=cluster.scheduler_address)
    assert len({s.scene_name for s in some}) == 2
    assert not serial.ok and len(serial.failed) == 1 and serial.format() == dist.format()
    assert tree_bytes(tmp_path / "a") == tree_bytes(tmp_path / "b")


def test_rerun_after_interrupt_resumes(cluster, samples, serial_gt, tmp_path):
    def stop_after_first(k):
        raise Interrupt

    with pytest.raises(Interrupt):
        build(samples, tmp_path / "gt", scheduler=cluster.scheduler_address, after_sample=stop_after_first)
    assert not (tmp_path / "gt" / "gt_store_val.npz").exists()
    again = build(samples, tmp_path / "gt", scheduler=cluster.scheduler_address)
    assert again.ok and again.built + again.skipped == 12 and again.skipped >= 1
    time.sleep(0.5)  # a cancelled task may still be finishing an (identical, atomic) write
    assert tree_bytes(tmp_path / "gt") == tree_bytes(serial_gt)


# Runs on the workers (installed with client.run): the first worker to reach sample STALL_TOKEN
# writes its pid to the marker and sleeps there, mid-scene, until the test kills it.
def _stall_on(token, marker):
    import gt_builder.runner as runner

    real = runner.process_sample

    def stalling(sample, *args):
        if sample.token == token:
            try:
                fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return real(sample, *args)  # the re-run of the scene: no stall
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
            time.sleep(300)
        return real(sample, *args)

    runner.process_sample = stalling


def _kill_when_stalled(marker, killed: list, timeout=300):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if os.path.exists(marker) and os.path.getsize(marker):
            pid = int(open(marker).read())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.05)


def test_worker_killed_mid_scene_loses_and_duplicates_nothing(cluster, samples, serial_gt, tmp_path):
    """Last in the module: it kills one of the cluster's workers (the nanny starts a new one)."""
    from distributed import Client

    ordered = sorted(samples, key=lambda s: (s.timestamp, s.token))
    token = ordered[9].token  # the 4th sample of the second scene: 3 of its files already written
    marker = str(tmp_path / "stalled.pid")
    with Client(cluster) as client:
        client.run(_stall_on, token, marker)
    killed: list = []
    killer = threading.Thread(target=_kill_when_stalled, args=(marker, killed), daemon=True)
    killer.start()
    summary = build(samples, tmp_path / "gt", scheduler=cluster.scheduler_address)
    killer.join(timeout=5)
    assert killed, "no worker stalled: the kill never happened"
    # the first scene built; of the second, the 3 files the killed worker wrote are kept on its re-run
    assert summary.ok and (summary.built, summary.skipped) == (9, 3)
    assert tree_bytes(tmp_path / "gt") == tree_bytes(serial_gt)  # no .tmp litter, same bytes
    with Client(cluster) as client:
        assert killed[0] not in client.run(os.getpid).values()
