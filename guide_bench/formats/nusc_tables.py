"""The nuScenes tables, loaded through nuscenes-devkit and checked before anything reads them.

The devkit trusts its JSON: a truncated table fails with ``Expecting value: line 43 column 3``
(which file?), a dangling ``instance_token`` with a bare ``KeyError``, an annotation without
``translation`` deep inside a build or an eval, and a duplicated token silently drops a
record (its token index keeps one of the two). ``load_tables`` turns each of these into one
line naming the file, the record and the field, for build-gt and score --nusc alike.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from guide_bench.core.errors import UserError

# sample_annotation fields the builder and the devkit's detection / tracking evals read
_ANN_VECTORS = {"translation": 3, "size": 3, "rotation": 4}
_ANN_FIELDS = ("token", "sample_token", "instance_token", "attribute_tokens", "num_lidar_pts",
               "num_radar_pts", "prev", "next", *_ANN_VECTORS)


def load_tables(dataroot: str | os.PathLike, version: str):
    """A checked devkit ``NuScenes`` of ``dataroot/version`` (quiet); ValueError naming the file,
    the record and the field for a broken table, FileNotFoundError for a missing directory."""
    from nuscenes.nuscenes import NuScenes  # noqa: PLC0415 (the devkit only where tables are read)

    table_dir = Path(dataroot) / version
    if not (table_dir / "sample.json").is_file():
        raise FileNotFoundError(f"{table_dir}/sample.json not found: expected the nuScenes root that holds "
                                f"the {version}/ tables")
    try:
        nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise UserError(_bad_json(table_dir)) from None
    except KeyError as e:  # the devkit's reverse index met a missing field or a dangling token
        raise UserError(_explain_key_error(table_dir, e.args[0] if e.args else "")) from None
    except (AssertionError, TypeError, OSError, IndexError) as e:  # e.g. a table file missing or empty
        raise UserError(f"{table_dir}: cannot load the nuScenes tables ({e!r})") from None
    check_tables(nusc, table_dir)
    return nusc


def check_tables(nusc, table_dir: Path) -> None:
    """Tokens unique in every table; every sample_annotation complete, finite and pointing at
    an existing instance and sample."""
    for name in nusc.table_names:
        records = getattr(nusc, name)
        if len(nusc._token2ind[name]) != len(records):  # the devkit's index kept one of a duplicate
            seen, dup = set(), None
            for r in records:
                if r["token"] in seen:
                    dup = r["token"]
                    break
                seen.add(r["token"])
            raise UserError(f"{table_dir / name}.json: token {dup!r} is used by more than one record")
    for i, ann in enumerate(nusc.sample_annotation):
        problem = _annotation_problem(ann, nusc)
        if problem:
            raise UserError(f"{table_dir}/sample_annotation.json: record {i} (token {ann.get('token')!r}, "
                             f"sample {ann.get('sample_token')!r}): {problem}")


def _annotation_problem(ann: dict, nusc) -> str | None:
    missing = [k for k in _ANN_FIELDS if k not in ann]
    if missing:
        return f"lacks field(s) {missing}"
    for key, n in _ANN_VECTORS.items():
        v = ann[key]
        if not (isinstance(v, list) and len(v) == n and all(_finite_number(x) for x in v)):
            return f"field {key} must be {n} finite numbers, got {v!r}"
    if not any(ann["rotation"]):
        return "field rotation is the zero quaternion"
    for key, table in (("instance_token", "instance"), ("sample_token", "sample")):
        if ann[key] not in nusc._token2ind[table]:
            return f"field {key} {ann[key]!r} names no record of {table}.json"
    return None


def _finite_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _bad_json(table_dir: Path) -> str:
    """Which table file is not JSON (the devkit's error does not say)."""
    for path in sorted(table_dir.glob("*.json")):
        try:
            with open(path, encoding="utf-8") as f:
                json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            return f"{path}: not valid JSON, truncated or damaged? ({e})"
    return f"{table_dir}: a table is not valid JSON"


def _explain_key_error(table_dir: Path, key) -> str:
    """The record behind the devkit's KeyError: one lacking field ``key``, or one whose
    ``*_token`` field names the missing token ``key``."""
    key = str(key)
    for path in sorted(table_dir.glob("*.json")):
        try:
            records = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if not isinstance(records, list):
            return f"{path}: holds a {type(records).__name__}, expected a list of records"
        for i, r in enumerate(records):
            if not isinstance(r, dict):
                return f"{path}: record {i} is a {type(r).__name__}, expected an object"
            for field, v in r.items():
                if field.endswith("_token") and v == key:
                    return (f"{path}: record {i} (token {r.get('token')!r}): field {field} {key!r} names no "
                            f"record of {field[: -len('_token')]}.json")
            if path.stem in _KEY_FIELDS and key in _KEY_FIELDS[path.stem] and key not in r:
                return f"{path}: record {i} (token {r.get('token')!r}) lacks field {key!r}"
    return f"{table_dir}: cannot load the nuScenes tables (missing {key!r})"


# fields the devkit's reverse index reads while loading (a missing one is a KeyError there)
_KEY_FIELDS = {
    "sample_annotation": {"token", "instance_token", "sample_token"},
    "instance": {"token", "category_token"},
    "sample_data": {"token", "calibrated_sensor_token", "sample_token", "is_key_frame"},
    "calibrated_sensor": {"token", "sensor_token"},
    "category": {"token", "name"},
    "sensor": {"token", "modality", "channel"},
    "sample": {"token"},
}
