"""Write a synthetic nuScenes + Occ3D dataset: the 13 tables, Occ3D labels, infos pickles."""

from __future__ import annotations

import hashlib
import json
import logging
import pickle
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write
from guide_bench.core.outdir import own_out_dir
from guide_bench.core.protocol import Protocol, protocol_from_dict
from guide_bench.synth import catalog, sensors
from guide_bench.synth.camera import render_cameras, scene_look
from guide_bench.synth.files import write_json, write_npz, write_png_gray
from guide_bench.synth.render import render, sweep_counts
from guide_bench.synth.world import annotate_seen, build_scene

log = logging.getLogger(__name__)

VERSION = "v1.0-trainval"
VERSIONS = ("v1.0-trainval", "v1.0-mini")  # the layouts written: the full dataset's or the mini one's
LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")
CHANNELS = ("LIDAR_TOP",) + tuple(sensors.CAMERAS)
SAMPLE_PERIOD_US = 500_000
SCHEMA = "synth-5"  # bump when the generator's output changes, so saved parts are not reused
TRAIN_SPAWN_KEY = (1,)  # train scenes draw from a child stream of the val scenes' seed sequence
FIRST_TIMESTAMP_US = 1_531_883_530_449_377


@dataclass(frozen=True)
class Preset:
    name: str
    n_train: int
    n_val: int
    samples_per_scene: int
    densities: tuple[float, ...]  # per-scene density, cycled; the knob for crowding levels
    density_jitter: float  # log-normal spread around the cycled values
    showcase_first: bool = False  # the first scene holds every detection class
    camera_size: tuple[int, int] | None = None  # (W, H) of the images written; None: no sensor files


PRESETS = {
    "tiny": Preset("tiny", 0, 2, 6, (3.0, 0.6), 0.0, showcase_first=True, camera_size=(320, 180)),
    "mini": Preset("mini", 2, 8, 20, (0.5, 1.0, 1.6, 2.4, 3.2), 0.15, camera_size=(1600, 900)),
    "val": Preset("val", 0, 150, 40, (0.4, 0.7, 1.0, 1.5, 2.2, 3.2), 0.2, camera_size=None),
    "train": Preset("train", 60, 0, 20, (0.4, 0.7, 1.0, 1.5, 2.2, 3.2), 0.2, camera_size=(320, 180)),
}


def token(*parts) -> str:
    """A deterministic 32-hex-digit token for a record named by ``parts``."""
    return hashlib.md5("|".join(str(p) for p in parts).encode()).hexdigest()


def token_key(preset: str, seed: int) -> str:
    """What a scene's tokens are derived from besides its name: the presets share scene names
    (official nuScenes ones), so the preset is part of it and no two datasets share a token."""
    return f"{preset}/{int(seed)}"


def scene_names(preset: Preset, version: str = VERSION) -> list[tuple[str, str]]:
    """(name, split) of the preset's scenes: official nuScenes names, so the devkit's splits hold
    them (eval_set ``val``, or ``mini_val`` on the mini layout, works). The mini layout has the
    devkit's 8 mini_train and 2 mini_val scenes: a preset with more is refused."""
    from guide_bench.formats.nuscenes import devkit_split_name, devkit_splits

    splits = devkit_splits()
    train, val = (devkit_split_name(version, s) for s in ("train", "val"))
    for split, n in ((train, preset.n_train), (val, preset.n_val)):
        if n > len(splits[split]):
            raise UserError(f"synth preset {preset.name!r} has {n} {split.split('_')[-1]} scenes; {version} "
                             f"has {len(splits[split])} ({split}): choose a smaller preset (tiny) or "
                             f"{VERSION}")
    return [(n, "train") for n in splits[train][: preset.n_train]] + [
        (n, "val") for n in splits[val][: preset.n_val]]


def dataset_version(root) -> str:
    """The version whose tables a synthetic dataset at ``root`` holds (the first of VERSIONS found)."""
    for v in VERSIONS:
        if (Path(root) / v).is_dir():
            return v
    raise FileNotFoundError(f"{root}: no {' or '.join(VERSIONS)} tables directory; not a synth dataset")


