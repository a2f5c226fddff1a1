"""Issue 28 at the command level: one run per output, no litter a rerun keeps, workers that die
with their parent, one line for bad input."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import io
import json
import os
import pickle
import re
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from gt_builder.runner import run_build
from guide_bench.cli import main
from guide_bench.core.outdir import LOCK_NAME, OutDirInUse
from tests.build_gt_helpers import P, small_dataset, tree_bytes
from tests.outdir_helpers import REPO, held


def build(samples, out, **kw):
    kw.setdefault("workers", 1)
    return run_build(samples, out, split="val", source="infos", protocol=P, progress=False, **kw)


# ------------------------------------------------------------------------ one run per output


def test_build_gt_refused_while_another_run_owns_out(tmp_path, capsys):
    samples, occ3d, infos = small_dataset(tmp_path / "data")
    out = tmp_path / "gt"
    with held(out, "build-gt") as holder:
        code = main(["build-gt", "--infos", str(infos), "--occ3d", str(occ3d), "--out", str(out),
                     "--no-progress", "--workers", "1"])
        err = capsys.readouterr().err.strip()
        assert code == 1 and "\n" not in err
        assert err.startswith(f"guide-bench build-gt: error: {out} is in use by `guide-bench build-gt` "
                              f"(pid {holder.pid}, since ")
        assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]  # nothing written
    assert build(samples, out).ok  # free again once the other run ends


def test_synth_refused_while_another_run_owns_out(tmp_path):
    from guide_bench import synth

    with held(tmp_path / "data", "synth"), pytest.raises(OutDirInUse, match="`guide-bench synth`"):
        synth.generate(tmp_path / "data", P, "tiny")


def test_predict_refused_while_another_run_writes_the_same_file(tmp_path, capsys):
    out = tmp_path / "preds.pkl"
    with held(out, "predict", "file") as holder:
        code = main(["predict", "--nusc", str(tmp_path), "--out", str(out), "--no-progress"])
        err = capsys.readouterr().err.strip()
    assert code == 1 and "\n" not in err
    assert f"{out.absolute()} is in use by `guide-bench predict` (pid {holder.pid}" in err


# ------------------------------------------------------------------------ stale temps


def test_build_gt_rerun_removes_the_temps_of_a_killed_run(tmp_path):
    samples, _, _ = small_dataset(tmp_path / "data")
    out = tmp_path / "gt"
    build(samples, out)
    want = tree_bytes(out)
    (out / ".gt_store_val.npz.k3j2x9.tmp").write_bytes(b"\0" * 4096)  # killed inside the store write
    kept = next(out.rglob("labels.npz"))  # a sample the rerun skips (its file is intact)
    (kept.parent / ".labels.npz.q1w2e3.tmp").write_bytes(b"half")
    again = build(samples, out)
    assert again.skipped == len(samples)
    assert tree_bytes(out) == want


def test_synth_rerun_removes_the_temps_of_a_killed_run(tmp_path):
    from guide_bench import synth

    out = tmp_path / "data"
    (out / "v1.0-trainval").mkdir(parents=True)
    (out / "v1.0-trainval" / ".sample.json.a1b2c3.tmp").write_text("[")
    (out / ".nuscenes_infos_val.pkl.a1b2c3.tmp").write_bytes(b"half")
    synth.generate(out, P, "tiny", sensor_files=False)
    assert not [p for p in out.rglob("*.tmp")]


def test_predict_rerun_removes_the_temps_of_a_killed_run(tmp_path, capsys):
    out = tmp_path / "preds.pkl"
    parts = tmp_path / "preds.pkl.parts"
    parts.mkdir()
    (parts / "scene-a.pkl").write_bytes(b"a finished part, kept for the resume")
    (parts / ".scene-b.pkl.x8y9z0.tmp").write_bytes(b"half")
    (tmp_path / ".preds.pkl.x8y9z0.tmp").write_bytes(b"half")
    # refused after the lock is taken (no data given), which is enough to sweep
    assert main(["predict", "--out", str(out), "--no-progress"]) == 1
    assert "give exactly one of --nusc" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["preds.pkl.parts", "scene-a.pkl"]


# ------------------------------------------------------------------------ workers and signals

# The real CLI in a child process; every sample takes SLOW_S seconds, so the run is mid-way when
# the test signals it (fork-started workers inherit the slowed function).
SLOW_CHILD = textwrap.dedent("""
    import sys, time
    import gt_builder.runner as runner
    real = runner.process_sample
    def slow(*a, **k):
        time.sleep(float(sys.argv[1]))
        return real(*a, **k)
    runner.process_sample = slow
    from guide_bench.cli import main
    raise SystemExit(main(sys.argv[2:]))
