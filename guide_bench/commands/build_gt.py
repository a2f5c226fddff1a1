"""``guide-bench build-gt``: instance occupancy GT from Occ3D labels and nuScenes boxes."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from guide_bench.commands.arguments import at_least
from guide_bench.core.errors import UserError
from guide_bench.core.protocol import DEFAULT_PROTOCOL

HELP = "build instance occupancy GT (GUIDE or SparseOcc convention) and the compact GT store"
DESCRIPTION = """\
Build instance occupancy ground truth from Occ3D labels and nuScenes boxes (docs/protocol.md
section 2), and the compact GT store scoring reads.

Boxes come either from the nuScenes tables through nuscenes-devkit:
    guide-bench build-gt --nusc DIR --version v1.0-trainval --occ3d DIR/gts --out OUT --split val
or from an mmdet3d / GUIDE infos pickle (read with a restricted unpickler):
    guide-bench build-gt --infos nuscenes_infos_val.pkl --occ3d DIR/gts --out OUT

Writes OUT/<scene>/<lidar_token>/labels.npz (guide; sparseocc: <sample_token>) with semantics,
instances, mask_lidar, mask_camera, and OUT/gt_store_<split>.npz. Re-running resumes: finished
samples are checked and kept. See docs/build_gt.md.
"""

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_argument_group("boxes (one of)")
    src.add_argument("--nusc", metavar="DIR", help="nuScenes dataroot holding the VERSION tables")
    src.add_argument("--infos", metavar="PKL", help="mmdet3d / GUIDE infos pickle of one split")
    p.add_argument("--version", default="v1.0-trainval",
                   help="nuScenes version with --nusc (default %(default)s)")
    p.add_argument("--occ3d", required=True, metavar="DIR",
                   help="Occ3D gts directory: <scene>/<token>/labels.npz")
    p.add_argument("--out", required=True, metavar="OUT", help="output directory")
    p.add_argument("--convention", choices=("guide", "sparseocc"), default="guide",
                   help="guide: the released GUIDE tool (default); sparseocc: SparseOcc's gen_instance_info")
    p.add_argument("--split", default=None,
                   help="val | train | all with --nusc (default val); with --infos only names the store "
                   "(default: from the file name, e.g. nuscenes_infos_val.pkl -> val)")
    p.add_argument("--pass2-rule", choices=("last", "nearest"), default=None,
                   help="guide convention, pass 2: last box wins (the released behaviour, protocol "
                   "default) or nearest box centre")
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, help="protocol config name or JSON path")
    p.add_argument("--workers", type=at_least(1), default=None,
                   help="parallel processes (default: all cores)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=None,
                   help="run the scenes on a Dask cluster: tcp://HOST:PORT, a scheduler file .json, "
                   "or local:N worker processes (docs/cluster.md)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args) -> int:
    from guide_bench.core.outdir import own_out_dir
    from guide_bench.core.protocol import load_protocol

    if bool(args.nusc) == bool(args.infos):
        raise UserError("give exactly one of --nusc DIR or --infos PKL")
    if args.scheduler is not None:
        from guide_bench.core.cluster import parse_scheduler

        parse_scheduler(args.scheduler)  # fail before reading the inputs
        if args.workers is not None:
            raise UserError("--workers is for local processes; with --scheduler the cluster's workers run")
    if args.convention == "sparseocc" and args.pass2_rule == "last":
        raise UserError("--pass2-rule last applies to the guide convention; "
                         "sparseocc uses the nearest centre")
    protocol = load_protocol(args.protocol)
    if not Path(args.occ3d).is_dir():  # checked before anything is read or written
        raise FileNotFoundError(f"--occ3d {args.occ3d}: directory does not exist")
    with own_out_dir(args.out, "build-gt"):  # a second run into OUT is refused before reading anything
        return _build(args, protocol)


def _build(args, protocol) -> int:
    from gt_builder.loaders import load_devkit, load_infos, split_from_infos_name
    from gt_builder.runner import run_build
    from guide_bench.core.fileio import sha256_file
    from guide_bench.formats.dataset_id import tables_fingerprint

    t0 = time.perf_counter()
    if args.nusc:
        split = args.split or "val"
        samples = load_devkit(args.nusc, args.version, split, args.occ3d, protocol)
        source, inputs = "devkit", {"version": args.version}
        dataset = tables_fingerprint(args.nusc, args.version)
    else:
        split = args.split or split_from_infos_name(args.infos)
        samples, _ = load_infos(args.infos, args.occ3d, protocol)
        source, inputs = "infos", {"infos_sha256": sha256_file(args.infos)}
        dataset = None  # an infos pickle holds one split, not the tables
    if samples and not any(Path(s.labels_path).is_file() for s in samples):
        raise FileNotFoundError(f"--occ3d {args.occ3d}: holds no labels of the {len(samples)} samples of "
                                f"split {split!r} (expected <scene>/<token>/labels.npz)")
    print(f"build-gt: {len(samples)} samples of split {split!r} from {source}, convention {args.convention}")
    summary = run_build(
        samples, args.out, split=split, source=source, convention=args.convention,
        pass2_rule=None if args.convention == "sparseocc" else args.pass2_rule, protocol=protocol,
        workers=args.workers, progress=not args.no_progress, inputs=inputs, scheduler=args.scheduler,
        dataset=dataset,
    )
    print(summary.format())
    print(f"build-gt: {time.perf_counter() - t0:.1f} s")
    return 0 if summary.ok else 1