def _static_tables() -> dict[str, list[dict]]:
    cats = [{"token": token("category", n), "name": n, "description": d}
            for n, (d, _) in catalog.CATEGORIES.items()]
    attrs = [{"token": token("attribute", n), "name": n, "description": d}
             for n, d in catalog.ATTRIBUTES.items()]
    vis = [{"token": t, "level": lv, "description": d} for t, lv, d in catalog.VISIBILITIES]
    sens = [{"token": token("sensor", c), "channel": c,
             "modality": "lidar" if c.startswith("LIDAR") else "camera"} for c in CHANNELS]
    return {"category": cats, "attribute": attrs, "visibility": vis, "sensor": sens}


def _visibility_token(n_vox: int, n_vis: int) -> str:
    f = n_vis / n_vox if n_vox else 0.0
    return "1" if f < 0.4 else "2" if f < 0.6 else "3" if f < 0.8 else "4"


PARTS_DIR = ".synth_parts"  # finished scenes of an interrupted run; removed when the run completes


def _part_path(job) -> Path:
    out_dir, _, index, name = job[:4]
    key = token(*job[1:-1], json.dumps(job[-1], sort_keys=True), SCHEMA)  # the protocol by its values
    return Path(out_dir) / PARTS_DIR / f"{index:04d}-{name}-{key[:12]}.pkl"


def _scene_job_resumable(job):
    """A scene job that reuses the saved result of an interrupted run with the same parameters."""
    from guide_bench.core.safe_pickle import safe_load

    path = _part_path(job)
    if path.exists():
        return safe_load(path)
    result = _scene_job(job)
    with atomic_write(path) as f:
        _dump(result, f)
    return result


def _dump(obj, f) -> None:
    """Pickle without the memo, so the bytes depend on the values only, not on object identity."""
    pickler = pickle.Pickler(f, protocol=4)
    pickler.fast = True
    pickler.dump(obj)


def scene_of_job(job):
    """The annotated scene of a job (and its random stream, positioned after the layout)."""
    _, seed, index, name, split, density, n_samples, showcase = job[:8]
    rng = np.random.default_rng(scene_stream(seed, index, split))
    scene = build_scene(name, n_samples, rng, density, protocol_from_dict(job[10]), showcase)
    counts = {}
    for k in range(n_samples):  # which candidates the lidar sees, with all candidates present
        cand = [i for i, inst in enumerate(scene.instances) if k in inst.samples]
        for i, c in zip(cand, sweep_counts(scene, k, cand)):
            counts[(i, k)] = int(c)
    annotate_seen(scene, counts)
    return scene, rng


def scene_stream(seed: int, index: int, split: str) -> np.random.SeedSequence:
    """The seed sequence of a scene's random stream.

    Keyed by split so that no train scene of any preset shares a street layout with a val scene
    of any preset at the same seed (scene ``index`` restarts at 0 in every preset: keyed by index
    alone, the train preset's scene 3 and the mini preset's val scene 3 were laid out alike). A
    spawn key, not an extra entropy word: SeedSequence([0, 1, 0]) is SeedSequence([0, 1]).
    """
    spawn_key = TRAIN_SPAWN_KEY if split == "train" else ()
    return np.random.SeedSequence([seed, index], spawn_key=spawn_key)


