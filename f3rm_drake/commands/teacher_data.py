"""``f3rm-drake teacher-data``: make the ``sim-lseg`` training data set from scans of training scenes."""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from f3rm_drake.scan_path import DEFAULT_HEIGHT, DEFAULT_WIDTH


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from f3rm_drake.teachers.training.split import TRAIN_FAMILIES, TRAIN_SEED0

    parser.add_argument("--out", required=True, type=Path,
                        help="data set directory (manifest.json, shards/); resumes: finished shards are kept")
    parser.add_argument("--scenes", type=int, default=40,
                        help=f"training scenes per family (seeds from {TRAIN_SEED0}, disjoint from every "
                             "evaluation seed)")
    parser.add_argument("--first", type=int, default=0, help="index of the first training scene")
    parser.add_argument("--families", nargs="+", default=list(TRAIN_FAMILIES), help="scene families")
    parser.add_argument("--views", type=int, default=12, help="images per scan")
    parser.add_argument("--width", type=int, default=DEFAULT_WIDTH, help="scan image width (pixels)")
    parser.add_argument("--height", type=int, default=DEFAULT_HEIGHT, help="scan image height (pixels)")
    parser.add_argument("--from-scans", nargs="+", type=Path, default=None, metavar="SCAN",
                        help="make shards from these existing scans of training scenes instead of scanning")
    parser.add_argument("--randomise", action="store_true",
                        help="scene-level randomisation seeded by the scene seed: light direction, colour and "
                             "exposure, table and background colour (systems.world.random_look), camera height")
    parser.add_argument("--keep-scans", action="store_true", help="keep the scans in <out>/scans/")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from f3rm_drake.scenes import generate
    from f3rm_drake.teachers import get_spec
    from f3rm_drake.teachers.training.data import shard_done, write_manifest, write_shard
    from f3rm_drake.teachers.training.split import training_scenes

    prep = get_spec("sim-lseg").preprocessing
    args.out.mkdir(parents=True, exist_ok=True)
    if args.from_scans:
        jobs = [(p.name, p, None) for p in args.from_scans]
    else:
        if args.views < 1:
            raise ValueError(f"--views must be at least 1, got {args.views}")
        scenes = training_scenes(args.scenes, args.families, args.first)
        jobs = [(generate.scene_name(s["family"], s["seed"], s["num_distractors"], s["role"]), None, s)
                for s in scenes]
    todo = [j for j in jobs if not shard_done(args.out, j[0])]
    print(f"teacher data {args.out}: {len(jobs) - len(todo)} of {len(jobs)} shards already there")
    for name, scan_dir, scene in tqdm(todo, desc="teacher data", unit="scan", disable=args.no_progress):
        if scan_dir is not None:
            write_shard(scan_dir, args.out, prep, name)
        else:
            _scan_and_write(args, name, scene, prep)
        write_manifest(args.out, prep)
    manifest = write_manifest(args.out, prep)
    print(f"teacher data {args.out}: {len(manifest['shards'])} shards, {manifest['frames']} frames")
    return 0


#: Camera heights of a randomised scan: the scan path's pass heights plus a uniform offset in this range (m).
CAMERA_HEIGHT_OFFSET = (-0.05, 0.10)


def scene_randomisation(seed: int):
    """(``WorldLook``, ``ScanPathConfig``, record) of a randomised training scan, drawn from ``seed``."""
    import dataclasses

    import numpy as np

    from f3rm_drake.scan_path import ScanPathConfig
    from f3rm_drake.systems.world import random_look

    look = random_look(seed)
    offset = float(np.random.default_rng([seed, 0xCA3]).uniform(*CAMERA_HEIGHT_OFFSET))
    path = ScanPathConfig()
    path = dataclasses.replace(path, heights=tuple(h + offset for h in path.heights))
    return look, path, {"look": dataclasses.asdict(look), "camera_height_offset": offset}


def _scan_and_write(args: argparse.Namespace, name: str, scene: dict, prep) -> None:
    """Generates and scans training scene ``scene`` in a work directory (randomised with ``--randomise``),
    then writes its shard (the randomisation recorded in its scene entry)."""
    from f3rm_drake.systems.scan import run_scan
    from f3rm_drake.systems.scene_settle import generate_settled_scene
    from f3rm_drake.teachers.training.data import write_shard

    work = Path(tempfile.mkdtemp(dir=args.out, prefix=".work."))
    options, record = {}, {}
    if args.randomise:
        look, path, record = scene_randomisation(scene["seed"])
        options = {"look": look, "path": path}
    try:
        scene_dir = generate_settled_scene(scene["family"], scene["seed"], num_distractors=scene["num_distractors"],
                                           out_dir=work / "scene", role=scene["role"])
        scan = run_scan(scene_dir, work / "scan", views=args.views, width=args.width, height=args.height,
                        progress=False, **options)
        write_shard(scan, args.out, prep, name, {**scene, **record})
        if args.keep_scans:
            kept = args.out / "scans" / name
            shutil.rmtree(kept, ignore_errors=True)
            kept.parent.mkdir(exist_ok=True)
            shutil.move(str(scan), kept)
    finally:
        shutil.rmtree(work, ignore_errors=True)
