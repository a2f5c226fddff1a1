"""Figures reported in the GUIDE paper (docs/protocol.md section 8), for reference rows in tables.

Reported on nuScenes val with an R50 backbone at 704x256; they are *not* computed by
guide-bench and every table marks them as "reported in the paper". Stored in the same
raw units as metrics_summary.json (fractions; IDS a count) under the same dotted keys.
"""

from __future__ import annotations

PAPER_SETTING = "nuScenes val, R50, 704x256"

# method -> dotted summary key -> value
PAPER_ROWS: dict[str, dict[str, float]] = {
    "GUIDE": {
        "detection.mAP": 0.410,
        "detection.NDS": 0.518,
        "tracking.AMOTA": 0.394,
        "tracking.IDS": 516,
        "occupancy.miou.mIoU_10": 0.2539,
        "occupancy.mAP_occ.8": 0.2161,
        "occupancy.mAP_occ.10": 0.2281,
        "occupancy.miou.per_class.barrier": 0.3914,
        "occupancy.miou.per_class.traffic_cone": 0.2278,
        "occupancy.miou.general": 0.3096,
        "occupancy.mAP_occ.general": 0.2779,
        "occupancy.mAP.8.0.1": 0.2999,
        "occupancy.mAP.8.0.2": 0.2136,
        "occupancy.mAP.8.0.3": 0.1347,
        "occupancy.crowding.low.mAP_0.1": 0.3235,
        "occupancy.crowding.medium.mAP_0.1": 0.2816,
        "occupancy.crowding.high.mAP_0.1": 0.3192,
    },
    "SparseOcc": {
        "occupancy.miou.mIoU_10": 0.2531,
        "occupancy.mAP_occ.8": 0.1440,
        "occupancy.mAP.8.0.1": 0.2189,
        "occupancy.mAP.8.0.2": 0.1392,
        "occupancy.mAP.8.0.3": 0.0740,
    },
}
