"""What `guide-bench score` prints: short terminal tables of a finished evaluation (x100, as
papers print them), each family's numbers with the choices that define them."""

from __future__ import annotations

import math

from metrics import schema
from metrics.ray_eval import format_ray


def format_run(summary: dict, occupancy, classes: str, bootstrap: dict | None = None) -> str:
    """What score prints: the occupancy table (``occupancy``: the OccupancyResult, or None), then
    one line per other family of the ``summary``."""
    s, lines = summary, []
    if occupancy is not None:
        lines.append(format_table(occupancy, classes, bootstrap))
    if s.get("detection"):
        d = s["detection"]
        lines.append(f"  nuScenes detection: mAP {_pct(d['mAP']).strip()}  NDS {_pct(d['NDS']).strip()}")
    if s.get("tracking"):
        t = s["tracking"]
        lines.append(f"  nuScenes tracking: AMOTA {_pct(t['AMOTA']).strip()}  IDS {t['IDS']:.0f}")
    if s.get("ray"):
        lines.append(format_ray(s["ray"]))
    if s.get("semantic"):
        lines.append(format_semantic(s["semantic"], s["n_samples"]))
    return "\n".join(lines)


def format_semantic(block: dict, n_samples: int) -> str:
    """The Occ3D semantic numbers with the choices that define them (which mean, which mask)."""
    p, g, f = block["protocol"], block["geometry"], block["fscore"]
    left_out = ", ".join(block["nan_classes"])
    nan = f"; no GT or prediction of {left_out} (left out)" if left_out else ""
    return (f"  Occ3D semantic ({n_samples} samples, mask {p['mask']}, mIoU over {p['miou_divisor']} classes"
            f"{nan}): mIoU {_pct(block['mIoU']).strip()}   geometry IoU {_pct(g['IoU']).strip()} "
            f"(P {_pct(g['precision']).strip()}, R {_pct(g['recall']).strip()})   "
            f"F-score {_pct(f['F']).strip()}")


def _pct(x) -> str:
    return "   n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:6.2f}"


def format_table(result, classes: str, boot: dict | None = None) -> str:
    """A short terminal table (x100, as papers print them)."""
    s = result.summary()
    occ_keys = list(s["mAP_occ"])
    lines = [f"guide-bench score: {result.n_samples} samples, protocol {result.protocol_name} (x100)"]
    thr = list(s["mAP"][classes])
    lines.append(f"  {'class set':<10} {'mAP_occ':>8} " + " ".join(f"{'@' + t:>7}" for t in thr))
    for k in [classes] + [k for k in occ_keys if k != classes]:
        ci = ""
        if boot and boot["ci95"].get(schema.key(schema.map_occ_path(k))):
            lo, hi = boot["ci95"][schema.key(schema.map_occ_path(k))]
            ci = f"   95% CI [{_pct(lo).strip()}, {_pct(hi).strip()}]"
        lines.append(f"  {k:<10} {_pct(s['mAP_occ'][k]):>8} "
                     + " ".join(f"{_pct(s['mAP'][k][t]):>7}" for t in thr) + ci)
    lines.append("  per class AP@" + "/".join(thr) + ":")
    for c, d in s["AP"].items():
        lines.append(f"    {c:<22}" + " ".join(_pct(v) for v in d.values()))
    mi = s["miou"]
    mkey = next(k for k in result.miou if k != schema.GENERAL_MIOU)
    lines.append(f"  {mkey} {_pct(mi[mkey]).strip()}   general-obstacle mIoU "
                 f"{_pct(mi[schema.GENERAL_MIOU]).strip()}")
    ckey = schema.crowding_map_name(result.crowding_threshold)
    cr = " ".join(f"{lvl} {_pct(d[ckey]).strip()} (n={d['n_samples']})" for lvl, d in s["crowding"].items())
    lines.append(f"  crowding mAP@{result.crowding_threshold:g}: {cr}")
    if s["classes_without_gt"]:
        lines.append("  classes without GT (AP n/a, left out of the means): "
                     + ", ".join(s["classes_without_gt"]))
    return "\n".join(lines)
