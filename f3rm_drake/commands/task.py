"""``f3rm-drake task``: a task (query points + the field's features at the demos) from a demos file."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--demos", required=True, type=Path, help="demos JSON (format f3rm-drake-demos)")
    parser.add_argument("--scenes", required=True, type=Path, nargs="+",
                        help="field scene directories the demos were given in (matched to each demo's "
                             "'scene' by directory or by the scan it was trained on; one scene serves all)")
    parser.add_argument("--out", required=True, type=Path, help="task JSON to write")
    parser.add_argument("--task", default=None, help="task name to take from the demos (default: the only one)")
    parser.add_argument("--voxel-size", type=float, default=0.0075, help="delta of the stored embedding (m)")
    parser.add_argument("--device", default="cpu", help="torch device")


def _same(a, b) -> bool:
    return a is not None and b is not None and Path(a).resolve() == Path(b).resolve()


def run(args: argparse.Namespace) -> int:
    from f3rm_drake.fields import load_field
    from f3rm_drake.fields.scene import read_scene_config
    from f3rm_drake.grasping import load_demos, make_task

    demos = load_demos(args.demos, args.task)
    names = sorted({d.task for d in demos})
    if len(names) != 1:
        raise ValueError(f"{args.demos} holds demos of tasks {names}; choose one with --task"
                         if names else f"{args.demos} has no demos{f' of task {args.task!r}' if args.task else ''}")
    scans = {str(s): read_scene_config(s).get("scan") for s in args.scenes}
    fields = {str(s): load_field(s, args.device) for s in args.scenes}
    by_demo = {}
    for demo in demos:
        match = [s for s in fields if _same(s, demo.scene) or _same(scans[s], demo.scene)]
        if not match and len(fields) > 1:
            raise ValueError(f"demo scene {demo.scene!r} matches none of --scenes {sorted(fields)}")
        by_demo[demo.scene] = fields[(match or list(fields))[0]]
    task = make_task(names[0], demos, by_demo, voxel_size=args.voxel_size)
    task.save(args.out)
    print(f"task {task.name!r}: {len(demos)} demos, {len(task.query_points)} query points, teacher "
          f"{task.teacher} (D={task.feature_dim}) -> {args.out}")
    return 0