""")


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _start_slow_build(tmp_path, slow_s: float):
    samples, occ3d, infos = small_dataset(tmp_path / "data", n_samples=8)
    out = tmp_path / "gt"
    args = ["build-gt", "--infos", str(infos), "--occ3d", str(occ3d), "--out", str(out), "--workers", "2",
            "--no-progress"]
    child = subprocess.Popen([sys.executable, "-c", SLOW_CHILD, str(slow_s), *args], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ, NUMBA_NUM_THREADS="1"))
    deadline = time.monotonic() + 60
    while len(workers := _children(child.pid)) < 2:  # the pool's two workers
        assert child.poll() is None, child.communicate()
        assert time.monotonic() < deadline, "build-gt started no workers in 60 s"
        time.sleep(0.05)
    return child, workers, out, samples


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_with_a_killed_parent(tmp_path):
    child, workers, _, _ = _start_slow_build(tmp_path, slow_s=60)
    try:
        time.sleep(0.5)  # the workers are inside a sample now
        child.kill()
        _, err = child.communicate(timeout=10)
        deadline = time.monotonic() + 5
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers), "workers outlived their killed parent"
        assert "Traceback" not in err
    finally:
        for w in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(w, signal.SIGKILL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_stops_like_ctrl_c_and_the_rerun_resumes(tmp_path):
    child, workers, out, samples = _start_slow_build(tmp_path, slow_s=0.3)
    try:
        deadline = time.monotonic() + 60
        while len(list(out.glob("*/*/labels.npz"))) < 2:
            assert child.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=20)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 143, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and re.fullmatch(
        r"guide-bench build-gt: interrupted after \d of 8 samples; rerun to resume", lines[0]), err
    time.sleep(0.5)
    assert not any(_alive(w) for w in workers)
    assert not (out / LOCK_NAME).exists() and not list(out.rglob("*.tmp"))
    again = build(samples, out)
    assert again.ok and again.skipped >= 2
    ref = build(samples, tmp_path / "ref")
    assert ref.ok and tree_bytes(out) == tree_bytes(tmp_path / "ref")


# ------------------------------------------------------------------------ bad input: one line


def corrupt_deflate(path: Path, member: str) -> None:
    """Make ``member``'s deflate stream invalid (first block type 3, which deflate reserves),
    keeping the zip's directory intact: reading it raises zlib.error, not BadZipFile."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    with open(path, "r+b") as f:
        f.seek(info.header_offset + 26)
        name_len, extra_len = struct.unpack("<HH", f.read(4))
        f.seek(info.header_offset + 30 + name_len + extra_len)
        f.write(b"\x07")


def test_corrupt_deflate_in_labels_fails_that_sample_only(tmp_path):
    samples, _, _ = small_dataset(tmp_path / "data")
    victim = samples[1]
    corrupt_deflate(Path(victim.labels_path), "semantics.npy")
    with pytest.raises(zlib.error):  # what the readers met before
        np.load(victim.labels_path)["semantics"]
    summary = build(samples, tmp_path / "gt", workers=2)
    assert [t for t, _ in summary.failed] == [victim.token] and summary.built == len(samples) - 1
    msg = summary.failed[0][1]
    assert msg.startswith(f"{victim.labels_path} (sample {victim.token}): corrupt labels.npz (")
    assert "\n" not in msg and summary.store is None


def test_corrupt_deflate_in_an_output_labels_is_rebuilt(tmp_path):
    samples, _, _ = small_dataset(tmp_path / "data")
    build(samples, tmp_path / "gt")
    want = tree_bytes(tmp_path / "gt")
    corrupt_deflate(next((tmp_path / "gt").rglob("labels.npz")), "instances.npy")
    again = build(samples, tmp_path / "gt")
    assert again.ok and again.built == 1
    assert tree_bytes(tmp_path / "gt") == want


