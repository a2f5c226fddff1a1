"""Validate a synthetic dataset: devkit round trip (GT-copy scores) and dataset statistics.

The statistics are computed from the written files only (tables, infos, labels.npz), not from
the generator's internals, so they also describe a dataset someone else wrote.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.geometry import box_voxel_mask, quat_to_matrix, yaw_of_quat
from guide_bench.core.protocol import Protocol
from guide_bench.core.safe_pickle import safe_load
from guide_bench.formats.occ3d import read_occ3d_labels

log = logging.getLogger(__name__)

REAL_FRAME = Path(__file__).resolve().parents[2] / "tests" / "data" / "occ3d_real_frame" / "labels.npz"


def infos_boxes_in_ego(info: dict) -> np.ndarray:
    """The info's gt_boxes (LIDAR_TOP frame, yaw only) in the ego frame: (N, 7) x, y, z, l, w, h, yaw."""
    boxes = np.asarray(info["gt_boxes"], np.float64).reshape(-1, 7)
    r = quat_to_matrix(info["lidar2ego_rotation"])
    t = np.asarray(info["lidar2ego_translation"], np.float64)
    out = boxes.copy()
    out[:, :3] = boxes[:, :3] @ r.T + t
    out[:, 6] = boxes[:, 6] + yaw_of_quat(info["lidar2ego_rotation"])
    return out


def _voxel_fractions(sem, mask_lidar, mask_camera, p: Protocol) -> dict:
    n = sem.size
    ground_classes = ("driveable_surface", "other_flat", "sidewalk", "terrain")
    ground = np.isin(sem, [p.occ3d_index(c) for c in ground_classes])
    background = np.isin(sem, [p.occ3d_index("manmade"), p.occ3d_index("vegetation")])
    objects = sem < p.occ3d_index("driveable_surface")
    free = sem == p.occ3d_index("free")
    out = {"free": free.sum() / n, "ground": ground.sum() / n, "background": background.sum() / n,
           "objects": objects.sum() / n, "mask_camera": mask_camera.sum() / n,
           "mask_lidar": mask_lidar.sum() / n,
           "occupied_in_mask_camera": (mask_camera.astype(bool) & ~free).sum() / max((~free).sum(), 1)}
    for c in ("driveable_surface", "sidewalk", "terrain", "other_flat", "manmade", "vegetation"):
        out[c] = (sem == p.occ3d_index(c)).sum() / n
    return {k: float(v) for k, v in out.items()}


