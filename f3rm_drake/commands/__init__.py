"""CLI sub-commands. Each module here defines ``add_arguments(parser)`` and ``run(args) -> int``, its heavy
imports inside ``run``; ``f3rm_drake.cli.COMMANDS`` lists them with their one-line summaries."""

import argparse


def add_downscale_argument(parser: argparse.ArgumentParser) -> None:
    """``--downscale N``: the scan read at 1/N of its size (``ScanDataset.load``)."""
    parser.add_argument("--downscale", type=int, default=None, metavar="N",
                        help="read the scan at 1/N of its size: nerfstudio's images_N/ (depths_N/, masks_N/) where "
                             "present, else the files resized (default: as nerfstudio, the existing images_N that "
                             "brings the long side under 1600 px; 1 without)")
