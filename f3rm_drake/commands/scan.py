"""``f3rm-drake scan``: generate a scene and scan it with the selfie-stick camera."""

from __future__ import annotations

import argparse
from pathlib import Path

from f3rm_drake.scan_path import DEFAULT_HEIGHT, DEFAULT_VIEWS, DEFAULT_WIDTH, d415_intrinsics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default="mug_handle",
                        help="scene task family (see f3rm_drake.scenes.SCENE_FAMILIES)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed")
    parser.add_argument("--distractors", type=int, default=3, help="number of distractor objects")
    parser.add_argument("--role", default="test", choices=["test", "demo"], help="scene role")
    parser.add_argument("--views", type=int, default=DEFAULT_VIEWS, help="number of images")
    parser.add_argument("--width", type=int, default=DEFAULT_WIDTH, help="image width (pixels)")
    parser.add_argument("--height", type=int, default=DEFAULT_HEIGHT, help="image height (pixels)")
    parser.add_argument("--mode", default="kinematic", choices=["kinematic", "dynamic"],
                        help="kinematic: set joint positions; dynamic: simulate the arm under its controller")
    parser.add_argument("--pose-noise", type=float, nargs=2, default=(0.0, 0.0), metavar=("ROT_DEG", "TRANS_M"),
                        help="RMS camera-pose error written to transforms.json (true poses kept in ground_truth.json)")
    parser.add_argument("--noise-seed", type=int, default=0, help="seed of the pose noise")
    parser.add_argument("--out", required=True, type=Path,
                        help="scan directory to create (nerfstudio format: images, depth, labels, poses, ground truth)")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument("--html", type=Path, default=None,
                        help="also write Meshcat's self-contained page (scene, frustums, fused point cloud)")


def run(args: argparse.Namespace) -> int:
    # Cheap checks first, so bad input fails before any scene is generated.
    if args.views < 1:
        raise ValueError(f"--views must be at least 1, got {args.views}")
    d415_intrinsics(args.width, args.height)
    if args.out.exists() and not args.overwrite:
        raise FileExistsError(f"{args.out} already exists; choose another --out or pass --overwrite")

    from f3rm_drake.systems.scene_settle import generate_settled_scene
    from f3rm_drake.systems.scan import run_scan

    scene_dir = generate_settled_scene(args.task, args.seed, num_distractors=args.distractors, role=args.role)
    out = run_scan(scene_dir, args.out, views=args.views, width=args.width, height=args.height,
                   mode=args.mode, pose_noise=tuple(args.pose_noise), seed=args.noise_seed,
                   html=args.html, overwrite=args.overwrite)
    print(f"scan written to {out}" + (f"; Meshcat page {args.html}" if args.html else ""))
    return 0
