"""guide_bench.results on runs with Occ3D semantic numbers: the frames recomputed from the
confusion matrices of metrics_details.json (not copied from the summary), a semantic-only run
(occupancy null) in every method, and a run without semantic numbers refused in one line."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from guide_bench import results
from tests.semantic_helpers import P, make_semantic_runs
from tests.test_results_api import CONFIGURATION, numeric_leaves

FREE = P.occ3d_index("free")
NAMES = list(P.occ3d_classes)


@pytest.fixture(scope="module")
def sem_runs(tmp_path_factory):
    return make_semantic_runs(tmp_path_factory.mktemp("sem_results")) / "runs"


def _details(run_dir):
    return json.loads((run_dir / "metrics_details.json").read_text())["semantic"]


def _iou(cm):
    """Per-class IoU of a (GT, pred) matrix by the definition: TP / (row + column - TP)."""
    cm = np.asarray(cm, np.float64)
    tp = np.diag(cm)
    union = cm.sum(1) + cm.sum(0) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


def _geometry(cm):
    cm = np.asarray(cm, np.int64)
    tp, fp, fn = cm[:FREE, :FREE].sum(), cm[FREE, :FREE].sum(), cm[:FREE, FREE].sum()
    return tp / (tp + fp + fn), tp / (tp + fp), tp / (tp + fn)


def test_semantic_frame_is_the_confusion_matrix_of_each_run(sem_runs):
    r = results.load([sem_runs / n for n in ("inst", "sem", "sem-lidar", "plain")])
    df = r.semantic().set_index("run")
    assert list(df.index) == ["inst", "sem", "sem-lidar"]  # plain has no Occ3D numbers: left out
    assert list(df["mask"]) == ["camera", "camera", "lidar"] and set(df.miou_divisor) == {17}
    pc = r.semantic(per_class=True)
    for run in df.index:
        cm = _details(sem_runs / run)["confusion"]
        iou = _iou(cm)
        row = df.loc[run]
        assert row.mIoU == pytest.approx(np.nanmean(iou[:FREE]), abs=1e-12)  # 17 classes, free out
        assert row.IoU_free == pytest.approx(iou[FREE], abs=1e-12)
        assert (row.geometry_IoU, row.precision, row.recall) == pytest.approx(_geometry(cm), abs=1e-12)
        mine = pc[pc.run == run]
        assert list(mine["class"]) == NAMES[:FREE] and list(mine.class_id) == list(range(FREE))
        np.testing.assert_allclose(mine.IoU.to_numpy(), iou[:FREE], rtol=0, atol=1e-12)
        assert mine.IoU.mean() == pytest.approx(row.mIoU, abs=1e-12)  # the frame's mean is the mIoU
        ps = r.semantic_per_sample()
        assert ps[ps.run == run].F.mean() == pytest.approx(row.F, abs=1e-12)  # F: the mean over samples
        assert row.n_samples == 12
    # the semantic baseline keeps the GT's stuff classes; the instances alone have none of them
    assert df.loc["sem", "mIoU"] > df.loc["inst", "mIoU"]
    stuff = pc[(pc.run == "inst") & ~pc["class"].isin(P.detection_classes)]
    assert len(stuff) == 7 and (stuff.IoU == 0).all()
    # both paint the same instances (over free space / over stuff with the object GT cleared), so
    # every object class has the same TP, FP and FN: the same IoU, bit for bit
    objects = pc[pc["class"].isin(P.detection_classes)]
    objects = objects.pivot_table(index="class", columns="run", values="IoU")
    assert len(objects) == 10 and (objects["inst"] == objects["sem"]).all()


def test_semantic_bins_partition_the_split(sem_runs):
    r = results.load(sem_runs / "sem")
    b = r.semantic_bins()
    assert list(b["range"]) == ["0-20 m", "20-30 m", "30-40 m", ">=40 m"]
    assert list(b["range"].cat.categories) == list(b["range"])
    assert list(b.range_lo) == [0, 20, 30, 40] and list(b.range_hi) == [20, 30, 40, math.inf]
    d = _details(sem_runs / "sem")
    cms = [np.array(x["confusion"]) for x in d["confusion_per_distance_bin"]]
    assert np.array_equal(sum(cms), np.array(d["confusion"]))  # the rings partition the voxels
    for (_, row), cm in zip(b.iterrows(), cms):
        assert row.n_voxels == cm.sum()
        assert row.mIoU == pytest.approx(np.nanmean(_iou(cm)[:FREE]), abs=1e-12)
        assert (row.geometry_IoU, row.precision, row.recall) == pytest.approx(_geometry(cm), abs=1e-12)
    per = r.semantic_bins(per_class=True)
    car = per[per["class"] == "car"].set_index("range").IoU
    np.testing.assert_allclose(car.to_numpy(), [_iou(cm)[NAMES.index("car")] for cm in cms], atol=1e-12)


def test_semantic_per_sample_and_confusion(sem_runs):
    r = results.load([sem_runs / "sem", sem_runs / "inst"])
    ps = r.semantic_per_sample()
    assert list(ps.columns) == ["run", "sample", "F", "accuracy", "completeness", "mIoU_sample",
                                "geometry_IoU", "n_voxels"]
    cm = r.semantic_confusion("sem")
    assert list(cm.index) == NAMES and list(cm.columns) == NAMES
    assert cm.index.name == "gt" and cm.columns.name == "pred"
    mine = ps[ps.run == "sem"]
    assert mine.n_voxels.sum() == cm.to_numpy().sum()  # every scored voxel in exactly one sample
    assert set(mine["sample"]) == set(ps[ps.run == "inst"]["sample"]) and len(mine) == 12
    assert ((0 <= mine.F) & (mine.F <= 1)).all()
    with pytest.raises(ValueError, match=r"^semantic_confusion\(\): 2 runs have Occ3D numbers "
                                         r"\(sem, inst\); name one with run=$"):
        r.semantic_confusion()
    with pytest.raises(ValueError, match="runs with Occ3D numbers are"):
        r.semantic_confusion("nope")


def test_a_semantic_only_run_in_every_method(sem_runs):
    only = results.load(sem_runs / "sem")
    for method in ("per_class", "per_threshold", "per_sample", "errors", "bins", "bin_pr", "worst_samples"):
        with pytest.raises(ValueError) as e:
            getattr(only, method)()
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(f"{method}(): no run has instance occupancy numbers (sem; ")
    with pytest.raises(ValueError, match=r"^show\(\): no run has instance occupancy"):
        only.show(0)
    assert only.detection().empty and only.tracking().empty
    # beside an instance run, the semantic-only run is left out of the instance frames
    both = results.load([sem_runs / "sem", sem_runs / "inst"])
    for frame in (both.per_class(), both.per_threshold(), both.per_sample(), both.errors(), both.bins(),
                  both.worst_samples()):
        assert set(frame.run) == {"inst"}


def test_a_run_without_semantic_numbers_is_refused_in_one_line(sem_runs):
    plain = results.load(sem_runs / "plain")
    for method in ("semantic", "semantic_bins", "semantic_per_sample", "semantic_confusion"):
        with pytest.raises(ValueError, match=rf"^{method}\(\): no run has Occ3D semantic numbers \(plain; "
                                             r"score with --occ3d DIR, the Occ3D gts tree\)$"):
            getattr(plain, method)()


def test_missing_details_name_the_file(sem_runs, tmp_path):
    (tmp_path / "r").mkdir()
    summary = (sem_runs / "sem" / "metrics_summary.json").read_bytes()
    (tmp_path / "r" / "metrics_summary.json").write_bytes(summary)
    r = results.load(tmp_path / "r")
    assert r.semantic().mIoU.iloc[0] > 0  # the summary alone gives the numbers
    with pytest.raises(FileNotFoundError, match=r"r/metrics_details.json does not exist: "
                                                r"semantic_per_sample\(\) needs it"):
        r.semantic_per_sample()


def test_null_numbers_are_nan(sem_runs, tmp_path):
    """An undefined IoU (a class absent from GT and prediction) is null in the summary, NaN here."""
    s = json.loads((sem_runs / "sem" / "metrics_summary.json").read_text())
    s["semantic"]["IoU_per_class"]["bus"] = None
    s["semantic"]["per_distance_bin"][3]["mIoU"] = None
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "metrics_summary.json").write_text(json.dumps(s))
    r = results.load(tmp_path / "r")
    pc = r.semantic(per_class=True).set_index("class")
    assert math.isnan(pc.loc["bus", "IoU"]) and pc.loc["car", "IoU"] == s["semantic"]["IoU_per_class"]["car"]
    assert math.isnan(r.semantic_bins().mIoU.iloc[3])


def test_summary_frame_of_a_semantic_only_run(sem_runs):
    s = json.loads((sem_runs / "sem" / "metrics_summary.json").read_text())
    assert s["occupancy"] is None
    row = results.load(sem_runs / "sem").summary().iloc[0]
    n = 0
    for path, v in numeric_leaves(s):
        if path.startswith(CONFIGURATION) or (v is None and "." not in path):
            continue
        assert row[path] == v or (v is None and math.isnan(row[path])), path
        n += 1
    assert n > 100 and row["semantic.mIoU"] == s["semantic"]["mIoU"]
    assert row["semantic_mask"] == "camera" and not any(c.startswith("semantic.protocol") for c in row.index)
    assert not any(c.startswith("occupancy") for c in row.index)
    # beside an instance run: the occupancy columns are NaN for it, the semantic ones NaN for plain
    frame = results.load([sem_runs / n for n in ("sem", "plain")]).summary().set_index("run")
    assert math.isnan(frame.loc["sem", "occupancy.mAP_occ.10"])
    assert frame.loc["plain", "occupancy.mAP_occ.10"] > 0
    assert math.isnan(frame.loc["plain", "semantic.mIoU"]) and pd.isna(frame.loc["plain", "semantic_mask"])