def _scene_job(job):
    """Generate one scene: write its labels, return its table records and infos (plain data)."""
    out_dir, seed, index, name, split, density, n_samples, showcase, camera_size, preset, _ = job
    key = token_key(preset, seed)
    scene, rng = scene_of_job(job)
    protocol = scene.protocol
    st = token(key, name, "scene")
    log_token = token(key, name, "log")
    location = LOCATIONS[int(rng.integers(len(LOCATIONS)))]
    t0 = FIRST_TIMESTAMP_US + index * 40_000_000 + int(rng.integers(0, 1_000_000))
    size = tuple(camera_size) if camera_size else sensors.IMAGE_SIZE
    cams = sensors.cameras(size)
    look = scene_look(scene) if camera_size else None
    calib = {c: token(key, name, "calibrated_sensor", c) for c in CHANNELS}
    recs = {k: [] for k in ("calibrated_sensor", "sample", "sample_data", "ego_pose", "instance",
                            "sample_annotation")}
    recs["calibrated_sensor"] = _calibration_records(calib, cams)
    inst_ids = [i for i, inst in enumerate(scene.instances) if inst.samples]
    local = {i: j for j, i in enumerate(inst_ids)}
    ann_tok = {(i, k): token(key, name, "ann", i, k) for i in inst_ids for k in scene.instances[i].samples}
    sample_tokens = [token(key, name, "sample", k) for k in range(n_samples)]
    timestamps = [t0 + k * SAMPLE_PERIOD_US for k in range(n_samples)]
    ann_records: dict[tuple[int, int], dict] = {}
    items = []
    for k in range(n_samples):
        frame = render(scene, k)
        stok = sample_tokens[k]
        if camera_size:
            _write_sensor_files(Path(out_dir), scene, frame, look, k, name, timestamps[k], size)
        write_npz(Path(out_dir) / "gts" / name / stok / "labels.npz",
                  {"semantics": frame.semantics, "mask_lidar": frame.mask_lidar,
                   "mask_camera": frame.mask_camera})
        recs["sample"].append({"token": stok, "timestamp": timestamps[k],
                               "prev": sample_tokens[k - 1] if k else "",
                               "next": sample_tokens[k + 1] if k + 1 < n_samples else "", "scene_token": st})
        ex, ey, eyaw = frame.ego
        pose = {"translation": [ex, ey, 0.0], "rotation": sensors.quat_z(eyaw)}
        sd = {c: token(key, name, "sample_data", c, k) for c in CHANNELS}
        for c in CHANNELS:
            recs["ego_pose"].append({"token": sd[c], "timestamp": timestamps[k], **pose})
            recs["sample_data"].append(_sample_data_record(key, name, c, k, n_samples, sd[c], stok, calib[c],
                                                           timestamps[k], size))
        anns = []
        for j, i in enumerate(frame.ann):
            inst = scene.instances[i]
            rec = _annotation_record(frame, j, inst, ann_tok[(i, k)], stok, token(key, name, "instance", i),
                                     ann_tok.get((i, k - 1), ""), ann_tok.get((i, k + 1), ""))
            ann_records[(i, k)] = rec
            recs["sample_annotation"].append(rec)
            anns.append((i, rec, float(frame.boxes_global[j][6]), inst.category))
        items.append({"token": stok, "frame": frame, "anns": anns, "sd": sd, "timestamp": timestamps[k],
                      "pose": pose, "k": k})
    for i in inst_ids:
        inst = scene.instances[i]
        recs["instance"].append({"token": token(key, name, "instance", i),
                                 "category_token": token("category", inst.category),
                                 "nbr_annotations": len(inst.samples),
                                 "first_annotation_token": ann_tok[(i, inst.samples[0])],
                                 "last_annotation_token": ann_tok[(i, inst.samples[-1])]})
    infos = [_info(name, st, split, item, ann_records, timestamps, sample_tokens, cams, local, protocol)
             for item in items]
    scene_rec = {"token": st, "log_token": log_token, "nbr_samples": n_samples,
                 "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                 "name": name, "description": f"synthetic street, density {density:.2f}"}
    log_rec = {"token": log_token, "logfile": f"synthetic-{name}", "vehicle": "n015",
               "date_captured": "2018-07-18", "location": location}
    return {"scene": scene_rec, "log": log_rec, "split": split, "records": recs, "infos": infos,
            "n_local_instances": len(inst_ids)}


JPEG_QUALITY = 90
# LIDAR_TOP intensity by what a return hit (the devkit reads the column; nothing here depends on it)
INTENSITY_GROUND, INTENSITY_STATIC, INTENSITY_OBJECT = 8.0, 24.0, 48.0


def _write_sensor_files(out: Path, scene, frame, look, k: int, name: str, timestamp: int, size) -> None:
    """The sample's six JPEG images and its LIDAR_TOP sweep, where sample_data points (atomic writes)."""
    from PIL import Image

    for image in render_cameras(scene, frame, look, k, size):
        with atomic_write(out / _sample_filename(name, image.channel, timestamp)) as f:
            Image.fromarray(image.rgb).save(f, format="JPEG", quality=JPEG_QUALITY)
    with atomic_write(out / _sample_filename(name, "LIDAR_TOP", timestamp)) as f:
        f.write(lidar_file_bytes(frame))


def lidar_file_bytes(frame) -> bytes:
    """The sweep as a nuScenes .pcd.bin: float32 (N, 5) x, y, z, intensity, ring in the LIDAR_TOP frame."""
    sweep = frame.sweep
    pts = (sweep.points - np.asarray(sensors.LIDAR_TRANSLATION)) @ sensors.lidar_rotation()
    n_static = len(frame.layout.static_boxes)
    intensity = np.where(sweep.hit < 0, INTENSITY_GROUND,
                         np.where(sweep.hit < n_static, INTENSITY_STATIC, INTENSITY_OBJECT))
    data = np.column_stack([pts, intensity, sweep.ring]).astype(np.float32)
    return np.ascontiguousarray(data).tobytes()


def _calibration_records(calib: dict[str, str], cams) -> list[dict]:
    recs = [{"token": calib["LIDAR_TOP"], "sensor_token": token("sensor", "LIDAR_TOP"),
             "translation": list(sensors.LIDAR_TRANSLATION), "rotation": sensors.quat_z(sensors.LIDAR_YAW),
             "camera_intrinsic": []}]
    for cam in cams:
        recs.append({"token": calib[cam.channel], "sensor_token": token("sensor", cam.channel),
                     "translation": cam.translation.tolist(),
                     "rotation": sensors.quat_from_matrix(cam.rotation),
                     "camera_intrinsic": cam.intrinsic.tolist()})
    return recs


def _sample_filename(name: str, channel: str, timestamp: int) -> str:
    """Path of a sample's sensor file, relative to the dataset root."""
    ext = "pcd.bin" if channel == "LIDAR_TOP" else "jpg"
    return f"samples/{channel}/{name}__{channel}__{timestamp}.{ext}"


def _sample_data_record(key, name, channel, k, n_samples, sd, sample_token, calib_token, timestamp,
                        size) -> dict:
    is_lidar = channel == "LIDAR_TOP"
    return {"token": sd, "sample_token": sample_token, "ego_pose_token": sd,
            "calibrated_sensor_token": calib_token, "timestamp": timestamp,
            "fileformat": "pcd" if is_lidar else "jpg", "is_key_frame": True,
            "height": 0 if is_lidar else int(size[1]),
            "width": 0 if is_lidar else int(size[0]),
            "filename": _sample_filename(name, channel, timestamp),
            "prev": token(key, name, "sample_data", channel, k - 1) if k else "",
            "next": token(key, name, "sample_data", channel, k + 1) if k + 1 < n_samples else ""}


def _annotation_record(frame, j, inst, ann_token, sample_token, instance_token, prev, nxt) -> dict:
    x, y, z, ln, w, h, yaw = frame.boxes_global[j]
    return {"token": ann_token, "sample_token": sample_token, "instance_token": instance_token,
            "visibility_token": _visibility_token(int(frame.n_voxels[j]), int(frame.n_visible[j])),
            "attribute_tokens": [token("attribute", inst.attribute)] if inst.attribute else [],
            "translation": [float(x), float(y), float(z)], "size": [float(w), float(ln), float(h)],
            "rotation": sensors.quat_z(float(yaw)), "prev": prev, "next": nxt,
            "num_lidar_pts": int(frame.num_lidar_pts[j]), "num_radar_pts": 0}


def _velocity(ann_records, timestamps, i, k):
    """The devkit's box_velocity: centred difference over the neighbours (global frame)."""
    prev, nxt = (i, k - 1) in ann_records, (i, k + 1) in ann_records
    a = ann_records[(i, k - 1)] if prev else ann_records[(i, k)]
    b = ann_records[(i, k + 1)] if nxt else ann_records[(i, k)]
    ka, kb = (k - 1 if prev else k), (k + 1 if nxt else k)
    if ka == kb:
        return np.array([np.nan, np.nan, np.nan])
    dt = 1e-6 * (timestamps[kb] - timestamps[ka])
    return (np.array(b["translation"]) - np.array(a["translation"])) / dt


def _info(name, st, split, item, ann_records, timestamps, sample_tokens, cams, local, protocol):
    """One mmdet3d-style info dict (boxes, velocities in the LIDAR_TOP frame)."""
    k, frame, pose = item["k"], item["frame"], item["pose"]
    r_e = sensors.rot_z(frame.ego[2])
    t_e = np.array(pose["translation"])
    r_l = sensors.lidar_rotation()
    t_l = np.array(sensors.LIDAR_TRANSLATION)
    boxes, names, vels, npts, inst_inds, atoks, itoks = [], [], [], [], [], [], []
    for i, rec, yaw, cat in item["anns"]:
        c = r_l.T @ (r_e.T @ (np.array(rec["translation"]) - t_e) - t_l)
        w, ln, h = rec["size"]
        ly = yaw - frame.ego[2] - sensors.LIDAR_YAW
        ly = (ly + np.pi) % (2 * np.pi) - np.pi
        boxes.append([c[0], c[1], c[2], ln, w, h, ly])
        names.append(catalog.detection_name(cat, protocol) or cat)
        v = _velocity(ann_records, timestamps, i, k)
        v = np.nan_to_num(v, nan=0.0)
        vels.append((r_l.T @ r_e.T @ v)[:2])
        npts.append(rec["num_lidar_pts"])
        inst_inds.append(local[i])
        atoks.append(rec["token"])
        itoks.append(rec["instance_token"])
    cam_infos = {}
    for cam in cams:
        cam_infos[cam.channel] = {
            "data_path": _sample_filename(name, cam.channel, item["timestamp"]),
            "type": cam.channel, "sample_data_token": item["sd"][cam.channel],
            "sensor2ego_translation": cam.translation.tolist(),
            "sensor2ego_rotation": sensors.quat_from_matrix(cam.rotation),
            "ego2global_translation": list(pose["translation"]),
            "ego2global_rotation": list(pose["rotation"]), "timestamp": item["timestamp"],
            "sensor2lidar_rotation": r_l.T @ cam.rotation,
            "sensor2lidar_translation": r_l.T @ (cam.translation - t_l),
            "cam_intrinsic": cam.intrinsic.copy()}
    n = len(boxes)
    return {
        "token": item["token"], "lidar_token": item["sd"]["LIDAR_TOP"],
        "lidar_path": _sample_filename(name, "LIDAR_TOP", item["timestamp"]),
        "sweeps": [], "timestamp": item["timestamp"], "scene_token": st, "scene_name": name, "split": split,
        "frame_idx": k, "prev": sample_tokens[k - 1] if k else "",
        "next": sample_tokens[k + 1] if k + 1 < len(sample_tokens) else "",
        "occ_path": f"gts/{name}/{item['token']}",
        "lidar2ego_translation": list(sensors.LIDAR_TRANSLATION),
        "lidar2ego_rotation": sensors.quat_z(sensors.LIDAR_YAW),
        "ego2global_translation": list(pose["translation"]), "ego2global_rotation": list(pose["rotation"]),
        "cams": cam_infos,
        "gt_boxes": np.array(boxes, np.float64).reshape(n, 7),
        "gt_names": np.array(names, dtype="<U40").reshape(n),
        "gt_velocity": np.array(vels, np.float64).reshape(n, 2),
        "num_lidar_pts": np.array(npts, np.int64).reshape(n),
        "num_radar_pts": np.zeros(n, np.int64),
        "valid_flag": np.array(npts, np.int64).reshape(n) > 0,
        "instance_inds": np.array(inst_inds, np.int64).reshape(n),  # local; offset by the caller
        "ann_tokens": np.array(atoks, dtype="<U32").reshape(n),
        "instance_tokens": np.array(itoks, dtype="<U32").reshape(n),
    }


def generate(out_dir, protocol: Protocol, preset: str | Preset = "tiny", seed: int = 0, workers: int = 1,
             density: float = 1.0, progress: bool = False, camera_size=None, sensor_files: bool | None = None,
             version: str = VERSION) -> dict:
    """Write the synthetic dataset of ``preset`` (a name of PRESETS or a :class:`Preset`) into
    ``out_dir``, labelled in the Occ3D classes and grid of ``protocol``; returns a summary dict.

    ``camera_size`` (W, H) overrides the preset's image size; ``sensor_files`` False writes no
    images and sweeps (True with a preset that has none: 1600 x 900 unless ``camera_size``).
    ``version`` ``v1.0-mini`` writes the layout of nuScenes' mini release: tables in
    ``v1.0-mini/``, the devkit's mini scene names, its mini_train / mini_val splits (no
    splits.json, as the release has none).
    """
    if isinstance(preset, str) and preset not in PRESETS:
        raise UserError(f"unknown synth preset {preset!r}; choose from {sorted(PRESETS)}")
    if version not in VERSIONS:
        raise UserError(f"unknown synth version {version!r}; choose from {list(VERSIONS)}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise UserError(f"seed must be a non-negative integer, got {seed!r}")
    if workers < 1:
        raise UserError(f"workers must be >= 1, got {workers}")
    if not density > 0:
        raise UserError(f"density must be > 0, got {density}")
    p = PRESETS[preset] if isinstance(preset, str) else preset
    size = _camera_size(p, camera_size, sensor_files)
    jobs = scene_jobs(Path(out_dir), p, seed, density, protocol, size, version)  # refuses before any write
    out = Path(out_dir)
    start = time.time()
    with own_out_dir(out, "synth"):  # one run per OUT; temps of a killed run are removed
        results = _run_jobs(jobs, workers, progress)
        summary = _write_tables_and_infos(out, results, version)
        _remove_stale_labels(out, results)
        _remove_stale_sensor_files(out, results if size else [])
        shutil.rmtree(out / PARTS_DIR, ignore_errors=True)
    summary.update({"preset": p.name, "seed": int(seed), "seconds": round(time.time() - start, 2),
                    "camera_size": list(size) if size else None})
    log.info("synth %s: %d scenes, %d samples, %d annotations in %.1f s", p.name, summary["scenes"],
             summary["samples"], summary["annotations"], summary["seconds"])
    return summary


def _remove_stale_labels(out: Path, results: list[dict]) -> None:
    """Delete labels of an earlier dataset written into the same directory (other seed or preset)."""
    keep = {(r["scene"]["name"], info["token"]) for r in results for info in r["infos"]}
    for labels in sorted((out / "gts").glob("*/*/labels.npz")):
        sample_dir = labels.parent
        if (sample_dir.parent.name, sample_dir.name) in keep:
            continue
        if {p.name for p in sample_dir.iterdir()} == {"labels.npz"}:
            labels.unlink()
            sample_dir.rmdir()
            if not any(sample_dir.parent.iterdir()):
                sample_dir.parent.rmdir()


def _camera_size(p: Preset, camera_size, sensor_files) -> tuple[int, int] | None:
    if sensor_files is False:
        return None
    if camera_size is not None:
        if isinstance(camera_size, str):
            return sensors.parse_camera_size(camera_size)
        w, h = (int(x) for x in camera_size)
        return sensors.parse_camera_size(f"{w}x{h}")
    if p.camera_size is None and sensor_files:
        return sensors.IMAGE_SIZE
    return p.camera_size


def _remove_stale_sensor_files(out: Path, results: list[dict]) -> None:
    """Delete sensor files of an earlier dataset in the same directory that no sample_data names."""
    keep = {rec["filename"] for r in results for rec in r["records"]["sample_data"]}
    for channel in CHANNELS:
        for path in sorted((out / "samples" / channel).glob("*__*__*.*")):
            if f"samples/{channel}/{path.name}" not in keep:
                path.unlink()


def scene_jobs(out: Path, p: Preset, seed: int, density: float, protocol: Protocol, camera_size=None,
               version: str = VERSION) -> list[tuple]:
    """One job per scene: (out_dir, seed, index, name, split, density, samples, showcase, camera_size,
    preset name, protocol as plain data: jobs go to worker processes)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 10**6]))
    names = scene_names(p, version)
    jitter = np.exp(p.density_jitter * rng.standard_normal(len(names)))
    return [(str(out), int(seed), i, n, s, float(density * p.densities[i % len(p.densities)] * jitter[i]),
             p.samples_per_scene, p.showcase_first and i == 0, camera_size, p.name, protocol.to_dict())
            for i, (n, s) in enumerate(names)]


def _one_thread() -> None:
    """Worker processes render single-threaded: the processes are the parallelism."""
    import numba

    numba.set_num_threads(1)


def _run_jobs(jobs, workers, progress):
    from guide_bench.core.interrupt import Progress, worker_pool

    def track(it):  # finished scenes are kept: an interrupted run resumes
        return Progress(it, len(jobs), unit="scenes", resumable=True, desc="synth scenes",
                        disable=not progress)

    if workers == 1 or len(jobs) == 1:
        return [r for r in track(map(_scene_job_resumable, jobs))]
    # spawn, not fork: a parent that already ran a parallel numba kernel holds OpenMP threads,
    # and forked children hang in their first parallel region (seen with the omp layer)
    with worker_pool(workers, _one_thread, start_method="spawn") as pool:  # Ctrl-C stops them at once
        return [r for r in track(pool.imap(_scene_job_resumable, jobs))]


def _write_tables_and_infos(out: Path, results: list[dict], version: str) -> dict:
    tables = _static_tables()
    for key in ("instance", "sensor", "calibrated_sensor", "ego_pose", "log", "scene", "sample",
                "sample_data", "sample_annotation", "map"):
        tables.setdefault(key, [])
    infos = {"train": [], "val": []}
    splits = {"train": [], "val": []}
    offset = 0
    map_logs: dict[str, list[str]] = {loc: [] for loc in LOCATIONS}
    for r in results:
        for key, recs in r["records"].items():
            tables[key].extend(recs)
        tables["scene"].append(r["scene"])
        tables["log"].append(r["log"])
        map_logs[r["log"]["location"]].append(r["log"]["token"])
        splits[r["split"]].append(r["scene"]["name"])
        for info in r["infos"]:
            info["instance_inds"] = info["instance_inds"] + offset
            infos[r["split"]].append(info)
        offset += r["n_local_instances"]
    for loc, logs in map_logs.items():
        if logs:
            mt = token("map", loc)
            tables["map"].append({"token": mt, "log_tokens": logs, "category": "semantic_prior",
                                  "filename": f"maps/{mt}.png"})
            img = np.zeros((64, 64), np.uint8)
            img[24:40, :] = 255
            img[:, 24:40] = 255
            write_png_gray(out / "maps" / f"{mt}.png", img)
    root = out / version
    for key, recs in tables.items():
        write_json(root / f"{key}.json", recs)
    if version == VERSION:
        write_json(root / "splits.json", splits)
    for split in ("train", "val"):
        data = {"infos": sorted(infos[split], key=lambda d: d["timestamp"]), "metadata": {"version": version}}
        with atomic_write(out / f"nuscenes_infos_{split}.pkl") as f:
            _dump(data, f)
    return {"out_dir": str(out), "version": version, "tables": str(root),
            "infos": {s: str(out / f"nuscenes_infos_{s}.pkl") for s in ("train", "val")},
            "labels": str(out / "gts"), "scenes": len(tables["scene"]), "samples": len(tables["sample"]),
            "annotations": len(tables["sample_annotation"]), "instances": len(tables["instance"]),
            "splits": {s: len(v) for s, v in splits.items()}}
