"""Ad-hoc (not a harness benchmark): the 300-sample bench inputs tiled 20x (6000 samples), CPU
time per analysis stage. Needs `python -m benchmarks analysis --quick` run once (its inputs)."""
import dataclasses
import time

import numpy as np

from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.predictions import read_predictions
from metrics import accumulate, compute
from metrics.analysis import accumulate_analysis
from metrics.breakdown import all_breakdowns
from metrics.errors import error_breakdown
from metrics.per_sample import per_sample_table

p = load_protocol()
st = read_gt_store("/tmp/guide_bench_bench/gt_store_bench300.npz")
pr = read_predictions("/tmp/guide_bench_bench/preds_bench300_v2.pkl", p)
R = 20
S, N = st.n_samples, len(st.inst_label)


def tile_off(off, n):
    return np.concatenate([[0]] + [off[1:] + k * off[-1] for k in range(n)])


big = dataclasses.replace(
    st, sample_token=np.array([f"{t}_{k}" for k in range(R) for t in st.sample_token]),
    scene_name=np.array([f"{t}_{k}" for k in range(R) for t in st.scene_name]),
    scene_token=np.tile(st.scene_token, R), lidar_token=np.tile(st.lidar_token, R),
    timestamp=np.concatenate([st.timestamp + k * 10**12 for k in range(R)]),
    ego2global_translation=np.tile(st.ego2global_translation, (R, 1)),
    ego2global_rotation=np.tile(st.ego2global_rotation, (R, 1)),
    inst_offsets=tile_off(st.inst_offsets, R), inst_label=np.tile(st.inst_label, R),
    inst_id=np.tile(st.inst_id, R), inst_ann_token=np.tile(st.inst_ann_token, R),
    inst_box=np.tile(st.inst_box, (R, 1)), inst_num_lidar_pts=np.tile(st.inst_num_lidar_pts, R),
    vox_offsets=tile_off(st.vox_offsets, R), vox_index=np.tile(st.vox_index, R),
    camera_bits=np.tile(st.camera_bits, (R, 1)), fg_offsets=tile_off(st.fg_offsets, R),
    fg_index=np.tile(st.fg_index, R), fg_class=np.tile(st.fg_class, R))


class Tiled:
    def get(self, token):
        return pr.get(token.rsplit("_", 1)[0])


preds = Tiled()
out = {}


def timed(name, fn):
    t0 = time.process_time()
    r = fn()
    out[name] = time.process_time() - t0
    return r


accumulate_analysis(st, pr, p, samples=range(5))  # numba cache loaded before timing
stats = timed("accumulate (scoring pass)", lambda: accumulate(big, preds, p))
timed("compute", lambda: compute(stats, p))
a = timed("accumulate_analysis (analysis pass)", lambda: accumulate_analysis(big, preds, p))
timed("error_breakdown", lambda: error_breakdown(a, p))
timed("all_breakdowns", lambda: all_breakdowns(a, p))
timed("per_sample_table", lambda: per_sample_table(stats, p, big.sample_token, a))
print(f"{big.n_samples} samples, {len(big.inst_label)} GT, {len(a.pred_label)} predictions")
for k, v in out.items():
    print(f"  CPU {k:<38} {v:6.2f} s")
