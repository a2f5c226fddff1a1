"""Crowding levels (docs/protocol.md section 5): a sample's level from its number of GT instances."""

from __future__ import annotations

import numpy as np

LEVELS = ("low", "medium", "high")


def sample_levels(n_instances: np.ndarray, crowding) -> np.ndarray:
    """Level name of each sample, given its number of evaluation GT instances (all classes)."""
    return np.array([crowding.level(int(n)) for n in n_instances], dtype="<U6")