def test_gt_store_with_corrupt_deflate_or_list_meta_named_in_one_line(tmp_path):
    from guide_bench.formats.gt_store import read_gt_store

    samples, _, _ = small_dataset(tmp_path / "data")
    store = build(samples, tmp_path / "gt").store
    bad = tmp_path / "bad.npz"
    bad.write_bytes(store.read_bytes())
    corrupt_deflate(bad, "vox_index.npy")
    with pytest.raises(ValueError, match=rf"^{re.escape(str(bad))}: corrupt GT store \(Error -3"):
        read_gt_store(bad)
    listed = tmp_path / "list_meta.npz"
    with zipfile.ZipFile(store) as src, zipfile.ZipFile(listed, "w") as dst:
        for info in src.infolist():
            dst.writestr(info, b"[1, 2]" if info.filename == "meta.json" else src.read(info))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(listed))}: GT store member meta.json holds a "
                                         r"list, expected an object$"):
        read_gt_store(listed)


@pytest.fixture(scope="module")
def tiny_tables(tmp_path_factory):
    from guide_bench import synth

    root = tmp_path_factory.mktemp("tiny_tables")
    synth.generate(root, P, "tiny", sensor_files=False)
    return root


def _broken_tables(tiny_tables, tmp_path, edit) -> Path:
    """A copy of the tiny tables (labels and maps linked, not copied) with ``edit(table_dir)`` applied."""
    root = tmp_path / "nusc"
    shutil.copytree(tiny_tables / "v1.0-trainval", root / "v1.0-trainval")
    for linked in ("gts", "maps"):
        (root / linked).symlink_to(tiny_tables / linked)
    edit(root / "v1.0-trainval")
    return root


def _edit_table(name, fn):
    def edit(table_dir):
        path = table_dir / f"{name}.json"
        path.write_text(json.dumps(fn(json.loads(path.read_text()))))
    return edit


def _drop_translation(recs):
    del recs[3]["translation"]
    return recs


def _dangling_instance(recs):
    recs[3]["instance_token"] = "f" * 32
    return recs


def _duplicate_annotation(recs):
    dup = dict(recs[3], translation=[x + 1.0 for x in recs[3]["translation"]])
    return [*recs, dup]


def _truncate(table_dir):
    path = table_dir / "sample_annotation.json"
    path.write_bytes(path.read_bytes()[: 5000])


BROKEN_TABLES = {
    "no translation": (_edit_table("sample_annotation", _drop_translation),
                       r"sample_annotation\.json: record 3 \(token '\w+', sample '\w+'\): lacks field\(s\) "
                       r"\['translation'\]$"),
    "dangling instance": (_edit_table("sample_annotation", _dangling_instance),
                          r"sample_annotation\.json: record 3 \(token '\w+'\): field instance_token "
                          r"'f{32}' names no record of instance\.json$"),
    "duplicated token": (_edit_table("sample_annotation", _duplicate_annotation),
                         r"sample_annotation\.json: token '\w+' is used by more than one record$"),
    "truncated": (_truncate, r"sample_annotation\.json: not valid JSON, truncated or damaged\? \("),
}


