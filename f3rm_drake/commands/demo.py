"""The whole pipeline on one default scene, offline, in a few minutes on a CPU.

Generates a mug scene and a demo scene, scans both with the selfie-stick
camera, learns ``fusion`` fields of the ``sim-oracle`` teacher, builds the
mug tasks from the demo scene's ground-truth poses, infers a grasp for a
demo task and for a text query, executes both on the simulated Panda and
prints the outcomes; Meshcat recordings go to ``<out>/*.html``. The demo
task is judged by its part (the handle); the text query by the object it
names (held and lifted, any part), as the paper's language protocol.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from f3rm_drake.config import add_config_arguments

    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="output directory")
    parser.add_argument("--task", default="mug_handle", help="the demo task (default: %(default)s)")
    parser.add_argument("--query", default=None,
                        help="text query (default: the description of the scene's mug)")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (default: %(default)s)")
    parser.add_argument("--teacher", default=None, help="teacher (default: the config's, sim-oracle)")
    parser.add_argument("--device", default=None, help="torch device (default: the config's, cpu)")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from f3rm_drake.config import from_arguments, save_config
    from f3rm_drake.io import atomic_write_json
    from f3rm_drake.systems.execution import TrialScene
    from f3rm_drake.systems.meshcat_view import workspace_meshcat, write_page
    from f3rm_drake.systems.pipeline import StageTimes, build_pipeline_diagram, demo_task, scan_scene

    t_start = time.perf_counter()
    out: Path = args.out
    flags = {k: v for k, v in (("teacher", args.teacher), ("device", args.device)) if v}
    config = from_arguments(args, progress=True, **flags)
    save_config(config, out / "config.yaml")
    times = StageTimes()
    print(f"[demo] scenes: {args.task} test seed {args.seed} and its demo scene", flush=True)
    test_scene = _scene(args.task, args.seed, "test", out / "scenes" / "test")
    demo_scene = _scene(args.task, args.seed, "demo", out / "scenes" / "demo")
    print("[demo] demo scene: scan, features, field, tasks from its ground-truth poses", flush=True)
    demo_scan = scan_scene(demo_scene, out / "scans" / "demo", config, times)
    names = [args.task] + [t for t in ("mug_lip", "mug_handle") if args.task in ("mug_lip", "mug_handle")
                           and t != args.task]
    tasks = [demo_task(t, [demo_scan], config, times) for t in names]
    truth = TrialScene.from_directory(test_scene)
    target = truth.target(args.task)
    query = args.query or truth.object(target)["description"]
    meshcats = [workspace_meshcat() for _ in range(2)]
    requests = [{"query": "", "task": args.task, "target": target, "meshcat": meshcats[0]},
                {"query": query, "task": None, "target": target, "meshcat": meshcats[1]}]
    print("[demo] test scene: the pipeline Diagram (scanner -> teacher -> field learner -> grasp selector "
          "-> grasp executor)", flush=True)
    diagram = build_pipeline_diagram(test_scene, out / "scans" / "test", tasks, config, times, requests)
    context = diagram.CreateDefaultContext()
    diagram.GetOutputPort("scan").Eval(context)
    with times.timer("field"):  # teacher features + field (the learner's systems)
        diagram.GetOutputPort("field").Eval(context)
    rows = []
    for i, (name, html) in enumerate((("demo task", out / "demo_task.html"), ("text query", out / "demo_text.html"))):
        with times.timer("inference"):
            result = diagram.GetOutputPort(f"grasps_{i}").Eval(context)
        result.save(out / f"grasps_{'task' if i == 0 else 'text'}.json")
        print(f"[demo] executing the {name} ({result.task}, {len(result.grasps)} ranked poses"
              f"{', ' + result.reason if result.reason else ''})", flush=True)
        outcome = diagram.GetOutputPort(f"outcome_{i}").Eval(context)
        write_page(meshcats[i], html)
        rows.append({"run": name, "task": outcome.task, "retrieved_task": result.retrieved_task,
                     "query": query if i else "", "success": outcome.success,
                     "reason": outcome.reason, "executed_rank": outcome.executed_index,
                     "touched_parts": outcome.touched_parts, "outcome": outcome.to_json()})
    total = time.perf_counter() - t_start
    atomic_write_json(out / "outcomes.json", {"format": "f3rm-drake-demo", "version": 1, "runs": rows,
                                              "stage_seconds": dict(times), "total_seconds": total})
    print()
    for r in rows:
        judged = f"task={r['task']}" + (f" (demos of {r['retrieved_task']})" if r["retrieved_task"] else "")
        print(f"  {r['run']:<10} {judged:<36} success={r['success']!s:<5} reason={r['reason']:<12} "
              f"rank={r['executed_rank']} parts={r['touched_parts']} {r['query']}")
    print("  stage seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
    print(f"  total {total:.0f} s; Meshcat recordings: {out / 'demo_task.html'}, {out / 'demo_text.html'}")
    return 0


def _scene(family: str, seed: int, role: str, path: Path) -> Path:
    """The scene at ``path`` (generated unless it is there already)."""
    from f3rm_drake.systems.scene_settle import generate_settled_scene

    return path if (path / "scene.json").is_file() else generate_settled_scene(family, seed=seed, role=role,
                                                                               out_dir=path)
