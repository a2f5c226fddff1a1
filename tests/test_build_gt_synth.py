"""build-gt end to end on the synthetic `tiny` dataset: the devkit path equals the infos
path, the store agrees with the files it was built from, and the builder equals the plain
restatement of the released tool on real-looking samples."""

import numpy as np
import pytest

from benchmarks.reference.released_gt import reference_guide, reference_sparseocc
from gt_builder.loaders import load_devkit, load_infos
from gt_builder.runner import run_build
from guide_bench.core.protocol import load_protocol
from guide_bench.formats.gt_store import read_gt_store
from guide_bench.formats.occ3d import read_occ3d_labels
from tests.build_gt_helpers import P, tree_bytes

synth = pytest.importorskip("guide_bench.synth")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny")
    synth.generate(root, load_protocol(), "tiny", seed=0)
    return root


@pytest.fixture(scope="module")
def built(tiny, tmp_path_factory):
    out = {}
    for source in ("infos", "devkit"):
        if source == "infos":
            samples, _ = load_infos(tiny / "nuscenes_infos_val.pkl", tiny / "gts", P)
        else:
            samples = load_devkit(tiny, "v1.0-trainval", "val", tiny / "gts", P)
        d = tmp_path_factory.mktemp(source)
        summary = run_build(samples, d, split="val", source=source, protocol=P, workers=1, progress=False)
        assert summary.ok and summary.built == len(samples)
        out[source] = (samples, d)
    return out


def test_devkit_path_equals_infos_path(built):
    (s_inf, d_inf), (s_dev, d_dev) = built["infos"], built["devkit"]
    assert sorted(s.token for s in s_inf) == sorted(s.token for s in s_dev)
    a, b = tree_bytes(d_inf), tree_bytes(d_dev)
    a.pop("gt_store_val.npz"), b.pop("gt_store_val.npz")
    assert a == b  # every labels.npz identical, byte for byte
    sa, sb = read_gt_store(d_inf), read_gt_store(d_dev)
    for name in ("sample_token", "inst_id", "inst_label", "inst_ann_token", "vox_offsets", "vox_index",
                 "camera_bits", "fg_index", "fg_class", "inst_num_lidar_pts", "timestamp"):
        assert np.array_equal(getattr(sa, name), getattr(sb, name)), name
    assert np.allclose(sa.inst_box, sb.inst_box, atol=1e-9)
    assert (sa.meta["source"], sb.meta["source"]) == ("infos", "devkit")


def test_sparseocc_devkit_path_equals_infos_path(tiny, tmp_path):
    # The devkit path names boxes as the infos do (detection names), so sparseocc skips no car.
    dev = load_devkit(tiny, "v1.0-trainval", "val", tiny / "gts", P)
    inf, _ = load_infos(tiny / "nuscenes_infos_val.pkl", tiny / "gts", P)
    for samples, d in ((inf, tmp_path / "inf"), (dev, tmp_path / "dev")):
        assert run_build(samples, d, split="val", source="x", convention="sparseocc", workers=1,
                         progress=False, protocol=P).ok
    a, b = tree_bytes(tmp_path / "inf"), tree_bytes(tmp_path / "dev")
    assert sum(k.endswith("labels.npz") for k in a) == len(inf)
    a.pop("gt_store_val.npz"), b.pop("gt_store_val.npz")
    assert a == b


def test_store_agrees_with_the_written_files(built):
    samples, out = built["infos"]
    st = read_gt_store(out)
    by_token = {s.token: s for s in samples}
    assert st.n_samples == len(samples) and len(st.inst_label) > 0
    for k, token in enumerate(st.sample_token):
        s = by_token[token]
        z = np.load(out / s.scene_name / s.lidar_token / "labels.npz")
        inst, sem, cam = z["instances"].reshape(-1), z["semantics"].reshape(-1), z["mask_camera"].reshape(-1)
        inst = np.where(sem >= 17, -1, inst)
        present = set(np.unique(inst).tolist())
        want = [n for n, name in enumerate(s.names)
                if P.category_to_detection.get(name, name) in P.detection_classes
                and s.num_lidar_pts[n] > 0 and s.instance_inds[n] in present]
        sl = st.instances(k)
        assert list(st.inst_id[sl]) == [int(s.instance_inds[n]) for n in want]
        for n, i in zip(want, range(sl.start, sl.stop)):
            assert np.array_equal(st.voxels(i), np.flatnonzero((inst == s.instance_inds[n]) & (cam > 0)))
        assert np.array_equal(st.camera_mask(k), cam > 0)
        occ = read_occ3d_labels(s.labels_path, load_protocol()).semantics.reshape(-1)
        fg_idx, fg_cls = st.foreground(k)
        assert np.array_equal(fg_idx, np.flatnonzero((cam > 0) & (occ >= 1) & (occ <= 10)))
        assert np.array_equal(fg_cls, occ[fg_idx])


@pytest.mark.parametrize("k", [0, 7])
def test_builder_equals_released_restatement_on_synthetic_samples(built, k):
    from gt_builder.build import build_sample

    samples, _ = built["infos"]
    s = samples[k]
    labels = read_occ3d_labels(s.labels_path, load_protocol())
    ref_sem, ref_inst = reference_guide(s, labels.semantics, P)
    b = build_sample(s, labels, P)
    assert np.array_equal(b.instances, ref_inst) and np.array_equal(b.semantics, ref_sem)
    ref_sem, ref_inst = reference_sparseocc(s, labels.semantics, P)
    b = build_sample(s, labels, P, "sparseocc")
    assert np.array_equal(b.instances, ref_inst) and np.array_equal(b.semantics, ref_sem)


def test_cli_devkit_path_with_two_workers(tiny, built, tmp_path, capsys):
    from guide_bench.cli import main

    out = tmp_path / "cli"
    assert main(["build-gt", "--nusc", str(tiny), "--version", "v1.0-trainval", "--occ3d", str(tiny / "gts"),
                 "--out", str(out), "--split", "val", "--workers", "2", "--no-progress"]) == 0
    assert "from devkit" in capsys.readouterr().out
    a, b = tree_bytes(out), tree_bytes(built["devkit"][1])
    a.pop("gt_store_val.npz"), b.pop("gt_store_val.npz")
    assert a == b  # CLI with 2 workers == library with 1
    sa, sb = read_gt_store(out), read_gt_store(built["devkit"][1])
    assert sa.meta["inputs"] == {"version": "v1.0-trainval"} and sb.meta["inputs"] == {}
    for k in ("vox_index", "inst_box", "camera_bits"):
        assert np.array_equal(getattr(sa, k), getattr(sb, k)), k