@pytest.mark.parametrize("case", sorted(BROKEN_TABLES))
def test_broken_tables_refused_in_one_line_by_build_gt_and_score(tiny_tables, tmp_path, capsys, case):
    from metrics.nusc_eval import load_nusc

    edit, pattern = BROKEN_TABLES[case]
    root = _broken_tables(tiny_tables, tmp_path, edit)
    code = main(["build-gt", "--nusc", str(root), "--occ3d", str(root / "gts"), "--out", str(tmp_path / "gt"),
                 "--no-progress", "--workers", "1"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "\n" not in err, err
    assert err.startswith(f"guide-bench build-gt: error: {root / 'v1.0-trainval'}"), err
    assert re.search(pattern, err), err
    with pytest.raises(ValueError, match=pattern):  # what score --nusc reads the tables with
        load_nusc(root, "v1.0-trainval")


# ------------------------------------------------------------------------ bad input: silent acceptance


def test_camera_image_of_the_wrong_size_refused(tmp_path):
    from PIL import Image

    from guide_bench import synth
    from guide_bench.model import data

    synth.generate(tmp_path, P, "tiny")  # 320 x 180 images
    recs = data.records_from_nusc(tmp_path, "v1.0-trainval", "val")
    cam = recs[2].cams[4]
    assert cam.size == (320, 180)
    data.load_frame(recs[2], (256, 128))  # the right size loads
    Image.new("RGB", (640, 360)).save(cam.path)  # e.g. replaced by a full-size image
    with pytest.raises(ValueError) as e:
        data.load_frame(recs[2], (256, 128))
    assert str(e.value) == (f"{cam.path}: camera image of sample {recs[2].token} ({data.CAMERAS[4]}) is "
                            "640x360 pixels, its sample_data (and intrinsic) 320x180")


def test_synthetic_tokens_differ_between_presets_and_seeds(tmp_path, monkeypatch):
    from guide_bench import synth
    from guide_bench.synth import dataset

    # a preset identical to tiny but for its name: same scene names, same seed
    monkeypatch.setitem(dataset.PRESETS, "tiny2", dataclasses.replace(dataset.PRESETS["tiny"], name="tiny2"))

    def tokens(out, preset, seed):
        synth.generate(out, P, preset, seed=seed, sensor_files=False)
        tables = out / "v1.0-trainval"
        return {r["token"] for t in ("sample", "scene", "sample_annotation", "instance")
                for r in json.loads((tables / f"{t}.json").read_text())}

    a = tokens(tmp_path / "a", "tiny", 0)
    assert tokens(tmp_path / "a_again", "tiny", 0) == a  # same preset and seed: the same tokens
    assert not a & tokens(tmp_path / "b", "tiny2", 0)
    assert not a & tokens(tmp_path / "c", "tiny", 1)


def test_dataset_fingerprint_written_by_build_gt_and_baseline_and_checked(tiny_tables, tmp_path):
    from guide_bench.baseline import write_baseline
    from guide_bench.formats.dataset_id import check_same_dataset, tables_fingerprint
    from guide_bench.formats.gt_store import read_gt_store
    from guide_bench.formats.predictions import read_predictions

    assert main(["build-gt", "--nusc", str(tiny_tables), "--occ3d", str(tiny_tables / "gts"),
                 "--out", str(tmp_path / "gt"), "--no-progress", "--workers", "1"]) == 0
    store = read_gt_store(tmp_path / "gt")
    fp = tables_fingerprint(tiny_tables, "v1.0-trainval")
    assert store.meta["dataset"] == fp and fp["n_samples"] == 12
    write_baseline(store, tmp_path / "base.pkl", P)
    preds = read_predictions(tmp_path / "base.pkl", P)
    assert preds.meta["dataset"] == fp
    assert check_same_dataset(store.meta, preds.meta, "gt", "preds") is True
    other = {**preds.meta, "dataset": {**fp, "n_samples": 200, "sha256": "0" * 64}}
    with pytest.raises(ValueError) as e:
        check_same_dataset(store.meta, other, str(tmp_path / "gt"), "p.pkl")
    assert str(e.value) == (f"p.pkl: made from another dataset (v1.0-trainval, 200 samples, sha256 "
                            f"000000000000) than the GT store {tmp_path / 'gt'} (v1.0-trainval, 12 samples, "
                            f"sha256 {fp['sha256'][:12]}); score predictions against the GT of their dataset")
    # a file without a fingerprint (from infos, or an older toolkit) is not checked
    assert check_same_dataset(store.meta, {"format": "guide-bench-preds"}, "gt", "p") is False


def test_fingerprint_is_that_of_the_whole_tables(tmp_path):
    from guide_bench.formats.dataset_id import tables_fingerprint

    tables = tmp_path / "v"
    tables.mkdir()
    rows = [{"token": "b", "timestamp": 2, "scene_token": "s"},
            {"token": "a", "timestamp": 1, "scene_token": "s"}]
    (tables / "sample.json").write_text(json.dumps(rows))
    want = hashlib.sha256(b"a 1 s\nb 2 s").hexdigest()  # sorted lines: token timestamp scene_token
    assert tables_fingerprint(tmp_path, "v") == {"version": "v", "n_samples": 2, "sha256": want}
    (tables / "sample.json").write_text(json.dumps(rows[::-1]))  # record order does not matter
    assert tables_fingerprint(tmp_path, "v")["sha256"] == want
    (tables / "sample.json").write_text(json.dumps(rows[:1]))
    assert tables_fingerprint(tmp_path, "v")["sha256"] != want


def test_predict_writes_the_fingerprint_and_merge_keeps_or_refuses_it(tmp_path, monkeypatch, capsys):
    pytest.importorskip("torch")
    from guide_bench import synth
    from guide_bench.formats.dataset_id import tables_fingerprint
    from guide_bench.formats.predictions import PredictionWriter, read_predictions
    from guide_bench.model import runner

    def fake_scene(model, records, sinks, *a, **k):  # the model's forward pass is not the point here
        for rec in records:
            for writer, _ in sinks:
                writer.add(rec.token, [], [], [])

    synth.generate(tmp_path / "data", P, "tiny")
    monkeypatch.setattr(runner, "predict_scene", fake_scene)
    kw = dict(nusc=tmp_path / "data", split="val", progress=False, config="tiny", protocol=P)
    runner.predict(out=tmp_path / "a.pkl", shard=(0, 2), **kw)
    runner.predict(out=tmp_path / "b.pkl", shard=(1, 2), **kw)
    fp = tables_fingerprint(tmp_path / "data", "v1.0-trainval")
    assert read_predictions(tmp_path / "a.pkl", P).meta["dataset"] == fp
    assert main(["predict", "--merge", str(tmp_path / "a.pkl"), str(tmp_path / "b.pkl"),
                 "--out", str(tmp_path / "m.pkl")]) == 0
    assert read_predictions(tmp_path / "m.pkl", P).meta["dataset"] == fp
    b = read_predictions(tmp_path / "b.pkl", P)
    other = {**fp, "sha256": "1"}
    w = PredictionWriter(tmp_path / "c.pkl", P, meta={"model": b.meta["model"], "dataset": other})
    w.add_entries(b.results)
    w.write()
    capsys.readouterr()
    assert main(["predict", "--merge", str(tmp_path / "a.pkl"), str(tmp_path / "c.pkl"),
                 "--out", str(tmp_path / "m2.pkl")]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"{tmp_path / 'c.pkl'}: made from another dataset" in err


# ------------------------------------------------------------------------ one line naming the place


@pytest.mark.parametrize("bad", ["nan", "zero quaternion"])
def test_splat_errors_name_the_file_and_the_sample(tmp_path, capsys, bad):
    from guide_bench.formats.gt_store import write_gt_store
    from tests.metrics_helpers import V, block, make_store
    from tests.test_splat_score import per_voxel_gaussians, write_preds

    car = block(100, 104, 100, 102, 2, 4)
    write_gt_store(tmp_path / "gt_store_t.npz", make_store([{"gts": [(0, car)], "cam": np.ones(V, bool)}]))
    g = per_voxel_gaussians(car)
    if bad == "nan":
        g["means"][0, 1, 0] = np.nan
    else:
        g["rotations"][0, 1] = 0.0
    preds = write_preds(tmp_path / "p.pkl", {"tok0000": {"labels": [0], "scores": [0.9], "gaussians": g}})
    code = main(["score", str(preds), "--gt", str(tmp_path), "--out", str(tmp_path / "o"), "--splat", "exact",
                 "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "\n" not in err, err
    want = f"guide-bench score: error: {preds}: sample tok0000: splat: instance 0, Gaussian 1"
    assert err.startswith(want), err


def test_py2_pickle_with_non_ascii_bytes_named(tmp_path):
    from guide_bench.core.safe_pickle import safe_load

    path = tmp_path / "infos_py2.pkl"
    path.write_bytes(b"\x80\x02U\x01\xe9q\x00.")  # protocol 2: SHORT_BINSTRING "\xe9" (a py2 str)
    with pytest.raises(UnicodeDecodeError):  # what pickle itself says, naming nothing
        pickle.loads(path.read_bytes())
    with pytest.raises(ValueError) as e:
        safe_load(path)
    want = f"{path}: not a readable pickle (a Python 2 string holds non-ASCII bytes: "
    assert str(e.value).startswith(want)
    assert str(e.value).endswith("save the file again with Python 3")


# ------------------------------------------------------------------------ same inputs, same bytes

TRACKING_CHILD = textwrap.dedent("""
    import json, sys
    from guide_bench.core.protocol import load_protocol
    from metrics.nusc_eval import devkit_bars, load_nusc, run_tracking_eval
    p = load_protocol()
    with devkit_bars(False):
        r = run_tracking_eval(load_nusc(sys.argv[1], "v1.0-trainval"), sys.argv[2], "val", sys.argv[3], p)
    print(json.dumps(r, sort_keys=True))
""")


def test_tracking_bytes_do_not_depend_on_string_hashing(tmp_path, monkeypatch):
    """The devkit gathers the scenes in a set: with 8 scenes, two hash seeds walk them in other
    orders (seeds 1 and 2 do), which changed per-class MOTP / AMOTP in the last digits."""
    from guide_bench import synth
    from guide_bench.baseline import write_baseline
    from guide_bench.core.protocol import load_protocol
    from guide_bench.formats.gt_store import read_gt_store
    from guide_bench.formats.predictions import read_predictions
    from guide_bench.synth import dataset
    from metrics.nusc_eval import load_nusc
    from metrics.nusc_results import build_results, split_samples, write_results

    eight = dataclasses.replace(dataset.PRESETS["tiny"], name="eight", n_val=8, samples_per_scene=4,
                                showcase_first=False)
    monkeypatch.setitem(dataset.PRESETS, "eight", eight)
    data = tmp_path / "data"
    synth.generate(data, load_protocol(), "eight", sensor_files=False)
    assert main(["build-gt", "--nusc", str(data), "--occ3d", str(data / "gts"), "--out", str(tmp_path / "gt"),
                 "--no-progress", "--workers", "1"]) == 0
    write_baseline(read_gt_store(tmp_path / "gt"), tmp_path / "base.pkl", load_protocol())
    preds = read_predictions(tmp_path / "base.pkl", load_protocol())
    samples = split_samples(load_nusc(data, "v1.0-trainval"), "val")
    tracking_json = tmp_path / "results_nusc_tracking.json"
    write_results(tracking_json, build_results({t: preds.detections(t) for t in preds.tokens}, samples,
                                               "tracking", load_protocol()))
    outs = []
    for seed in ("1", "2"):
        run = subprocess.run([sys.executable, "-c", TRACKING_CHILD, str(data), str(tracking_json),
                              str(tmp_path / f"out{seed}")], cwd=REPO, capture_output=True, text=True,
                             env=dict(os.environ, PYTHONHASHSEED=seed), timeout=300)
        assert run.returncode == 0, run.stderr
        outs.append(run.stdout)
    assert json.loads(outs[0])["per_class"]["car"]["MOTP"] > 0  # per-class values are compared too
    assert outs[0] == outs[1]


# ------------------------------------------------------------------------ crash consistency

# build-gt in a child that SIGKILLs itself inside its N-th zip member write (labels.npz members
# first, 4 per sample, then the GT store's): a kill inside a labels write, inside the final store
# write, or between them.
KILL_CHILD = textwrap.dedent("""
    import os, signal, sys
    from guide_bench.core import fileio
    from guide_bench.formats import gt_store
    real, n = fileio.zip_add_array, [0]
    def dying(zf, name, arr, *a, **k):
        n[0] += 1
        if n[0] == int(sys.argv[1]):
            zf.fp.write(b"half a member")  # some bytes of it reach the temp file
            os.kill(os.getpid(), signal.SIGKILL)
        return real(zf, name, arr, *a, **k)
    fileio.zip_add_array = gt_store.zip_add_array = dying
    from guide_bench.cli import main
    raise SystemExit(main(sys.argv[2:]))
""")


@pytest.mark.parametrize("kill_at", [3, 10, 21, 30])  # labels of samples 1 and 3, store start, store end
def test_build_gt_killed_anywhere_reruns_to_the_same_bytes(tmp_path, kill_at):
    _, occ3d, infos = small_dataset(tmp_path / "data")
    ref, out = tmp_path / "ref", tmp_path / "gt"
    args = ["build-gt", "--infos", str(infos), "--occ3d", str(occ3d), "--out", str(out), "--workers", "1",
            "--no-progress"]
    assert main([*args[:-4], str(ref), *args[-3:]]) == 0  # the uninterrupted run
    killed = subprocess.run([sys.executable, "-c", KILL_CHILD, str(kill_at), *args], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert killed.returncode == -signal.SIGKILL, killed.stderr
    left = tree_bytes(out)
    assert any(k.endswith(".tmp") for k in left) and LOCK_NAME in left  # what a kill leaves
    assert main(args) == 0
    assert tree_bytes(out) == tree_bytes(ref)  # no temp, no lock, the same bytes


def test_synth_sigterm_stops_its_spawn_workers_and_resumes(tmp_path):
    from guide_bench import synth
    from guide_bench.synth.dataset import PARTS_DIR

    ref, out = tmp_path / "ref", tmp_path / "out"
    synth.generate(ref, P, "tiny", sensor_files=False)
    cmd = ["synth", "--out", str(out), "--preset", "tiny", "--no-sensor-files", "--workers", "2",
           "--no-progress"]
    child = subprocess.Popen([sys.executable, "-m", "guide_bench", *cmd], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ, NUMBA_NUM_THREADS="1"))
    try:
        deadline = time.monotonic() + 120
        while len(workers := _children(child.pid)) < 2:  # the resource tracker and the pool's workers
            assert child.poll() is None and time.monotonic() < deadline, child.communicate()
            time.sleep(0.05)
        time.sleep(1.0)
        child.send_signal(signal.SIGTERM)
        _, err = child.communicate(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 143, err
    assert err.strip().splitlines()[-1].startswith("guide-bench synth: interrupted after "), err
    assert "Traceback" not in err
    parts = sorted((out / PARTS_DIR).glob("*.pkl")) if (out / PARTS_DIR).exists() else []
    time.sleep(3.0)  # a worker that outlived its parent would write its part now
    assert not any(_alive(w) for w in workers)
    assert (sorted((out / PARTS_DIR).glob("*.pkl")) if (out / PARTS_DIR).exists() else []) == parts
    synth.generate(out, P, "tiny", sensor_files=False)
    assert tree_bytes(out) == tree_bytes(ref)


# ------------------------------------------------------------------------ disk full


class _FullDisk(io.RawIOBase):
    """A file on a full device: every write fails with ENOSPC."""

    def writable(self):
        return True

    def write(self, b):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_disk_full_keeps_the_old_file_and_says_so_in_one_line(tmp_path, monkeypatch, capsys):
    from guide_bench.core import fileio

    samples, occ3d, infos = small_dataset(tmp_path / "data")
    args = ["build-gt", "--infos", str(infos), "--occ3d", str(occ3d), "--out", str(tmp_path / "gt"),
            "--workers", "1", "--no-progress"]
    assert main(args) == 0
    want = tree_bytes(tmp_path / "gt")
    (next((tmp_path / "gt").rglob("labels.npz"))).unlink()  # the rerun has something to write
    class FullOs:  # fileio's ``os``, whose fdopen opens a file on a full device
        def __getattr__(self, name):
            return getattr(os, name)

        @staticmethod
        def fdopen(fd, mode="r", *a, **k):
            os.close(fd)
            raw = io.BufferedWriter(_FullDisk())
            return raw if "b" in mode else io.TextIOWrapper(raw)

    monkeypatch.setattr(fileio, "os", FullOs())
    capsys.readouterr()
    assert main(args) == 1
    out = capsys.readouterr().out
    assert "failed 1" in out and "No space left on device while writing it (the file is unchanged)" in out
    monkeypatch.undo()
    assert main(args) == 0
    assert tree_bytes(tmp_path / "gt") == want  # nothing left behind, the rerun completes
    store = tmp_path / "gt" / "gt_store_val.npz"
    old = store.read_bytes()
    monkeypatch.setattr(fileio, "os", FullOs())
    with pytest.raises(fileio.DiskFull) as e:
        fileio.write_npz(store, {"a": np.zeros(3)})
    assert str(e.value) == (f"{store}: No space left on device while writing it (the file is unchanged); "
                            "free some space and rerun")
    assert store.read_bytes() == old and not list(store.parent.glob("*.tmp"))


@pytest.mark.parametrize("command", ["report", "ceiling", "demo"])
def test_report_ceiling_and_demo_refused_while_another_run_owns_out(tmp_path, capsys, command):
    out = tmp_path / "out"
    argv = {"report": ["report", str(tmp_path), "--out", str(out)],
            "ceiling": ["ceiling", "--gt", str(tmp_path / "missing.npz"), "--out", str(out)],
            "demo": ["demo", "--preset", "tiny", "--out", str(out)]}[command]
    if command == "ceiling":  # it reads the store before it writes: give it one
        from guide_bench.formats.gt_store import write_gt_store
        from tests.metrics_helpers import V, block, make_store

        write_gt_store(tmp_path / "missing.npz", make_store([{"gts": [(0, block(1, 2, 1, 2, 1, 2))],
                                                             "cam": np.ones(V, bool)}]))
    with held(out, command) as holder:
        assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"is in use by `guide-bench {command}` (pid {holder.pid}" in err


# the watchdog used where PR_SET_PDEATHSIG is missing: the child pretends not to be Linux
WATCHDOG_CHILD = textwrap.dedent("""
    import os, sys, time
    sys.platform = "darwin"
    from guide_bench.core.interrupt import worker_pool
    def pid_then_sleep(_):
        time.sleep(60)
    with worker_pool(2) as pool:
        pool.map_async(pid_then_sleep, range(2))
        time.sleep(60)
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_watchdog_ends_workers_of_a_killed_parent_without_prctl(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", WATCHDOG_CHILD], cwd=REPO, stderr=subprocess.PIPE,
                             text=True)
    deadline = time.monotonic() + 60
    while len(workers := _children(child.pid)) < 2:
        assert child.poll() is None and time.monotonic() < deadline, child.communicate()
        time.sleep(0.05)
    time.sleep(0.5)
    child.kill()
    _, err = child.communicate(timeout=10)
    deadline = time.monotonic() + 5
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        assert not any(_alive(w) for w in workers), "workers outlived their killed parent"
        assert "Traceback" not in err
    finally:
        for w in workers:
            with contextlib.suppress(ProcessLookupError):
                os.kill(w, signal.SIGKILL)


# build-gt whose worker on the third sample is killed (as the out-of-memory killer would)
OOM_CHILD = textwrap.dedent("""
    import os, signal, sys
    import gt_builder.runner as runner
    real = runner.process_sample
    def dies_on_third(sample, *a, **k):
        if sample.token == "tok02":
            os.kill(os.getpid(), signal.SIGKILL)
        return real(sample, *a, **k)
    runner.process_sample = dies_on_third
    from guide_bench.cli import main
    raise SystemExit(main(sys.argv[1:]))
""")


def test_a_killed_worker_stops_the_run_with_one_line_instead_of_a_hang(tmp_path):
    samples, occ3d, infos = small_dataset(tmp_path / "data", n_samples=8)
    out = tmp_path / "gt"
    args = ["build-gt", "--infos", str(infos), "--occ3d", str(occ3d), "--out", str(out), "--workers", "2",
            "--no-progress"]
    run = subprocess.run([sys.executable, "-c", OOM_CHILD, *args], cwd=REPO, capture_output=True, text=True,
                         timeout=60, env=dict(os.environ, NUMBA_NUM_THREADS="1"))
    assert run.returncode == 1, run.stderr
    assert run.stderr.strip().splitlines() == [
        "guide-bench build-gt: error: a worker process ended in the middle of its work (killed by SIGKILL); "
        "stopped, rerun the command"]
    assert not (out / LOCK_NAME).exists()
    assert build(samples, out).ok  # and the rerun completes


FORKED_SIGTERM = textwrap.dedent("""
    import os, signal, sys, time
    from guide_bench.core import interrupt
    with interrupt.sigterm_as_interrupt():
        pid = os.fork()
        if pid == 0:  # a worker just forked: the CLI's handler is still installed
            try:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)
            except BaseException as e:
                print("raised", type(e).__name__, file=sys.stderr)
                os._exit(3)
            os._exit(0)
        _, status = os.waitpid(pid, 0)
    print(os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGTERM)
""")


def test_a_worker_forked_under_the_clis_sigterm_handler_ends_quietly_on_sigterm():
    """A pool may terminate a worker it just forked before the worker's initializer reset the
    CLI's SIGTERM handler: the worker ends as by SIGTERM's default, not with a traceback."""
    run = subprocess.run([sys.executable, "-c", FORKED_SIGTERM], cwd=REPO, capture_output=True, text=True,
                         timeout=30)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "True" and run.stderr == ""
