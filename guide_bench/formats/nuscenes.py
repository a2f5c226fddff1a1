"""nuScenes access, one rule for every command: split -> scenes, keyframes with their LIDAR_TOP
poses, the keyframe sensor records, and one reader of the JSON tables.

**Splits** (:func:`split_scenes`), the same for build-gt, predict, train, score --nusc and the
ray origins:

- ``all``: every scene of the tables;
- on a ``v1.0-mini`` dataset, ``train`` and ``val`` are the devkit's ``mini_train`` and
  ``mini_val`` (its only splits);
- a devkit split name (``nuscenes.utils.splits``: train, val, test, mini_train, mini_val,
  train_detect, train_track) is the devkit's list of scene names and needs the dataset version
  the devkit needs for it (``mini_*`` a ``*-mini``, ``test`` a ``*-test``, the others a
  ``*-trainval`` version);
- any other name is a custom split of ``<root>/<version>/splits.json`` (name -> scene names),
  as the devkit reads custom splits. A splits.json that lists other scenes of this dataset
  under a devkit split name is refused: the devkit's evaluation would use its own list.

Scenes are matched by name; a split with no scene in the tables is an error.

**Keyframes** (:func:`keyframes`): the samples of a split scene by scene (scenes in table
order), each scene along its sample chain (``first_sample_token`` -> ``next``), with the
sample's LIDAR_TOP keyframe: its calibration (LIDAR_TOP -> ego) and the ego pose at its
timestamp (ego -> global). Every box and grid of the toolkit lives in that ego frame.

**Tables** (:class:`Tables`): ``<root>/<version>/<table>.json`` read on first use, records
by token, each sample's keyframe ``sample_data`` per channel (what the devkit's
``sample["data"]`` holds); :meth:`Tables.of_devkit` serves an already loaded devkit
``NuScenes`` object the same way, so the devkit evaluation reads the tables once.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from guide_bench.core.errors import UserError

ALL = "all"
LIDAR = "LIDAR_TOP"
# The dataset version (its suffix) each devkit split needs, as nuscenes.utils.splits checks it.
_VERSION_OF_SPLIT = {"train": "trainval", "val": "trainval", "train_detect": "trainval",
                     "train_track": "trainval", "mini_train": "mini", "mini_val": "mini", "test": "test"}


# ----------------------------------------------------------------------------- tables


class Tables:
    """The nuScenes tables of ``<root>/<version>/``, each read when first used."""

    def __init__(self, root: str | os.PathLike, version: str, devkit=None):
        self.root, self.version = Path(root), version
        self.where = str(self.root / version)
        if devkit is None and not (self.root / version).is_dir():
            raise FileNotFoundError(f"{self.where}: nuScenes table missing: the directory does not exist (is "
                                    f"{self.root} a nuScenes root with {version}?)")
        self._devkit = devkit
        self._tables: dict[str, list[dict]] = {}
        self._by_token: dict[str, dict[str, int]] = {}
        self._keyframe_data: dict[str, dict[str, str]] | None = None
        self._annotations: dict[str, list[dict]] | None = None

    @classmethod
    def of_devkit(cls, nusc) -> Tables:
        """The tables a devkit ``NuScenes`` object has loaded (not read again; its indices used)."""
        return cls(nusc.dataroot, nusc.version, devkit=nusc)

    def table(self, name: str) -> list[dict]:
        if name not in self._tables:
            self._tables[name] = getattr(self._devkit, name) if self._devkit else self._read(name)
        return self._tables[name]

    def _read(self, name: str) -> list[dict]:
        path = self.root / self.version / f"{name}.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: nuScenes table missing (is {self.root} a nuScenes root "
                                    f"with {self.version}?)")
        try:
            records = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise UserError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(records, list):
            raise UserError(f"{path}: a nuScenes table is a list of records, got {type(records).__name__}")
        return records

    def index(self, name: str, token: str) -> int:
        """Position of record ``token`` in table ``name`` (the devkit's ``getind``)."""
        if self._devkit is not None:
            try:
                return self._devkit.getind(name, token)
            except KeyError:
                raise UserError(f"{self.where}: table {name} has no record {token!r}") from None
        if name not in self._by_token:
            self._by_token[name] = {r["token"]: i for i, r in enumerate(self.table(name))}
        i = self._by_token[name].get(token)
        if i is None:
            raise UserError(f"{self.where}: table {name} has no record {token!r}")
        return i

    def get(self, name: str, token: str) -> dict:
        return self.table(name)[self.index(name, token)]

    def keyframe_data(self, sample_token: str) -> dict[str, str]:
        """Channel -> token of the sample's keyframe ``sample_data`` (the devkit's ``sample["data"]``:
        keyframe records in table order, the last one of a channel wins)."""
        if self._keyframe_data is None:
            self._keyframe_data = self._build_keyframe_data()
        return self._keyframe_data.get(sample_token, {})

    def annotations(self, sample_token: str) -> list[dict]:
        """The sample's annotation records in table order (the devkit's ``sample["anns"]``)."""
        if self._annotations is None:
            self._annotations = {}
            for a in self.table("sample_annotation"):
                self._annotations.setdefault(a["sample_token"], []).append(a)
        return self._annotations.get(sample_token, [])

    def category_name(self, annotation: dict) -> str:
        instance = self.get("instance", annotation["instance_token"])
        return self.get("category", instance["category_token"])["name"]

    def _build_keyframe_data(self) -> dict[str, dict[str, str]]:
        if self._devkit is not None:  # the devkit made this index when it loaded the tables
            return {s["token"]: s["data"] for s in self._devkit.sample}
        channel = {s["token"]: s["channel"] for s in self.table("sensor")}
        sensor_of = {c["token"]: c["sensor_token"] for c in self.table("calibrated_sensor")}
        out: dict[str, dict[str, str]] = {}
        for sd in self.table("sample_data"):
            if sd.get("is_key_frame"):
                ch = channel.get(sensor_of.get(sd["calibrated_sensor_token"]))
                out.setdefault(sd["sample_token"], {})[ch] = sd["token"]
        return out


# ----------------------------------------------------------------------------- splits


@lru_cache(maxsize=1)
def devkit_splits() -> dict[str, tuple[str, ...]]:
    """The devkit's split name -> scene names (``nuscenes.utils.splits.create_splits_scenes``)."""
    from nuscenes.utils.splits import create_splits_scenes

    return {k: tuple(v) for k, v in create_splits_scenes().items()}


def is_mini(version: str) -> bool:
    return version.endswith("mini")


def devkit_split_name(version: str, split: str) -> str:
    """``split`` as the devkit names it on ``version``: ``train``/``val`` of a mini dataset are
    ``mini_train``/``mini_val``; other names are unchanged."""
    return f"mini_{split}" if is_mini(version) and split in ("train", "val") else split


def eval_set(version: str, split: str) -> str:
    """The devkit ``eval_set`` that evaluates ``split`` of a ``version`` dataset (DetectionEval and
    TrackingEval take a named split: ``all`` is refused)."""
    if split == ALL:
        raise UserError("split 'all' cannot be evaluated by the nuScenes devkit (DetectionEval and "
                         "TrackingEval take a named split: val, mini_val or a splits.json split)")
    return devkit_split_name(version, split)


def _custom_splits(root: Path, version: str) -> tuple[Path, dict | None]:
    path = root / version / "splits.json"
    if not path.is_file():
        return path, None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not all(
            isinstance(v, list) and all(isinstance(n, str) for n in v) for v in data.values()):
        raise UserError(f"{path}: splits.json maps split names to lists of scene names")
    return path, data


def split_scene_names(tables: Tables, split: str) -> set[str]:
    """Scene names of ``split`` on this dataset (the rule of the module docstring), checked
    against the tables: at least one of them is a scene of the dataset."""
    present = {s["name"] for s in tables.table("scene")}
    if split == ALL:
        return present
    name = devkit_split_name(tables.version, split)
    path, custom = _custom_splits(tables.root, tables.version)
    if name in devkit_splits():
        need = _VERSION_OF_SPLIT[name]
        if not tables.version.endswith(need):
            raise UserError(f"{tables.where}: split {name!r} needs a v1.0-{need} dataset, got version "
                             f"{tables.version!r}")
        names = set(devkit_splits()[name])
        if custom is not None and split in custom and set(custom[split]) & present != names & present:
            raise UserError(f"{path}: lists other scenes under the devkit split name {split!r} than the "
                             f"devkit does; the devkit evaluation uses its own list, so give the custom "
                             f"split another name")
    elif custom is None:
        raise UserError(f"{tables.where}: {split!r} is not a devkit split ({', '.join(devkit_splits())}, "
                         f"all) and {path} does not exist")
    elif split not in custom:
        raise UserError(f"{tables.where}: split {split!r} is neither a devkit split nor in {path} "
                         f"(its splits: {', '.join(custom) or 'none'})")
    else:
        names = set(custom[split])
    if not names & present:
        raise UserError(f"{tables.where}: no scene of split {name!r} is in the tables (scenes are matched "
                         f"by name; this dataset has e.g. {sorted(present)[:5]})")
    return names


def split_scenes(tables: Tables, split: str) -> list[dict]:
    """Scene records of ``split`` in table order."""
    names = split_scene_names(tables, split)
    return [s for s in tables.table("scene") if s["name"] in names]


# ----------------------------------------------------------------------------- keyframes


@dataclass(frozen=True)
class Keyframe:
    """One sample with its LIDAR_TOP keyframe: calibration (sensor -> ego) and ego pose
    (ego -> global), float64, quaternions w, x, y, z."""

    token: str
    scene_token: str
    scene_name: str
    timestamp: int
    lidar_token: str
    lidar2ego_translation: np.ndarray  # (3,)
    lidar2ego_rotation: np.ndarray  # (4,)
    ego2global_translation: np.ndarray  # (3,)
    ego2global_rotation: np.ndarray  # (4,)
    sample: dict  # the sample record (its "anns" and neighbours)


@dataclass(frozen=True)
class SensorRecord:
    """A keyframe sample_data of one channel with its calibration and the ego pose at its time."""

    channel: str
    token: str
    filename: str
    intrinsic: np.ndarray  # (3, 3); empty for the lidar
    sensor2ego_translation: np.ndarray
    sensor2ego_rotation: np.ndarray
    ego2global_translation: np.ndarray
    ego2global_rotation: np.ndarray
    size: tuple[int, int] | None = None  # (W, H) of the image the intrinsic is for, if the record says


def sensor_records(tables: Tables, sample: dict, channels) -> dict[str, SensorRecord]:
    """The sample's keyframe records of ``channels``; a missing one is an error naming the sample."""
    data = tables.keyframe_data(sample["token"])
    missing = [c for c in channels if not data.get(c)]
    if missing:
        raise UserError(f"{tables.where} (sample {sample['token']}): no keyframe sample_data for {missing}")
    f = np.float64
    out = {}
    for c in channels:
        sd = tables.get("sample_data", data[c])
        cs = tables.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = tables.get("ego_pose", sd["ego_pose_token"])
        k = cs.get("camera_intrinsic") or []
        wh = (sd.get("width"), sd.get("height"))
        out[c] = SensorRecord(c, sd["token"], sd["filename"], np.asarray(k, f),
                              np.array(cs["translation"], f), np.array(cs["rotation"], f),
                              np.array(pose["translation"], f), np.array(pose["rotation"], f),
                              (int(wh[0]), int(wh[1])) if all(wh) else None)
    return out


def keyframe(tables: Tables, sample: dict, scene: dict) -> Keyframe:
    """``sample`` with its LIDAR_TOP calibration and ego pose."""
    lidar = sensor_records(tables, sample, (LIDAR,))[LIDAR]
    return Keyframe(sample["token"], scene["token"], scene["name"], int(sample["timestamp"]), lidar.token,
                    lidar.sensor2ego_translation, lidar.sensor2ego_rotation,
                    lidar.ego2global_translation, lidar.ego2global_rotation, sample)


def scene_samples(tables: Tables, scene: dict) -> list[dict]:
    """The scene's sample records along its chain first_sample_token -> next."""
    out, seen = [], set()
    token = scene["first_sample_token"]
    while token:
        if token in seen:
            raise UserError(f"{tables.where}: the sample chain of scene {scene['name']} loops at {token}")
        seen.add(token)
        sample = tables.get("sample", token)
        if sample["scene_token"] != scene["token"]:
            raise UserError(f"{tables.where} (sample {token}): in the chain of scene {scene['name']} but "
                             f"its scene_token is {sample['scene_token']}")
        out.append(sample)
        token = sample["next"]
    return out


def keyframes(tables: Tables, split: str) -> list[Keyframe]:
    """Every sample of ``split``: scenes in table order, each along its sample chain."""
    out = []
    for scene in split_scenes(tables, split):
        try:
            out += [keyframe(tables, sample, scene) for sample in scene_samples(tables, scene)]
        except KeyError as e:
            raise UserError(f"{tables.where} (scene {scene.get('name')}): a table record lacks "
                             f"field {e}") from None
    return out
