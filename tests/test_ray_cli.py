"""score --ray end to end on the tiny synthetic dataset: sparseocc GT from build-gt, origins from
the infos, predictions as a guide-bench file or a SparseOcc folder; report tables."""

import json

import numpy as np
import pytest

from guide_bench.cli import main
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.predictions import PredictionWriter
from guide_bench.formats.ray_origins import poses_from_infos, poses_from_tables
from metrics.ray import compute
from metrics.ray_eval import GTSource, PaintedPredictions, evaluate_rays, ray_config

P = load_protocol()
CFG = ray_config(P)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("ray")
    assert main(["synth", "--out", str(d / "data"), "--preset", "tiny"]) == 0
    assert main(["build-gt", "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--occ3d",
                 str(d / "data" / "gts"), "--out", str(d / "gt"), "--convention", "sparseocc",
                 "--workers", "1", "--no-progress"]) == 0
    store = read_gt_store(d / "gt" / "gt_store_val.npz")
    with PredictionWriter(d / "preds.pkl", P) as w:  # every visible GT instance predicted as itself
        for s in range(store.n_samples):
            sl = store.instances(s)
            keep = [i for i in range(sl.start, sl.stop) if len(store.voxels(i))]
            w.add(str(store.sample_token[s]), store.inst_label[keep], 1.0 - 0.01 * np.arange(len(keep)),
                  [store.voxels(i) for i in keep])
    return d, store


def score(d, out, *extra):
    args = ["score", str(d / "preds.pkl"), "--gt", str(d / "gt"), "--out", str(d / out), "--no-progress",
            "--ray", "--ray-origins", str(d / "data" / "nuscenes_infos_val.pkl"), *extra]
    assert main(args) == 0
    return json.loads((d / out / "metrics_summary.json").read_text())


def copy_folder(d, store, folder):
    """A SparseOcc-format folder holding the GT itself, non-thing classes one id per class."""
    things = CFG.things
    folder.mkdir()
    for s in range(store.n_samples):
        token, scene = str(store.sample_token[s]), str(store.scene_name[s])
        z = np.load(d / "gt" / scene / token / "labels.npz")
        sem, inst = z["semantics"], z["instances"].astype(np.int16)
        inst = np.where(things[sem], inst, 300 + sem).astype(np.int16)
        np.savez_compressed(folder / f"{token}.npz", pred=sem, pano_inst=inst)


def test_gt_copy_in_sparseocc_format_scores_one(tiny, capsys):
    d, store = tiny
    copy_folder(d, store, d / "copy")
    s = score(d, "copy_run", "--ray-preds", str(d / "copy"))
    ray = s["ray"]
    assert ray["RayIoU"] == 1.0 and ray["RayPQ"] == 1.0
    assert ray["n_samples"] == store.n_samples and 0 < ray["n_rays_kept"] < ray["n_rays_cast"]
    assert 1 <= ray["n_origins"] / store.n_samples <= 8
    assert "RayIoU 100.00" in capsys.readouterr().out
    assert s["inputs"]["ray"]["predictions"].endswith("copy")


def test_painted_instances_match_the_library(tiny, capsys):
    d, store = tiny
    s = score(d, "painted")
    from guide_bench.formats.predictions import read_predictions

    preds = read_predictions(d / "preds.pkl", P)
    stats = evaluate_rays(store, GTSource(d / "gt", CFG), PaintedPredictions(P, CFG, predictions=preds),
                          poses_from_infos(d / "data" / "nuscenes_infos_val.pkl"), CFG)
    want = json.loads(json.dumps(compute(stats), allow_nan=True).replace("NaN", "null"))
    got = dict(s["ray"])
    assert got.pop("predictions") == "painted instances over free space"
    assert got == want
    # no stuff is predicted: those classes score 0, the things less than 1 (hidden voxels are not painted)
    assert got["RayIoU_per_class"]["driveable_surface"]["1"] == 0.0
    assert 0 < got["RayIoU_per_class"]["car"]["4"] <= 1 and 0 < got["RayPQ"] < 1
    # the report shows the columns
    assert main(["report", str(d / "painted"), str(d / "copy_run"), "--out", str(d / "report")]) == 0
    text = (d / "report" / "report.md").read_text()
    assert "RayIoU" in text and "RayPQ@4" in text


