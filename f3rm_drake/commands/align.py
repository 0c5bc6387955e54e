"""``f3rm-drake align``: put a real RGB-D scan's poses in a table frame (``world_from_nerf``)."""

from __future__ import annotations

import argparse

HELP = ("find a world frame for a real RGB-D scan from its depth (z up from the table plane, the objects at "
        "the workspace centre) and write it as world_from_nerf in its transforms.json")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="scan directory (nerfstudio transforms.json with depth)")
    parser.add_argument("--scale", type=float, default=1.0,
                        help="metres per unit of the poses (1 for metric poses, e.g. a phone's; COLMAP's need one)")
    parser.add_argument("--dry-run", action="store_true", help="print the frame, write nothing")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from f3rm_drake.data.alignment import table_frame, write_world_from_nerf
    from f3rm_drake.data.scan import ScanDataset

    frame = table_frame(ScanDataset.load(args.data), scale=args.scale)
    print(frame.summary())
    if args.dry_run:
        print("world_from_scan (not written):\n" + np.array2string(frame.world_from_scan, precision=4))
        return 0
    new = write_world_from_nerf(args.data, frame.world_from_scan)
    print(f"{args.data}/transforms.json: world_from_nerf =\n" + np.array2string(new, precision=4))
    return 0
