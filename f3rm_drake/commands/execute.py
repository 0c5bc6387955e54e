"""``f3rm-drake execute``: plan and execute ranked grasp / place poses (a grasps JSON from ``f3rm-drake grasp``)
on the simulated Panda in a scan's scene and judge the outcome."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scan", type=Path, required=True, help="scan (or scene) directory")
    parser.add_argument("--grasps", type=Path, required=True, help="grasps JSON (format f3rm-drake-grasps)")
    parser.add_argument("--task", default=None, help="task to judge (default: the grasps file's task)")
    parser.add_argument("--target", default=None, help="target object name (default: the scene's target)")
    parser.add_argument("--html", type=Path, default=None, help="write the Meshcat recording here")
    parser.add_argument("--json", type=Path, default=None, help="write the outcome here")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from f3rm_drake.grasping import GraspResult
    from f3rm_drake.io import atomic_write_json
    from f3rm_drake.systems.execution import execute_grasp

    result = GraspResult.load(args.grasps)
    task = args.task or result.task
    if not task:
        raise ValueError(f"{args.grasps} names no task; pass --task (e.g. mug_handle)")
    outcome = execute_grasp(args.scan, [np.asarray(g["X_WG"]) for g in result.grasps], task,
                            target=args.target, html=args.html)
    record = outcome.to_json()
    print(json.dumps({k: record[k] for k in ("success", "reason", "task", "target", "executed_index",
                                             "touched_parts", "held_objects", "timings")}, indent=2))
    if args.json is not None:
        atomic_write_json(args.json, {"format": "f3rm-drake-outcome", "version": 1, **record})
    if args.html is not None:
        print(f"Meshcat recording: {args.html}")
    return 0 if outcome.success else 1