def test_ray_numbers_reach_the_report_and_the_frame(tiny):
    import csv

    from guide_bench import results
    from tests.test_results_api import assert_every_number_reaches_the_frame

    d, _ = tiny
    s = score(d, "painted_r")
    assert assert_every_number_reaches_the_frame(d / "painted_r") > 100
    row = results.load(d / "painted_r").summary().iloc[0]
    assert (row["ray.RayIoU"], row["ray.RayPQ"]) == (s["ray"]["RayIoU"], s["ray"]["RayPQ"])
    assert main(["report", str(d / "painted_r"), "--out", str(d / "report_r")]) == 0
    ray_csv = list(csv.DictReader((d / "report_r" / "tables" / "ray.csv").open()))
    assert len(ray_csv) == 1
    for k in ("RayIoU", "RayIoU@1", "RayIoU@4", "RayPQ", "RayPQ@2"):
        assert float(ray_csv[0][f"ray.{k}"]) == s["ray"][k]
    main_csv = next(csv.DictReader((d / "report_r" / "tables" / "main.csv").open()))
    assert float(main_csv["ray.RayIoU"]) == s["ray"]["RayIoU"]
    assert float(main_csv["ray.RayPQ"]) == s["ray"]["RayPQ"]
    md = (d / "report_r" / "tables" / "main.md").read_text()
    assert f"| {100 * s['ray']['RayIoU']:.2f} | {100 * s['ray']['RayPQ']:.2f} |" in md
    # the rings: the frame, the report's table, and the rings' rays are the kept rays
    rings = s["ray"]["RayIoU_per_distance_bin"]
    assert sum(b["n_rays"] for b in rings) == s["ray"]["n_rays_kept"]
    bins = results.load(d / "painted_r").ray_bins()
    assert list(bins.n_rays) == [b["n_rays"] for b in rings]
    want = [np.nan if b["RayIoU"] is None else b["RayIoU"] for b in rings]
    np.testing.assert_array_equal(bins.RayIoU, want)
    ring_csv = next(csv.DictReader((d / "report_r" / "tables" / "ray_distance.csv").open()))
    assert float(ring_csv["ray.RayIoU_per_distance_bin.0.RayIoU"]) == rings[0]["RayIoU"]


def test_samples_on_threads_give_the_one_thread_statistics(tiny):
    d, store = tiny
    from guide_bench.formats.predictions import read_predictions

    preds = PaintedPredictions(P, CFG, predictions=read_predictions(d / "preds.pkl", P))
    poses = poses_from_infos(d / "data" / "nuscenes_infos_val.pkl")
    one, three = (evaluate_rays(store, GTSource(d / "gt", CFG), preds, poses, CFG, threads=n) for n in (1, 3))
    assert one.pq_samples == store.n_samples and one.sample_tokens == three.sample_tokens
    for k in ("gt_cnt", "pred_cnt", "tp", "ring_rays", "ring_gt_cnt", "ring_pred_cnt", "ring_tp", "pq_tp",
              "pq_iou", "pq_fp", "pq_fn"):
        assert np.array_equal(getattr(one, k), getattr(three, k)), k
    assert (one.n_rays, one.n_cast, one.n_origins) == (three.n_rays, three.n_cast, three.n_origins)


def test_origins_from_tables_equal_origins_from_infos(tiny):
    d, store = tiny
    a = poses_from_infos(d / "data" / "nuscenes_infos_val.pkl")
    b = poses_from_tables(d / "data", "v1.0-trainval")
    for token in store.sample_token[:5]:
        oa, ob = a.origins(str(token)), b.origins(str(token))
        assert oa.shape == ob.shape and len(oa) <= 8 and np.allclose(oa, ob, atol=1e-9)


def test_ray_needs_sparseocc_gt_or_ray_gt(tiny, tmp_path, capsys):
    d, _ = tiny
    assert main(["build-gt", "--infos", str(d / "data" / "nuscenes_infos_val.pkl"), "--occ3d",
                 str(d / "data" / "gts"), "--out", str(tmp_path / "guide"), "--workers", "1",
                 "--no-progress"]) == 0
    args = ["score", str(d / "preds.pkl"), "--gt", str(tmp_path / "guide"), "--out", str(tmp_path / "o"),
            "--no-progress", "--ray", "--ray-origins", str(d / "data" / "nuscenes_infos_val.pkl")]
    assert main(args) == 1
    assert "--ray needs --ray-gt DIR" in capsys.readouterr().err
    # the Occ3D gts: RayIoU only
    assert main(args + ["--ray-gt", str(d / "data" / "gts")]) == 0
    ray = json.loads((tmp_path / "o" / "metrics_summary.json").read_text())["ray"]
    assert ray["RayIoU"] is not None and "RayPQ" not in ray
