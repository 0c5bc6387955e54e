"""Time per trial by stage and success rates, at the default (CPU) sizes.

``python -m f3rm_drake.bench trial [--teachers sim-oracle,density,rgb,intermediate]
[--scenes 1] [--tasks mug_lip,...] [--language-scenes 1] [--out DIR] [--workers N] [--device cpu]``

Runs a (reduced) few-shot sweep per teacher and a language sweep for the
teachers with text, through the evaluation harness (so a rerun with the same
``--out`` resumes), then prints the mean seconds per stage per trial (scan,
teacher, field, inference, planning, execution; stages reused from disk
count zero) and the success counts.

``--ground-truth`` skips perception: each few-shot test scene's own
ground-truth poses (the ranked list of the scene's ``task_poses``) go straight
to execution, so the table measures the planner, the controllers and the
success judgement alone (one record per trial under ``<out>/ground_truth``;
a rerun with the same ``--out`` resumes).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from f3rm_drake.bench.common import print_table


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m f3rm_drake.bench trial", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--teachers", default="sim-oracle,density,rgb,intermediate")
    parser.add_argument("--scenes", type=int, default=1, help="few-shot test scenes per task")
    parser.add_argument("--tasks", default=None, help="comma-separated few-shot tasks (default: all)")
    parser.add_argument("--language-scenes", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="evaluation directory (default: a temp dir)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--device", default="cpu", help="torch device of teachers, fields and inference")
    parser.add_argument("--ground-truth", action="store_true",
                        help="execute the test scenes' ground-truth poses (no scan, field or inference)")
    parser.add_argument("--first-scene", type=int, default=0,
                        help="with --ground-truth: index of the first test scene (seed 100 + index)")
    args = parser.parse_args(argv)
    if args.ground_truth:
        return ground_truth_table(args)

    from f3rm_drake.evaluation.harness import load_records, run_sweep, write_tables
    from f3rm_drake.evaluation.protocols import fewshot_trials, language_sessions
    from f3rm_drake.scenes import TASK_FAMILIES
    from f3rm_drake.config import PipelineConfig
    from f3rm_drake.systems.pipeline import STAGES
    from f3rm_drake.teachers import get_spec

    out = args.out or Path(tempfile.mkdtemp(prefix="f3rm_bench_trial_"))
    tasks = tuple(args.tasks.split(",")) if args.tasks else TASK_FAMILIES
    teachers = args.teachers.split(",")
    for teacher in teachers:
        config = PipelineConfig(teacher=teacher, device=args.device)
        run_sweep(fewshot_trials(teacher, args.scenes, tasks), out, config, workers=args.workers)
        if get_spec(teacher).has_text and args.language_scenes:
            run_sweep(language_sessions(teacher, args.language_scenes), out, config, workers=args.workers)
    rows = []
    for protocol in ("fewshot", "language"):
        for teacher in teachers:
            mine = [r for r in _trial_records(out, protocol) if r["teacher"] == teacher]
            if not mine:
                continue
            row = {"protocol": protocol, "teacher": teacher, "trials": len(mine)}
            for stage in STAGES:
                row[f"{stage} s"] = float(np.mean([r.get("stage_seconds", {}).get(stage, 0.0) for r in mine]))
            outcomes = [q for q in load_records(out, protocol) if q["teacher"] == teacher]
            row["success"] = f"{sum(bool(q['success']) for q in outcomes)}/{len(outcomes)}"
            rows.append(row)
    print_table(rows, f"Per trial (mean seconds by stage; language: per scene session) in {out}")
    for protocol in ("fewshot", "language"):
        if _trial_records(out, protocol):
            print(write_tables(out, protocol))
    return 0


def _trial_records(out: Path, protocol: str) -> list[dict]:
    from f3rm_drake.io import read_json

    return [r for r in (read_json(p) for p in sorted((out / "trials" / protocol).rglob("*.json")))
            if r.get("status") == "done"]


def ground_truth_table(args) -> int:
    """Executes each test scene's ground-truth poses; prints one row per task (successes,
    failure reasons, seconds per trial) and one line per trial."""
    from collections import Counter

    from tqdm import tqdm

    from f3rm_drake.evaluation.harness import ensure_scene
    from f3rm_drake.evaluation.protocols import FEWSHOT_SEED0, scene_name, scene_spec
    from f3rm_drake.io import atomic_write_json, read_json
    from f3rm_drake.scenes import TASK_FAMILIES
    from f3rm_drake.systems.execution import TrialScene, execute_grasp

    out = args.out or Path(tempfile.mkdtemp(prefix="f3rm_bench_gt_"))
    tasks = tuple(args.tasks.split(",")) if args.tasks else TASK_FAMILIES
    seeds = range(FEWSHOT_SEED0 + args.first_scene, FEWSHOT_SEED0 + args.first_scene + args.scenes)
    records = []
    for task, seed in tqdm([(t, s) for t in tasks for s in seeds], desc="ground-truth trials"):
        spec = scene_spec(task, seed)
        path = out / "ground_truth" / f"{scene_name(spec)}.json"
        if path.is_file():
            records.append(read_json(path))
            continue
        scene = TrialScene.from_directory(ensure_scene(spec, out))
        t0 = time.perf_counter()
        outcome = execute_grasp(scene, scene.task_poses(task), task)
        record = {"format": "f3rm-drake-ground-truth-trial", "version": 1, "task": task, "scene": spec,
                  "seconds": time.perf_counter() - t0, "outcome": outcome.to_json()}
        atomic_write_json(path, record)
        records.append(record)
    for r in records:
        o = r["outcome"]
        print(f"{r['task']:<20} seed {r['scene']['seed']}: {o['reason']:<12} executed #{o['executed_index']} "
              f"parts {o['touched_parts']} skipped {[s['reason'] for s in o['skipped']]}")
    rows = []
    for task in tasks:
        mine = [r for r in records if r["task"] == task]
        reasons = Counter(r["outcome"]["reason"] for r in mine)
        rows.append({"task": task, "success": f"{reasons.pop('success', 0)}/{len(mine)}",
                     "failures": ", ".join(f"{k} {v}" for k, v in sorted(reasons.items())) or "-",
                     "s / trial": float(np.mean([r["seconds"] for r in mine]))})
    print_table(rows, f"Ground-truth poses through execution (test seeds {seeds.start}..{seeds.stop - 1}) in {out}")
    return 0
