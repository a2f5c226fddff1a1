"""Foundations every other layer may import: the protocol config, file I/O helpers, geometry,
the restricted unpickler. Nothing here imports another guide-bench package."""
