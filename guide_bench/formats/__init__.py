"""File formats (imports guide_bench.core only): the GT store, prediction files, Occ3D labels."""
