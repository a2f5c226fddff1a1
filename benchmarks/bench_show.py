"""Cost of one `guide-bench show` figure (no cameras): the view, the drawing, the PNG.

    python -m benchmarks show [--quick]

Inputs: bench_score's synthetic GT store and predictions (``--quick``: 300 samples, else 6000,
cached); the sample with the most GT instances. Timed, in this process: building the view
(the sample's instances, the metric's matching), the whole figure to PNG bytes without and
with the semantic panel (Occ3D grids made from the same sample: a ground layer under the GT
instances, the predictions painted over free space), and savefig alone of a built figure. The
issue's target: a figure in well under a second. Beside the wall times, the median CPU time of
the figures (a loaded machine inflates it less).
"""

from __future__ import annotations

import io
import statistics
import time

import numpy as np

from benchmarks.harness import Comparison, time_call


def _semantic(store, preds, protocol, s: int, token: str):
    from guide_bench.formats.occ3d import Occ3DLabels
    from metrics.occ3d_semantic import semantic_config
    from metrics.ray_eval import PaintedPredictions, ray_config
    from reports import show

    cfg = semantic_config(protocol)
    shape = tuple(store.grid_shape)
    gt = np.full(int(np.prod(shape)), cfg.free, np.uint8).reshape(shape)
    gt[:, :, 1] = protocol.occ3d_classes.index("driveable_surface")
    flat = gt.reshape(-1)
    sl = store.instances(s)
    for n in range(sl.start, sl.stop):
        flat[store.voxels(n)] = protocol.occ3d_index(protocol.detection_classes[store.inst_label[n]])
    cam = store.camera_mask(s).reshape(shape).astype(np.uint8)
    labels = Occ3DLabels(gt, np.ones(shape, np.uint8), cam)
    pred, _ = PaintedPredictions(protocol, ray_config(protocol)).paint(token, preds.get(token))
    return show.semantic_view(token, labels, pred, cfg)


def _cpu_median(fn, repeat: int) -> float:
    runs = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        runs.append(time.process_time() - t0)
    return statistics.median(runs)


def run(quick: bool = False) -> list[Comparison]:
    from benchmarks.bench_score import _inputs
    from guide_bench.core.protocol import load_protocol
    from guide_bench.formats.gt_store import read_gt_store
    from guide_bench.formats.predictions import read_predictions
    from reports import show

    protocol = load_protocol()
    store_path, preds_path = _inputs(300 if quick else 6000)
    store, preds = read_gt_store(store_path), read_predictions(preds_path, protocol)
    s = int(np.argmax(store.n_instances_per_sample()))
    t = protocol.crowding.iou_threshold
    view = show.sample_view(store, preds, protocol, s, t)
    sem = _semantic(store, preds, protocol, s, view.token)
    print(f"sample {view.token}: {len(view.gt)} GT, {len(view.pred)} predicted instances, "
          f"{sum(len(v) for _, _, v in view.pred)} predicted voxels", flush=True)
    repeat = 3 if quick else 10

    def png(with_semantic: bool) -> bytes:
        fig, _, _ = show.figure(view, "bench", None, sem if with_semantic else None)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        show.plots.plt.close(fig)
        return buf.getvalue()


    out = [Comparison("show: the view of the most crowded sample (instances, matching)",
                      time_call("sample_view", lambda: show.sample_view(store, preds, protocol, s, t),
                                repeat=repeat), None),
           Comparison("show: one figure to PNG, bird's-eye and side view",
                      time_call("figure + PNG", lambda: png(False), repeat=repeat), None),
           Comparison("show: one figure to PNG with the semantic panel",
                      time_call("figure + PNG (semantic)", lambda: png(True), repeat=repeat), None)]
    for semantic in (False, True):
        print(f"  CPU per figure{' (semantic)' if semantic else ''}: "
              f"{_cpu_median(lambda semantic=semantic: png(semantic), repeat) * 1e3:.0f} ms", flush=True)
    fig, _, _ = show.figure(view, "bench")
    buf = io.BytesIO()
    encode = time_call("savefig", lambda: fig.savefig(buf, format="png", dpi=110), repeat=repeat)
    out.append(Comparison("show: savefig of a built figure (its drawing and the PNG encoding)", encode, None))
    show.plots.plt.close(fig)
    return out
