"""``f3rm-drake train``: learn a feature field from a scan and its teacher features."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from f3rm_drake.commands import add_downscale_argument


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=Path, help="scan directory (nerfstudio format)")
    parser.add_argument("--teacher", required=True,
                        help="teacher whose cached features to distil (see `f3rm-drake teachers`), "
                             "or a baseline: density, rgb, intermediate")
    add_downscale_argument(parser)
    parser.add_argument("--field", default="fusion", choices=["fusion", "nerf"],
                        help="fusion: TSDF + distilled heads, needs depth; nerf: hash-grid NeRF then a distilled "
                             "feature field")
    parser.add_argument("--out", required=True, type=Path, help="scene directory to write")
    parser.add_argument("--steps", type=int, default=None,
                        help="training steps (fusion: head distillation steps; nerf: RGB steps)")
    parser.add_argument("--feature-steps", type=int, default=None, help="nerf: feature distillation steps")
    parser.add_argument("--paper-setting", action="store_true",
                        help="nerf on a CPU: the paper's setting (4096 rays a step, images up to 640 px; about 9 s a "
                             "step on 2 cores) instead of the CPU one (nerf.cpu_config at 320 px, ~0.7 s a step)")
    parser.add_argument("--feature-encoding", default="hash", choices=["hash", "frequency"],
                        help="feature head input: hash grid + frequencies (paper) or frequencies only")
    parser.add_argument("--pose-refinement", action="store_true",
                        help="refine the camera poses (a scan with depth: register the depth views by ICP and a "
                             "pose graph first; nerf without depth: SO3xR3 during training)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cuda")
    parser.add_argument("--hash-backend", default="auto", choices=["auto", "torch", "tcnn"],
                        help="hash grid implementation: tiny-cuda-nn (tcnn, CUDA only) or pure PyTorch; auto: tcnn "
                             "on CUDA when tinycudann imports")
    parser.add_argument("--resume", action="store_true", help="nerf: continue from the last checkpoint")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def run(args: argparse.Namespace) -> int:
    if args.out.exists() and not (args.overwrite or args.resume):
        raise FileExistsError(f"{args.out} already exists; choose another --out or pass --overwrite")
    import dataclasses

    from f3rm_drake.fields import train_field
    from f3rm_drake.fields.components.encodings import resolve_hash_backend
    from f3rm_drake.fields.components.heads import frequency_feature_head
    from f3rm_drake.fields.fusion import FusionConfig
    from f3rm_drake.fields.nerf import NerfConfig, default_config

    resolve_hash_backend(args.hash_backend, args.device)  # an unusable backend fails before any work
    if args.paper_setting and args.field != "nerf":
        raise ValueError("--paper-setting applies to --field nerf (fusion has one setting)")
    if args.field == "fusion":
        config = FusionConfig()
    else:
        config = NerfConfig() if args.paper_setting else default_config(args.device)
        if config != NerfConfig():
            print(f"nerf on the CPU: images {config.max_image_width} px wide, {config.rays_per_batch} rays a step "
                  "(nerf.cpu_config); --paper-setting for the paper's")
    config = dataclasses.replace(config, pose_refinement=args.pose_refinement, hash_backend=args.hash_backend)
    if args.feature_encoding == "frequency":
        config = dataclasses.replace(config, feature_head=frequency_feature_head())
    if args.feature_steps is not None:
        if args.field != "nerf":
            raise ValueError("--feature-steps applies to --field nerf; use --steps for fusion")
        config = dataclasses.replace(config, feature_steps=args.feature_steps)
    if args.steps is not None:
        config = dataclasses.replace(config, steps=args.steps)
    field = train_field(args.data, args.teacher, args.field, device=args.device, out=args.out, config=config,
                        resume=args.resume, downscale=args.downscale)
    shown = {k: v for k, v in field.metrics.items() if k not in ("config", "heldout_frames")}
    if "pose_refinement" in shown:  # the poses themselves are in metrics.json
        shown["pose_refinement"] = {k: v for k, v in shown["pose_refinement"].items() if k != "refined_X_WC"}
    print(json.dumps(shown, indent=1, default=str))
    print(f"scene written to {args.out}")
    return 0