def dataset_statistics(root, protocol: Protocol, progress: bool = False) -> dict:
    """Statistics of a dataset from its infos pickles and labels (all splits), in the classes
    and grid of ``protocol``."""
    from tqdm import tqdm

    p = protocol
    grid = p.grid
    root = Path(root)
    infos = []
    for split in ("train", "val"):
        path = root / f"nuscenes_infos_{split}.pkl"
        if path.exists():
            infos += safe_load(path)["infos"]
    if not infos:
        raise UserError(f"{root}: no nuscenes_infos_train.pkl / nuscenes_infos_val.pkl with samples")
    det = set(p.detection_classes)
    per_sample, levels, per_class, per_class_eval = [], Counter(), Counter(), Counter()
    frac_keys = None
    frac_sum = {}
    obj_vox = obj_out = 0
    hidden = partly = n_eval_total = 0
    zero_pts = n_ann = 0
    for info in tqdm(infos, desc="check samples", unit="sample", disable=not progress):
        labels = read_occ3d_labels(root / "gts" / info["scene_name"] / info["token"] / "labels.npz", p,
                                   sample=info["token"])
        sem, mc = labels.semantics, labels.mask_camera.astype(bool)
        fr = _voxel_fractions(sem, labels.mask_lidar, labels.mask_camera, p)
        frac_keys = list(fr)
        for k, v in fr.items():
            frac_sum[k] = frac_sum.get(k, 0.0) + v
        boxes = infos_boxes_in_ego(info)
        in_any = np.zeros(sem.shape, bool)
        n_eval = 0
        for j, name in enumerate(info["gt_names"]):
            name = str(name)
            per_class[name] += 1
            n_ann += 1
            zero_pts += int(info["num_lidar_pts"][j] == 0)
            win, inside = box_voxel_mask(boxes[j], grid)
            in_any[win] |= inside
            if name not in det or info["num_lidar_pts"][j] <= 0:
                continue
            own = inside & (sem[win] == p.occ3d_index(name))
            if not own.any():
                continue
            n_eval += 1
            per_class_eval[name] += 1
            seen = (own & mc[win]).sum()
            hidden += int(seen == 0)
            partly += int(0 < seen < own.sum())
        objects = sem < p.occ3d_index("driveable_surface")
        obj_vox += int(objects.sum())
        obj_out += int((objects & ~in_any).sum())
        n_eval_total += n_eval
        per_sample.append(n_eval)
        levels[p.crowding.level(n_eval)] += 1
    n = len(infos)
    ps = np.array(per_sample)
    stats = {
        "samples": n, "annotations": n_ann,
        "eval_instances_per_sample": {"mean": float(ps.mean()), "min": int(ps.min()),
                                      "median": float(np.median(ps)), "max": int(ps.max())},
        "crowding_levels": {lv: int(levels[lv]) for lv in ("low", "medium", "high")},
        "annotations_per_class": dict(sorted(per_class.items(), key=lambda kv: -kv[1])),
        "eval_instances_per_class": {c: int(per_class_eval[c]) for c in p.detection_classes},
        "annotations_with_zero_lidar_pts": zero_pts / max(n_ann, 1),
        "object_voxels_outside_boxes": obj_out / max(obj_vox, 1),
        "eval_instances_hidden_from_cameras": hidden / max(n_eval_total, 1),
        "eval_instances_partly_hidden": partly / max(n_eval_total, 1),
        "voxel_fractions": {k: frac_sum[k] / n for k in frac_keys},
    }
    if REAL_FRAME.exists():
        real = read_occ3d_labels(REAL_FRAME, p)
        stats["real_occ3d_frame"] = _voxel_fractions(real.semantics, real.mask_lidar, real.mask_camera, p)
    return stats


def _gt_copy_results(nusc, split_scenes: list[str], tracking: bool) -> dict:
    """Results that copy the GT boxes the devkit will evaluate (annotations with points)."""
    from nuscenes.eval.detection.utils import category_to_detection_name
    from nuscenes.eval.tracking.utils import category_to_tracking_name

    attr = {a["token"]: a["name"] for a in nusc.attribute}
    scenes = {s["token"] for s in nusc.scene if s["name"] in set(split_scenes)}
    results = {}
    for sample in nusc.sample:
        if sample["scene_token"] not in scenes:
            continue
        boxes = []
        for at in sample["anns"]:
            a = nusc.get("sample_annotation", at)
            if a["num_lidar_pts"] + a["num_radar_pts"] == 0:
                continue
            name = (category_to_tracking_name if tracking else category_to_detection_name)(a["category_name"])
            if name is None:
                continue
            vel = np.nan_to_num(nusc.box_velocity(at)[:2], nan=0.0).tolist()
            box = {"sample_token": sample["token"], "translation": a["translation"], "size": a["size"],
                   "rotation": a["rotation"], "velocity": vel}
            if tracking:
                box.update(tracking_name=name, tracking_score=1.0, tracking_id=a["instance_token"])
            else:
                box.update(detection_name=name, detection_score=1.0,
                           attribute_name=attr[a["attribute_tokens"][0]] if a["attribute_tokens"] else "")
            boxes.append(box)
        results[sample["token"]] = boxes
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
            "use_external": False}
    return {"meta": meta, "results": results}


