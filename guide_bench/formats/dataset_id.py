"""Which dataset a GT store or a prediction file was made from: a fingerprint score compares.

Sample tokens alone do not tell two datasets apart (two synthetic presets once shared tokens
for equal scene names, and ``score --allow-missing`` then matched a GT store of one with the
predictions of the other). The fingerprint is taken over the whole ``sample.json`` of the
nuScenes tables (every split), so a split, a shard or a subset of one dataset share it:

    {"version": "v1.0-trainval", "n_samples": 34149, "sha256": "<hex>"}

``sha256`` hashes one line ``<token> <timestamp> <scene_token>`` per sample, sorted. build-gt
(from the tables) writes it into the GT store's ``meta.dataset``, predict into the prediction
file's ``meta.dataset``; ``check_same_dataset`` refuses a pair whose fingerprints differ. Files
made from an infos pickle carry none (the infos hold one split, not the tables), and a pair in
which either side has none is not checked.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from guide_bench.core.errors import UserError


def tables_fingerprint(dataroot: str | os.PathLike, version: str) -> dict:
    """The fingerprint of the nuScenes tables ``dataroot/version`` (reads sample.json only)."""
    path = Path(dataroot) / version / "sample.json"
    try:
        samples = json.loads(path.read_text(encoding="utf-8"))
        lines = sorted(f"{s['token']} {int(s['timestamp'])} {s['scene_token']}" for s in samples)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: nuScenes table missing") from None
    except (ValueError, TypeError, KeyError) as e:  # ValueError covers JSONDecodeError
        raise UserError(f"{path}: cannot read the samples' token, timestamp and scene_token "
                         f"({e!r})") from None
    digest = hashlib.sha256("\n".join(lines).encode()).hexdigest()
    return {"version": str(version), "n_samples": len(lines), "sha256": digest}


def describe(fp: dict) -> str:
    return f"{fp.get('version')}, {fp.get('n_samples')} samples, sha256 {str(fp.get('sha256'))[:12]}"


def check_same_dataset(gt_meta: dict, pred_meta: dict, gt_where: str, pred_where: str) -> bool:
    """Refuse (ValueError, one line) a prediction file made from another dataset than the GT
    store. Returns True when both carry a fingerprint (checked), False when one has none."""
    gt_fp = gt_meta.get("dataset") if isinstance(gt_meta, dict) else None
    pred_fp = pred_meta.get("dataset") if isinstance(pred_meta, dict) else None
    if not (isinstance(gt_fp, dict) and isinstance(pred_fp, dict)):
        return False
    if gt_fp.get("sha256") != pred_fp.get("sha256"):
        raise UserError(f"{pred_where}: made from another dataset ({describe(pred_fp)}) than the GT store "
                         f"{gt_where} ({describe(gt_fp)}); score predictions against the GT of their dataset")
    return True
