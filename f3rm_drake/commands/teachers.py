"""``f3rm-drake teachers``: every teacher, its dimension and kind, and whether its weights are here."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--width", type=int, default=1280, help="image width for the grid column")
    parser.add_argument("--height", type=int, default=720, help="image height for the grid column")


def run(args: argparse.Namespace) -> int:
    from f3rm_drake.bench.common import print_table
    from f3rm_drake.teachers import TEACHERS
    from f3rm_drake.teachers.weights import weights_status

    rows = []
    for name, spec in TEACHERS.items():
        grid = spec.grid_size(args.width, args.height) if spec.preprocessing else None
        rows.append({
            "teacher": name,
            "dim": spec.feature_dim if spec.feature_dim is not None else "field-defined",
            "kind": spec.kind + (" (PRIVILEGED)" if spec.privileged else ""),
            "text": "yes" if spec.has_text else "no",
            f"grid {args.width}x{args.height}": f"{grid[0]}x{grid[1]}" if grid else "-",
            "weights here": weights_status(spec),
            "description": spec.description,
        })
    print_table(rows)
    print("\nWeights: --checkpoint PATH, $F3RM_<TEACHER>_CHECKPOINT, $F3RM_WEIGHTS_DIR/<teacher>.bin, "
          "the Hugging Face cache, or F3RM_DOWNLOAD_WEIGHTS=1 with network (see docs/teachers.md).")
    return 0
