"""The walk's accumulators -> the numbers of every family -> the run directory's contents.

Each family's block of metrics_summary.json is computed here from its statistics; the file
names and schemas are the run directory's (guide_bench/formats/run_dir.py).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from guide_bench.core.fileio import sha256_file
from guide_bench.evaluation.inputs import Inputs
from guide_bench.formats import run_dir

log = logging.getLogger(__name__)


@dataclass
class Evaluation:
    """What one evaluation computed. ``files``: run-directory file name -> its content (a dict
    for JSON files, a column dict for per_sample.csv); ``occupancy``/``stats``: the instance
    metrics' result and statistics (None without a GT store); ``notes``: lines for the user."""

    summary: dict
    files: dict
    occupancy: object | None = None
    stats: object | None = None
    bootstrap: dict | None = None
    notes: list[str] = field(default_factory=list)
    inputs: Inputs | None = None


def assemble(inputs: Inputs, accs: dict, workdir: Path, t0: float) -> Evaluation:
    """The Evaluation of a finished walk (``accs``: family name -> merged accumulator)."""
    from metrics.summary import build_details, build_summary

    o, protocol = inputs.options, inputs.protocol
    result = stats = boot = None
    files: dict = {}
    numbers = _analysis_numbers_beside(accs.get("analysis"), protocol)
    if "occupancy" in accs:
        from metrics import compute

        stats = accs["occupancy"].result()
        result = compute(stats, protocol)
        if o.bootstrap:
            from metrics.bootstrap import bootstrap

            boot = bootstrap(stats, protocol, o.bootstrap, o.seed, o.progress)
    summary = build_summary(result, protocol, _inputs_block(inputs), boot, n_samples=inputs.n_samples,
                            n_samples_without_predictions=inputs.n_missing)
    details = build_details(result, protocol, inputs.store.sample_token if inputs.store is not None else None,
                            n_samples=inputs.n_samples)
    files[run_dir.DETAILS] = details
    if result is not None and not o.fine:
        files[run_dir.STATS] = stats
    if "semantic" in accs:
        from metrics.occ3d_semantic import semantic_blocks

        summary["semantic"], details["semantic"] = semantic_blocks(accs["semantic"].result())
    if "panoptic" in accs:
        summary["panoptic"] = accs["panoptic"].result().compute()
        summary["panoptic"]["gt"] = str(inputs.panoptic_gt.resolve())
    if "analysis" in accs:
        from metrics.analysis_output import build_analysis

        analysis, nums = numbers.result()
        data, table = build_analysis(stats, analysis, protocol, inputs.store.sample_token, nums)
        files[run_dir.ANALYSIS] = data
        files[run_dir.PER_SAMPLE] = table
    if o.nusc is not None:
        summary.update(_devkit(inputs, accs.get("boxes"), workdir))
    if "ray" in accs:
        from metrics.ray_eval import ray_block

        summary["ray"] = ray_block(accs["ray"], inputs.ray_kind)
    summary["eval_time_s"] = round(time.perf_counter() - t0, 3)
    files[run_dir.SUMMARY] = summary
    return Evaluation(summary, files, result, stats, boot, list(inputs.notes), inputs)


def _analysis_numbers_beside(acc, protocol):
    """The analysis' error and property breakdowns on their own thread while the occupancy numbers
    are computed (numpy's sorts and reductions release the GIL); ``.result()`` -> (stats, numbers)."""
    from concurrent.futures import ThreadPoolExecutor

    from metrics.analysis_output import analysis_numbers

    def work():
        a = acc.result()
        return a, analysis_numbers(a, protocol, parallel=True)

    if acc is None:
        return None
    pool = ThreadPoolExecutor(1, thread_name_prefix="analysis")
    future = pool.submit(work)
    pool.shutdown(wait=False)  # the thread ends with the work; the future keeps its result
    return future


