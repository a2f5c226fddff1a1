"""Pure metric code: instance occupancy mAP (mAP_occ), foreground mIoU, crowding levels, bootstrap.

The one entry point other code needs is :func:`evaluate_occupancy`; the pieces (accumulate
sufficient statistics per sample, merge shards, compute) are public for sharded scoring.
"""

from metrics.data_classes import OccupancyResult, OccupancyStats
from metrics.occupancy import accumulate, compute, evaluate_occupancy

__all__ = ["OccupancyResult", "OccupancyStats", "accumulate", "compute", "evaluate_occupancy"]