def devkit_gt_copy_scores(root, protocol: Protocol, eval_set: str = "val", verbose: bool = False) -> dict:
    """Load ``root`` with the devkit and score GT-copy results with DetectionEval and TrackingEval
    (the devkit configs the protocol names)."""
    from nuscenes import NuScenes
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval
    from nuscenes.eval.tracking.evaluate import TrackingEval
    from nuscenes.eval.tracking.utils import print_final_metrics  # noqa: F401  (import check: motmetrics)

    from guide_bench.formats import nuscenes
    from guide_bench.synth.dataset import dataset_version

    p = protocol
    version = dataset_version(root)
    scenes = sorted(nuscenes.split_scene_names(nuscenes.Tables(root, version), eval_set))
    eval_set = nuscenes.eval_set(version, eval_set)
    root = str(root)
    sink = io.StringIO()
    out = {}
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as quiet:
        if not verbose:  # the devkit prints and draws progress bars; keep the report readable
            quiet.enter_context(contextlib.redirect_stdout(sink))
            quiet.enter_context(contextlib.redirect_stderr(sink))
        nusc = NuScenes(version, root, verbose=False)
        det_path = os.path.join(tmp, "det.json")
        with open(det_path, "w") as f:
            json.dump(_gt_copy_results(nusc, scenes, tracking=False), f)
        de = DetectionEval(nusc, config_factory(p.detection.eval_config), det_path, eval_set=eval_set,
                           output_dir=os.path.join(tmp, "det"), verbose=verbose)
        summary = de.main(plot_examples=0, render_curves=False)
        out["mAP"] = float(summary["mean_ap"])
        out["NDS"] = float(summary["nd_score"])
        out["detection_tp_errors"] = {k: float(v) for k, v in summary["tp_errors"].items()}
        out["AP_per_class"] = {k: float(v) for k, v in summary["mean_dist_aps"].items()}
        trk_path = os.path.join(tmp, "trk.json")
        with open(trk_path, "w") as f:
            json.dump(_gt_copy_results(nusc, scenes, tracking=True), f)
        te = TrackingEval(config_factory(p.detection.tracking_config), trk_path, eval_set=eval_set,
                          output_dir=os.path.join(tmp, "trk"), nusc_version=version, nusc_dataroot=root,
                          verbose=verbose)
        tsum = te.main(render_curves=False)
        out["AMOTA"] = float(tsum["amota"])
        out["AMOTP"] = float(tsum["amotp"])
        out["IDS"] = int(tsum["ids"])
    return out


def sensor_file_report(root, progress: bool = False) -> dict:
    """Every sample_data file: exists, JPEGs decode at the declared width x height, sweeps load
    with the devkit's ``LidarPointCloud.from_file`` (float32 x 5 columns, finite values).

    A dataset written without sensor files (none of them exists) is reported as such, not as broken.
    """
    from nuscenes.utils.data_classes import LidarPointCloud
    from PIL import Image
    from tqdm import tqdm

    root = Path(root)
    from guide_bench.synth.dataset import dataset_version

    records = json.loads((root / dataset_version(root) / "sample_data.json").read_text())
    present = [r for r in records if (root / r["filename"]).is_file()]
    out = {"files": len(records), "present": len(present), "images": 0, "sweeps": 0, "points_per_sweep": 0.0,
           "missing": [], "bad": []}
    if not present:
        out["none_written"] = True
        return out
    out["none_written"] = False
    out["missing"] = [r["filename"] for r in records if not (root / r["filename"]).is_file()]
    points = 0
    for r in tqdm(present, desc="check sensor files", unit="file", disable=not progress):
        path = root / r["filename"]
        try:
            if r["fileformat"] == "jpg":
                with Image.open(path) as im:
                    if im.format != "JPEG":
                        raise UserError(f"format {im.format}, not JPEG")
                    if im.size != (r["width"], r["height"]):
                        raise UserError(f"size {im.size[0]}x{im.size[1]}, sample_data says "
                                         f"{r['width']}x{r['height']}")
                    im.load()
                out["images"] += 1
            else:
                if path.stat().st_size % 20:
                    raise UserError("size is not a multiple of 5 float32 columns")
                pc = LidarPointCloud.from_file(str(path))
                if pc.points.shape[1] == 0 or not np.isfinite(pc.points).all():
                    raise UserError("empty or non-finite point cloud")
                points += pc.points.shape[1]
                out["sweeps"] += 1
        except Exception as e:  # any unreadable file is a finding, named with its path
            out["bad"].append(f"{r['filename']}: {e}")
    out["points_per_sweep"] = points / max(out["sweeps"], 1)
    return out