def _inputs_block(inputs: Inputs) -> dict:
    """The summary's ``inputs``: every file the numbers depend on, with its sha256."""
    o, preds = inputs.options, inputs.preds
    block = {"predictions": {"path": str(Path(o.preds).resolve()), "sha256": inputs.hashes.get("predictions"),
                             "source": preds.source if preds is not None else "semantic grids"}}
    if preds is not None and preds.model_label:
        block["predictions"]["model"] = preds.meta["model"]
    if inputs.store_path is not None:
        block["gt_store"] = {"path": str(inputs.store_path.resolve()), "sha256": inputs.hashes["gt_store"]}
    if o.infos is not None:
        block["infos"] = {"path": str(Path(o.infos).resolve()), "sha256": sha256_file(o.infos)}
    if o.nusc is not None:
        n = o.nusc
        block["nusc"] = {"dataroot": str(Path(n.dataroot).resolve()), "version": n.version, "split": n.split}
        for key, path in (("detection_json", n.detection_json), ("tracking_json", n.tracking_json)):
            if path is not None:
                block["nusc"][key] = {"path": str(Path(path).resolve()), "sha256": sha256_file(path)}
    if o.occ3d is not None:
        tree = inputs.occ3d
        names = [tree.path(s, t).relative_to(tree.root) for s, t in tree.samples]
        block["occ3d"] = {"path": str(Path(o.occ3d).resolve()), "mask": o.mask,
                          "listing_sha256": _listing_sha256(tree.root, names)}
    if inputs.semantic_preds is not None:
        sp = inputs.semantic_preds
        block["predictions"]["layout"] = sp.layout
        block["predictions"]["listing_sha256"] = _listing_sha256(sp.root, [sp.files[t].relative_to(sp.root)
                                                                          for t in sp.tokens])
    if "ray" in inputs.hashes:
        block["ray"] = inputs.hashes["ray"]
    return block


def _listing_sha256(root: Path, names: list[Path]) -> str:
    """A fingerprint of a directory of per-sample files: sha256 of each file's relative name, size
    and modification time, in sorted order (what tells two trees apart without reading them all
    twice; the files' bytes are read by the walk itself)."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(names):
        st = (root / name).stat()
        h.update(f"{name.as_posix()}\t{st.st_size}\t{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def _devkit(inputs: Inputs, boxes, workdir: Path) -> dict:
    """Detection and tracking through the devkit; its JSONs and output folders go to ``workdir``
    (this run's private directory: a concurrent run cannot read them)."""
    from metrics.nusc_eval import devkit_bars, evaluate_boxes

    n = inputs.options.nusc
    detections = boxes.result() if boxes is not None else None
    with devkit_bars(inputs.options.progress):
        return evaluate_boxes(detections, n.dataroot, n.version, n.split, workdir, inputs.protocol,
                              n.detection_json, n.tracking_json, nusc=inputs.nusc)


def write_files(directory: Path, ev, workdir: Path | None = None) -> None:
    """Write an Evaluation's ``files`` into ``directory`` (the run's staging directory), with what
    the devkit wrote into ``workdir`` (the boxes' results JSONs and its output folders)."""
    import shutil

    from metrics.analysis_output import write_per_sample_csv
    from metrics.stats_file import write_occupancy_stats
    from metrics.summary import write_json

    files, inputs = ev.files, ev.inputs
    sample_tokens = inputs.store.sample_token if inputs.store is not None else None
    stats_inputs = {"gt_store_sha256": inputs.hashes.get("gt_store"),
                    "predictions_sha256": inputs.hashes.get("predictions")}

    for name, content in files.items():
        if name == run_dir.PER_SAMPLE:
            write_per_sample_csv(directory / name, content)
        elif name == run_dir.STATS:
            write_occupancy_stats(directory / name, content, sample_tokens, stats_inputs)
        else:
            write_json(directory / name, content)
    for name in (*run_dir.NUSC_RESULTS, *run_dir.NUSC_DIRS) if workdir is not None else ():
        if (workdir / name).exists():
            shutil.move(workdir / name, directory / name)
