"""guide-bench: evaluation toolkit for instance-level 3D occupancy (GUIDE, AAAI 2026)."""

__version__ = "0.1.0"
