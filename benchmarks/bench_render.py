"""Camera images of the synthetic world: the numba renderer against the numpy reference, render
time per sample (six cameras) and per megapixel, disk per sample, and a whole mini generation.

    python -m benchmarks render [--quick]

The reference (tests/camera_reference.py: every shape against every pixel, the labels' own
ground-class function, shading in the interpreter) runs on a small image; the outputs are
checked identical first. Render times are for one sample of the tiny showcase scene (about
600 shapes in view range) with the numba threads the process has (NUMBA_NUM_THREADS).
With GUIDE_BENCH_RENDER_MINI=1 it also generates the mini preset (1600x900) with 2 workers.
"""

from __future__ import annotations

import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.harness import Comparison, Timing, compare, time_call
from guide_bench.core.protocol import load_protocol


def _scene():
    from guide_bench.synth import dataset
    from guide_bench.synth.camera import sample_inputs, scene_look
    from guide_bench.synth.render import render

    tiny = dataset.PRESETS["tiny"]
    job = dataset.scene_jobs(Path(tempfile.gettempdir()), tiny, 0, 1.0, load_protocol(), tiny.camera_size)[0]
    scene, _ = dataset.scene_of_job(job)
    k = 2
    frame = render(scene, k)
    look = scene_look(scene)
    return scene, frame, look, k, sample_inputs(scene, frame.layout, look, k)


def _note(title: str, timing: Timing) -> Comparison:
    return Comparison(title, timing, None)


def run(quick: bool = False):
    import numba
    from PIL import Image

    from guide_bench.synth import dataset, sensors
    from guide_bench.synth.camera import render_camera, render_cameras
    from tests.camera_reference import render_reference  # bench-only import

    scene, frame, look, k, inputs = _scene()
    out = []
    w, h = (48, 27) if quick else (96, 54)  # the reference shades pixel by pixel in Python
    cams = sensors.cameras((w, h))

    def fast_small():
        return [render_camera(inputs, c, w, h, j) for j, c in enumerate(cams)]

    def ref_small():
        return [render_reference(scene, inputs, c, w, h, j) for j, c in enumerate(cams)]

    def check(fast, ref):
        for a, (rgb, depth, shape) in zip(fast, ref):
            if not (np.array_equal(a.rgb, rgb) and np.array_equal(a.shape, shape)
                    and np.array_equal(a.depth, depth)):
                raise AssertionError(f"{a.channel}: numba and numpy renders differ")

    out.append(compare(f"render 6 cameras at {w}x{h} (numba vs numpy reference, identical pixels)",
                       fast_small, ref_small, check, repeat=3, reference_repeat=1))
    threads = numba.get_num_threads()
    sizes = [(800, 450)] if quick else [(1600, 900), (800, 450), (400, 225)]
    for size in sizes:
        t = time_call("numba", lambda size=size: render_cameras(scene, frame, look, k, size),
                      repeat=2 if quick else 5)
        mp = 6 * size[0] * size[1] / 1e6
        c0 = time.process_time()
        images = render_cameras(scene, frame, look, k, size)
        cpu = time.process_time() - c0  # all threads: what a sample costs on a busy machine
        jpeg = 0
        for im in images:
            buf = io.BytesIO()
            Image.fromarray(im.rgb).save(buf, format="JPEG", quality=dataset.JPEG_QUALITY)
            jpeg += len(buf.getvalue())
        sweep = len(dataset.lidar_file_bytes(frame))
        out.append(_note(f"render one sample, 6 cameras at {size[0]}x{size[1]} ({mp:.2f} MP, {threads} numba "
                         f"threads): {t.median_s:.2f} s per sample, {t.median_s / mp * 1e3:.0f} ms per MP, "
                         f"{cpu:.2f} CPU-s per sample; "
                         f"disk per sample {jpeg / 1e6:.2f} MB JPEG + {sweep / 1e6:.2f} MB sweep", t))
    if not quick and os.environ.get("GUIDE_BENCH_RENDER_MINI"):  # minutes: only when asked for
        out.append(_mini_generation())
    return out


def _mini_generation() -> Comparison:
    """The mini preset (200 samples, 1600x900) with sensor files, 2 worker processes."""
    from guide_bench.synth import generate

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = generate(tmp, load_protocol(), "mini", seed=0, workers=2)
        dt = time.perf_counter() - t0
        samples = sum(p.stat().st_size for p in (Path(tmp) / "samples").rglob("*") if p.is_file())
        total = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file())
    n = summary["samples"]
    return _note(f"generate mini with sensor files (workers 2): {dt / 60:.1f} min for {n} samples; "
                 f"sensor files {samples / n / 1e6:.2f} MB per sample, dataset {total / 1e9:.2f} GB",
                 Timing("generate", dt, [dt], 0.0))
