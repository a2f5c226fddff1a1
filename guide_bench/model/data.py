"""Camera inputs of the model from a nuScenes root (tables) or mmdet3d infos (docs/model.md,
"Inputs and frames").

Everything is in the ego frame of the LIDAR_TOP keyframe: ``projection_mat`` maps ego(t_lidar)
-> global -> ego(t_cam) -> camera -> augmented pixels (resize by W_out / W_src, keep the bottom
H_out rows: the released ResizeCropFlipImage at test time). Samples come back grouped by scene,
scenes in timestamp order, samples in timestamp order (the instance bank needs it).

The nuScenes JSON tables are read by :mod:`guide_bench.formats.nuscenes` (no devkit object);
images are decoded with PIL.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.geometry import quat_to_matrix
from guide_bench.formats import nuscenes

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
IMAGENET_MEAN = np.array([123.675, 116.28, 103.53], np.float32)  # RGB, of 0..255 pixels
IMAGENET_STD = np.array([58.395, 57.12, 57.375], np.float32)


def rigid(rotation_wxyz, translation) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = quat_to_matrix(np.asarray(rotation_wxyz, np.float64))
    t[:3, 3] = np.asarray(translation, np.float64)
    return t


@dataclass
class CameraRecord:
    path: Path
    intrinsic: np.ndarray        # 3x3
    sensor2ego: np.ndarray       # 4x4 camera -> ego(t_cam)
    ego2global: np.ndarray       # 4x4 ego(t_cam) -> global
    size: tuple[int, int] | None = None  # (W, H) the intrinsic is for (sample_data), if known


@dataclass
class SampleRecord:
    token: str
    scene_token: str
    timestamp: int               # microseconds
    ego2global: np.ndarray       # 4x4 ego(t_lidar) -> global
    cams: list[CameraRecord] = field(default_factory=list)


# ------------------------------------------------------------------------------------- records


def records_from_nusc(root, version: str = "v1.0-trainval", split: str = "val") -> list[SampleRecord]:
    """Sample records of a split from the nuScenes tables, ordered by (scene start, timestamp);
    the split rule and the keyframe poses come from :mod:`guide_bench.formats.nuscenes`."""
    root = Path(root)
    tables = nuscenes.Tables(root, version)
    out = []
    for k in nuscenes.keyframes(tables, split):
        rec = SampleRecord(k.token, k.scene_token, k.timestamp,
                           rigid(k.ego2global_rotation, k.ego2global_translation))
        for cam, c in nuscenes.sensor_records(tables, k.sample, CAMERAS).items():
            if c.intrinsic.shape != (3, 3):
                raise UserError(f"{tables.where}: sample {k.token}: field camera_intrinsic of {cam} is "
                                 f"{c.intrinsic.tolist()}, expected a 3x3 matrix")
            rec.cams.append(CameraRecord(root / c.filename, c.intrinsic,
                                         rigid(c.sensor2ego_rotation, c.sensor2ego_translation),
                                         rigid(c.ego2global_rotation, c.ego2global_translation), c.size))
        out.append(rec)
    return order_records(out)


def records_from_infos(infos_path, data_root) -> list[SampleRecord]:
    """Sample records from an mmdet3d infos .pkl (read without unpickling code)."""
    from guide_bench.core.safe_pickle import safe_load

    data_root = Path(data_root)
    data = safe_load(infos_path)
    infos = data.get("infos") if isinstance(data, dict) else data
    if not isinstance(infos, list):
        raise UserError(f"{infos_path}: not an infos file (expected a dict with a list 'infos')")
    out = []
    for i, info in enumerate(infos):
        where = f"{infos_path}: infos[{i}]"
        try:
            rec = SampleRecord(str(info["token"]), str(info["scene_token"]), int(info["timestamp"]),
                               rigid(info["ego2global_rotation"], info["ego2global_translation"]))
            for cam in CAMERAS:
                c = info["cams"][cam]
                path = Path(c["data_path"])
                rec.cams.append(CameraRecord(path if path.is_absolute() else data_root / path,
                                             np.asarray(c["cam_intrinsic"], np.float64),
                                             rigid(c["sensor2ego_rotation"], c["sensor2ego_translation"]),
                                             rigid(c["ego2global_rotation"], c["ego2global_translation"])))
        except KeyError as e:
            raise UserError(f"{where}: missing field {e}") from None
        out.append(rec)
    return order_records(out)


def order_records(records: list[SampleRecord]) -> list[SampleRecord]:
    """Scenes by their first timestamp, samples by timestamp inside a scene."""
    first: dict[str, int] = {}
    for r in records:
        first[r.scene_token] = min(first.get(r.scene_token, r.timestamp), r.timestamp)
    return sorted(records, key=lambda r: (first[r.scene_token], r.scene_token, r.timestamp, r.token))


# ------------------------------------------------------------------------------------- frames


def augmentation(src_wh, out_wh) -> tuple[float, int, tuple[int, int]]:
    """Resize factor from the width, rows cropped at the top, resized size (W, H)."""
    s = out_wh[0] / src_wh[0]
    new = (int(src_wh[0] * s), int(src_wh[1] * s))
    top = new[1] - out_wh[1]
    if top < 0:
        raise UserError(f"image {src_wh} resized by {s:.3f} is {new}, lower than the network input "
                         f"{out_wh}")
    return s, top, new


def projection_matrix(rec: SampleRecord, cam: CameraRecord, scale: float, top: int) -> np.ndarray:
    """ego(t_lidar) -> augmented pixels (4x4, float64)."""
    k = np.eye(4)
    k[:3, :3] = cam.intrinsic
    aug = np.diag([scale, scale, 1.0, 1.0])
    aug[1, 2] = -top          # v' = s v - top (homogeneous: subtract top * z)
    ego_t_to_cam = np.linalg.inv(cam.sensor2ego) @ np.linalg.inv(cam.ego2global) @ rec.ego2global
    return aug @ k @ ego_t_to_cam


def load_frame(rec: SampleRecord, image_size) -> dict:
    """Model inputs of one sample (numpy): images uint8 [6, H, W, 3] resized and cropped."""
    from PIL import Image

    W, H = image_size
    imgs, projs = [], []
    for cam, name in zip(rec.cams, CAMERAS):
        if not cam.path.is_file():
            raise FileNotFoundError(f"{cam.path}: camera image of sample {rec.token} ({name}) not found")
        try:
            with Image.open(cam.path) as im:
                if cam.size is not None and im.size != cam.size:  # the intrinsic would not match the pixels
                    raise UserError(f"{cam.path}: camera image of sample {rec.token} ({name}) is "
                                     f"{im.size[0]}x{im.size[1]} pixels, its sample_data (and intrinsic) "
                                     f"{cam.size[0]}x{cam.size[1]}")
                im = im.convert("RGB")
                s, top, new = augmentation(im.size, (W, H))
                im = im.resize(new, Image.BICUBIC).crop((0, top, W, top + H))  # PIL default, as released
                imgs.append(np.asarray(im, np.uint8))
        except OSError as e:
            raise UserError(f"{cam.path}: cannot decode the image of sample {rec.token} ({name}): "
                             f"{e}") from None
        projs.append(projection_matrix(rec, cam, s, top))
    return {"img": np.stack(imgs), "projection_mat": np.stack(projs).astype(np.float32),
            "image_wh": np.tile(np.array([W, H], np.float32), (len(CAMERAS), 1)),
            "T_global": rec.ego2global, "T_global_inv": np.linalg.inv(rec.ego2global),
            "timestamp": rec.timestamp / 1e6, "scene_token": rec.scene_token, "sample_token": rec.token}


FrameInputs = dict   # the per-sample dict of load_frame


def frames_from_nusc(root, version="v1.0-trainval", split="val", image_size=(256, 128)):
    """Per-sample input dicts of a split, scene by scene in timestamp order."""
    for rec in records_from_nusc(root, version, split):
        yield load_frame(rec, image_size)


def to_batch(frames: list[dict], device="cpu", scene_suffix: str = "") -> dict:
    """Stack frames (:func:`load_frame` or training-cache dicts) into the model batch: images
    normalised by the ImageNet mean and std, [B, 6, 3, H, W] float32; ``T_global_inv`` from the
    frame or inverted here in float64; ``scene_suffix`` appended to the scene tokens (training
    runs each micro-batch as its own scene)."""
    import torch

    img = torch.from_numpy(np.stack([f["img"] for f in frames])).float()          # [B, 6, H, W, 3]
    img = (img - torch.from_numpy(IMAGENET_MEAN)) / torch.from_numpy(IMAGENET_STD)
    tg64 = torch.from_numpy(np.stack([f["T_global"] for f in frames]).astype(np.float64))
    if all("T_global_inv" in f for f in frames):
        inv = torch.from_numpy(np.stack([f["T_global_inv"] for f in frames]).astype(np.float64))
    else:
        inv = torch.linalg.inv(tg64)

    def stack(key):
        return torch.from_numpy(np.stack([f[key] for f in frames])).float().to(device)

    return {
        "img": img.permute(0, 1, 4, 2, 3).contiguous().to(device),
        "projection_mat": stack("projection_mat"), "image_wh": stack("image_wh"),
        "T_global": tg64.float().to(device), "T_global_inv": inv.float().to(device),
        "timestamp": torch.tensor([float(f["timestamp"]) for f in frames], dtype=torch.float64,
                                  device=device),
        "scene": [str(f["scene_token"]) + scene_suffix for f in frames],
        "sample_token": [str(f["sample_token"]) for f in frames],
    }
