"""The whole pipeline on one default scene, offline, in a few minutes on a CPU.

Generates a mug scene and a demo scene, scans both with the selfie-stick
camera, learns ``fusion`` fields of the ``sim-oracle`` teacher, builds the
mug tasks from the demo scene's ground-truth poses, infers a grasp for a
demo task and for a text query, executes both on the simulated Panda and
prints the outcomes; Meshcat recordings go to ``<out>/*.html``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

HELP = "run the whole pipeline (scan, field, demo + text grasps, execution) on a default scene"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="output directory")
    parser.add_argument("--task", default="mug_handle", help="the demo task (default: %(default)s)")
    parser.add_argument("--query", default=None,
                        help="text query (default: the description of the scene's mug)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default: %(default)s)")
    parser.add_argument("--views", type=int, default=20, help="scan views (default: %(default)s)")
    parser.add_argument("--width", type=int, default=320, help="scan image width (default: %(default)s)")
    parser.add_argument("--height", type=int, default=180, help="scan image height (default: %(default)s)")
    parser.add_argument("--teacher", default="sim-oracle", help="teacher (default: %(default)s)")
    parser.add_argument("--device", default="cpu", help="torch device (default: %(default)s)")


def run(args: argparse.Namespace) -> int:
    from f3rm_drake.io import atomic_write_json
    from f3rm_drake.scenes import generate_scene
    from f3rm_drake.systems.pipeline import (
        PipelineConfig,
        StageTimes,
        demo_task,
        infer_demo_grasps,
        infer_text_grasps,
        learn_field,
        scan_scene,
    )

    t_start = time.perf_counter()
    out: Path = args.out
    config = PipelineConfig(teacher=args.teacher, views=args.views, width=args.width, height=args.height,
                            device=args.device, progress=True)
    times = StageTimes()
    family = args.task
    print(f"[demo] scenes: {family} test seed {args.seed} and demo seed {args.seed}", flush=True)
    test_scene = generate_scene(family, seed=args.seed, out_dir=out / "scenes" / "test")
    demo_scene = generate_scene(family, seed=args.seed, role="demo", out_dir=out / "scenes" / "demo")
    print("[demo] scanning", flush=True)
    test_scan = scan_scene(test_scene, out / "scans" / "test", config, times)
    demo_scan = scan_scene(demo_scene, out / "scans" / "demo", config, times)
    print("[demo] teacher features and fields", flush=True)
    field = learn_field(test_scan, config, times)
    tasks = {args.task: demo_task(args.task, [demo_scan], config, times)}
    if args.task in ("mug_lip", "mug_handle"):  # both mug tasks for text retrieval
        other = "mug_lip" if args.task == "mug_handle" else "mug_handle"
        tasks[other] = demo_task(other, [demo_scan], config, times)

    from f3rm_drake.systems.execution import TrialScene

    scene = TrialScene.from_directory(test_scan)
    target = scene.target(args.task)
    query = args.query or scene.object(target)["description"]
    rows = []
    print(f"[demo] inferring grasps for task {args.task!r}", flush=True)
    by_demo = infer_demo_grasps(field, tasks[args.task], config, times)
    by_demo.save(out / "grasps_task.json")
    print(f"[demo] inferring grasps for the query {query!r}", flush=True)
    by_text = infer_text_grasps(field, list(tasks.values()), query, config, times)
    by_text.save(out / "grasps_text.json")
    for name, result, task, html in (("demo task", by_demo, args.task, out / "demo_task.html"),
                                     ("text query", by_text, by_text.task or args.task, out / "demo_text.html")):
        print(f"[demo] executing the {name} ({task}, {len(result.grasps)} ranked poses)", flush=True)
        outcome = _execute_with_html(test_scan, result, task, config, times, target, html)
        rows.append({"run": name, "task": task, "query": query if name == "text query" else "",
                     "success": outcome.success, "reason": outcome.reason,
                     "executed_rank": outcome.executed_index, "touched_parts": outcome.touched_parts,
                     "outcome": outcome.to_json()})
    total = time.perf_counter() - t_start
    atomic_write_json(out / "outcomes.json", {"format": "f3rm-drake-demo", "version": 1, "runs": rows,
                                              "stage_seconds": dict(times), "total_seconds": total})
    print()
    for r in rows:
        print(f"  {r['run']:<10} task={r['task']:<12} success={r['success']!s:<5} reason={r['reason']:<12} "
              f"rank={r['executed_rank']} parts={r['touched_parts']} {r['query']}")
    print("  stage seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    print(f"  total {total:.0f} s; Meshcat recordings: {out / 'demo_task.html'}, {out / 'demo_text.html'}")
    return 0


def _execute_with_html(scan, result, task, config, times, target, html):
    from pydrake.geometry import Meshcat, MeshcatParams

    from f3rm_drake.io import atomic_write_bytes
    from f3rm_drake.systems.pipeline import execute

    meshcat = Meshcat(MeshcatParams(host="localhost", port=0))
    outcome = execute(scan, result, task, config, times, target=target, meshcat=meshcat)
    atomic_write_bytes(html, meshcat.StaticHtml().encode())
    return outcome
