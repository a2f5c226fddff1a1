"""Slow, obviously-correct restatements the fast code is checked and timed against.

``occupancy_eval`` (the released evaluation), ``released_gt`` (the released instance-GT
tools), ``guide_head`` (the released detection head's orchestration, on guide_bench's
parameters), ``splat`` (dense float64 splat and the CUDA kernel's rules), ``synth`` (the synthetic
world's kernels). Used by tests/ and benchmarks/; never imported by the shipped packages
(tests/test_layering.py), and not shipped (pyproject.toml packages).
"""
