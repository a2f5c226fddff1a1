"""The synthetic nuScenes + Occ3D world (``guide-bench synth``).

``generate(out_dir, protocol, preset, seed)`` writes the 13 nuScenes tables, Occ3D labels (in
the protocol's classes and grid) and mmdet3d-style infos; ``check(out_dir, protocol)`` validates
them with the nuScenes devkit.
"""

from guide_bench.synth.dataset import PRESETS, VERSION, generate


def check(out_dir, protocol, **kwargs) -> dict:
    from guide_bench.synth.validate import check as _check

    return _check(out_dir, protocol, **kwargs)


__all__ = ["PRESETS", "VERSION", "check", "generate"]
