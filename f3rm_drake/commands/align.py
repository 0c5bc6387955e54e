"""``f3rm-drake align``: put a real scan's poses in the table frame W (``world_from_nerf``)."""

from __future__ import annotations

import argparse
import math

from f3rm_drake.commands import add_downscale_argument


def _scale(text: str) -> str | float:
    if text == "auto":
        return text
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"the scale must be positive or 'auto', not {text}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True,
                        help="scan directory (nerfstudio transforms.json with depth, or with a ply_file_path); its "
                             "frame is written as world_from_nerf in its transforms.json: z up from the table plane, "
                             "the objects at the workspace centre")
    parser.add_argument("--scale", type=_scale, default=1.0,
                        help="metres per unit of the poses: 1 for metric poses (a phone's), a number, or 'auto' "
                             "(from the depth, e.g. for COLMAP's poses; the depth's estimate is printed either way). "
                             "Without depth: the cameras' true height above the table over the height printed "
                             "at --scale 1")
    add_downscale_argument(parser)
    parser.add_argument("--dry-run", action="store_true", help="print the frame, write nothing")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from f3rm_drake.data.alignment import pose_scale, table_frame, write_world_from_nerf
    from f3rm_drake.data.scan import ScanDataset

    dataset = ScanDataset.load(args.data, downscale=args.downscale)
    if dataset.has_depth:
        estimate = pose_scale(dataset)
        scale = estimate if args.scale == "auto" else args.scale
        print(f"the depth puts the poses at {estimate:.4g} m per unit")
        if abs(math.log(estimate / scale)) > math.log(1.05):
            print(f"warning: --scale {scale:g} differs from that; pass --scale auto or --scale {estimate:.4g} if the "
                  "poses are not metric")
    else:
        if args.scale == "auto":
            raise ValueError(f"scan {args.data} has no depth for some frames, so the scale of its poses cannot be "
                             "measured: pass --scale (metres per unit; at --scale 1 the heights printed are in the "
                             "poses' units)")
        scale = args.scale
        if dataset.point_cloud is not None:  # else table_frame says what is missing
            print(f"no depth: the table is found in the point cloud {dataset.point_cloud.path}, at {scale:g} m per "
                  "unit of the poses")
    frame = table_frame(dataset, scale=scale)
    print(frame.summary())
    if not dataset.has_depth and scale == 1.0:
        low, high = frame.camera_heights_m
        print(f"no depth and --scale 1: the cameras' heights ({low:.3g}-{high:.3g}) are in the poses' own unit; "
              "pass --scale = their true height in metres over these")
    if args.dry_run:
        print("world_from_scan (not written):\n" + np.array2string(frame.world_from_scan, precision=4))
        return 0
    new = write_world_from_nerf(args.data, frame.world_from_scan)
    print(f"{args.data}/transforms.json: world_from_nerf =\n" + np.array2string(new, precision=4))
    return 0
