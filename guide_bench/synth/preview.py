"""Look at a sample of a synthetic dataset: its six camera images and a bird's-eye view of its
lidar sweep, with the ground-truth boxes drawn by the nuScenes devkit (``guide-bench synth
--preview DIR --sample N --out FILE.png``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError
from guide_bench.core.fileio import atomic_write

SHEET = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))


def _sample_token(nusc, sample: str) -> str:
    """A sample token, or an index into the samples sorted by timestamp."""
    if sample.isdigit():
        ordered = sorted(nusc.sample, key=lambda s: s["timestamp"])
        i = int(sample)
        if i >= len(ordered):
            raise UserError(f"--sample {i}: the dataset has {len(ordered)} samples")
        return ordered[i]["token"]
    try:
        nusc.get("sample", sample)
    except KeyError:
        raise UserError(f"--sample {sample!r}: no such sample token (or give an index)") from None
    return sample


def preview(root, sample: str, out) -> tuple[Path, Path]:
    """Write OUT (3 x 2 contact sheet of the cameras) and OUT's stem + '_lidar.png' (BEV)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from nuscenes import NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import BoxVisibility
    from PIL import Image

    root = Path(root)
    from guide_bench.synth.dataset import dataset_version

    nusc = NuScenes(dataset_version(root), str(root), verbose=False)
    token = _sample_token(nusc, str(sample))
    rec = nusc.get("sample", token)
    out = Path(out)
    lidar_out = out.with_name(out.stem + "_lidar.png")

    first = nusc.get("sample_data", rec["data"]["CAM_FRONT"])
    aspect = first["height"] / first["width"]
    fig, axes = plt.subplots(2, 3, figsize=(15, 10 * aspect + 0.6))
    for r, row in enumerate(SHEET):
        for c, channel in enumerate(row):
            ax = axes[r, c]
            sd = nusc.get("sample_data", rec["data"][channel])
            path = root / sd["filename"]
            if not path.is_file():
                raise FileNotFoundError(f"{path}: missing (was the dataset written with --no-sensor-files?)")
            _, boxes, k = nusc.get_sample_data(sd["token"], box_vis_level=BoxVisibility.ANY)
            with Image.open(path) as im:
                ax.imshow(np.asarray(im))
            for box in boxes:
                if box.center[2] > 0.5:
                    box.render(ax, view=k, normalize=True, colors=("red", "lime", "yellow"), linewidth=0.8)
            ax.set_xlim(0, sd["width"])
            ax.set_ylim(sd["height"], 0)
            ax.set_title(channel, fontsize=9)
            ax.axis("off")
    scene = nusc.get("scene", rec["scene_token"])["name"]
    fig.suptitle(f"sample {token} (scene {scene}): GT boxes by the devkit (front face red)", fontsize=10)
    fig.tight_layout()
    _save(fig, out)
    plt.close(fig)

    sd = nusc.get("sample_data", rec["data"]["LIDAR_TOP"])
    pc = LidarPointCloud.from_file(str(root / sd["filename"]))
    _, boxes, _ = nusc.get_sample_data(sd["token"])
    fig, ax = plt.subplots(figsize=(9, 9))
    pts = pc.points
    near = (np.abs(pts[0]) < 50) & (np.abs(pts[1]) < 50)
    ax.scatter(pts[0, near], pts[1, near], c=pts[2, near], s=0.3, cmap="viridis", vmin=-2.5, vmax=2.0)
    for box in boxes:
        box.render(ax, view=np.eye(4), colors=("red", "lime", "yellow"), linewidth=0.8)
    ax.plot(0, 0, "r^")
    ax.set_xlim(-50, 50)
    ax.set_ylim(-50, 50)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, LIDAR_TOP frame: right of the car)")
    ax.set_ylabel("y (m, forward)")
    ax.set_title(f"LIDAR_TOP sweep ({pts.shape[1]} points, colour = height) and GT boxes", fontsize=10)
    fig.tight_layout()
    _save(fig, lidar_out)
    plt.close(fig)
    return out, lidar_out


def _save(fig, path: Path) -> None:
    with atomic_write(path) as f:
        fig.savefig(f, format="png", dpi=90)