def _sensor_ok(rep: dict) -> bool:
    return rep["none_written"] or (not rep["missing"] and not rep["bad"])


def check(out_dir, protocol: Protocol, devkit: bool = True, progress: bool = False) -> dict:
    """Validate a synthetic dataset; ``report['ok']`` is True when GT-copy scores are all 1.0."""
    from guide_bench.synth.dataset import dataset_version

    root = Path(out_dir)
    report = {"dir": str(root), "version": dataset_version(root),
              "statistics": dataset_statistics(root, protocol, progress)}
    report["sensor_files"] = sensor_file_report(root, progress)
    report["ok"] = _sensor_ok(report["sensor_files"])
    if devkit:
        scores = devkit_gt_copy_scores(root, protocol)
        report["devkit_gt_copy"] = scores
        perfect = all(abs(scores[k] - 1.0) < 1e-9 for k in ("mAP", "NDS", "AMOTA"))
        report["ok"] = report["ok"] and bool(perfect)
    return report


def format_report(report: dict) -> str:
    s = report["statistics"]
    lines = [f"synthetic dataset {report['dir']} ({report['version']})"]
    if "devkit_gt_copy" in report:
        d = report["devkit_gt_copy"]
        lines.append(f"devkit GT-copy: mAP {d['mAP']:.4f}  NDS {d['NDS']:.4f}  AMOTA {d['AMOTA']:.4f}  "
                     f"AMOTP {d['AMOTP']:.4f}  IDS {d['IDS']}  -> {'OK' if report['ok'] else 'FAILED'}")
        missing = [k for k, v in d["AP_per_class"].items() if v < 1.0 - 1e-9]
        if missing:
            lines.append(f"  classes with AP < 1 (no ground truth in the split?): {missing}")
    f = report.get("sensor_files")
    if f is not None:
        if f["none_written"]:
            lines.append(f"sensor files: none written ({f['files']} sample_data records name them)")
        else:
            state = "OK" if _sensor_ok(f) else "FAILED"
            lines.append(f"sensor files: {f['images']} JPEGs decode at their declared size, "
                         f"{f['sweeps']} sweeps load ({f['points_per_sweep']:.0f} points each); "
                         f"{len(f['missing'])} missing, {len(f['bad'])} unreadable -> {state}")
            for bad in (f["missing"] + f["bad"])[:5]:
                lines.append(f"  {bad}")
    e = s["eval_instances_per_sample"]
    lines.append(f"samples {s['samples']}, annotations {s['annotations']}; evaluation instances per sample: "
                 f"mean {e['mean']:.1f}, min {e['min']}, median {e['median']:.0f}, max {e['max']}")
    lines.append("crowding levels (<=20 / 21-39 / >=40): " + " / ".join(
        str(s["crowding_levels"][k]) for k in ("low", "medium", "high")))
    lines.append("evaluation instances per class: " + ", ".join(
        f"{k} {v}" for k, v in s["eval_instances_per_class"].items()))
    lines.append("annotations per name (detection name, else category): " + ", ".join(
        f"{k} {v}" for k, v in s["annotations_per_class"].items()))
    lines.append(f"annotations with 0 lidar points: {100 * s['annotations_with_zero_lidar_pts']:.1f}%")
    lines.append(f"object voxels outside every box: {100 * s['object_voxels_outside_boxes']:.1f}%")
    lines.append(f"evaluation instances wholly hidden from the cameras: "
                 f"{100 * s['eval_instances_hidden_from_cameras']:.1f}%, partly hidden: "
                 f"{100 * s['eval_instances_partly_hidden']:.1f}%")
    real = s.get("real_occ3d_frame", {})
    lines.append(f"{'voxel fraction (%)':28s} {'synthetic':>10s} {'real Occ3D':>10s}")
    for k, v in s["voxel_fractions"].items():
        r = f"{100 * real[k]:10.2f}" if k in real else ""
        lines.append(f"  {k:26s} {100 * v:10.2f} {r}")
    return "\n".join(lines)
