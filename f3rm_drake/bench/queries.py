"""Inference time per query of the evaluation pipeline on its own scanned scenes (its presets and fields).

``python -m f3rm_drake.bench queries [--protocol language|fewshot] [--scenes 2] [--first-seed N]
[--out DIR] [--set KEY=VALUE ...]``

Makes (or reuses from ``--out``, an evaluation directory) the ``sim-oracle`` scans and fields of the
protocol's first ``--scenes`` scenes and their demo scenes, then infers each query without executing
it: the language protocol's queries of each scene, or one few-shot trial per task and scene. Each
query runs twice and the second run's stage times are printed (the first warms caches), then the
median over the queries. ``--set`` overrides the pipeline's settings as ``f3rm-drake eval --set``
does (e.g. ``language.search_threads=1``). Target: <= 3 s per query on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
from pathlib import Path

import torch

from f3rm_drake.bench.common import print_table


def _rows(args, config) -> list[dict]:
    from f3rm_drake.evaluation.harness import ensure_demo_task, ensure_scan
    from f3rm_drake.evaluation.protocols import (LANGUAGE_TASKS, fewshot_trials, language_queries,
                                                 language_sessions)
    from f3rm_drake.systems.pipeline import StageTimes, infer_demo_grasps, infer_text_grasps
    from f3rm_drake.systems.station import TrialScene
    from f3rm_drake.teachers import get_text_encoder

    times, rows = StageTimes(), []

    def timed(label: str, infer) -> None:
        infer()
        result = infer()
        rows.append({"query": label, **{k: round(v, 2) for k, v in result.timings.items()},
                     "task": result.task, "path": result.path or "-"})
        print(f"  {label}: {result.timings['total']:.2f} s", flush=True)

    if args.protocol == "language":
        encoder = get_text_encoder(config.teacher, device=config.device)
        for spec in language_sessions(config.teacher, scenes=args.scenes, first_seed=args.first_seed):
            scan, field = ensure_scan(spec["scene"], args.out, config, times)
            tasks = [ensure_demo_task(t, spec["demo_scenes"][t], args.out, config, times) for t in LANGUAGE_TASKS]
            seed = spec["scene"]["seed"]
            for q in language_queries(TrialScene.from_directory(scan).ground_truth, seed=seed):
                timed(f"{seed} {q['query']}", lambda: infer_text_grasps(field, tasks, q["query"], config, times,
                                                                         encoder))
    else:
        for spec in fewshot_trials(config.teacher, scenes=args.scenes, first_seed=args.first_seed):
            _, field = ensure_scan(spec["scene"], args.out, config, times)
            task = ensure_demo_task(spec["task"], spec["demo_scenes"], args.out, config, times)
            timed(f"{spec['scene']['seed']} {spec['task']}", lambda: infer_demo_grasps(field, task, config, times))
    return rows


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m f3rm_drake.bench queries", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", choices=("language", "fewshot"), default="language")
    parser.add_argument("--scenes", type=int, default=2, help="scenes of the protocol (language: 5 queries each)")
    parser.add_argument("--first-seed", type=int, default=None, help="the first scene's seed (the protocol's own)")
    parser.add_argument("--out", type=Path, default=None,
                        help="evaluation directory whose scans and fields are reused (default: a temp dir)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    from f3rm_drake.config import PipelineConfig, with_overrides

    config = with_overrides(PipelineConfig(), args.overrides)
    with tempfile.TemporaryDirectory() as tmp:
        args.out = args.out or Path(tmp)
        rows = _rows(args, config)
    if not rows:
        print("no queries")
        return 1
    totals = [r["total"] for r in rows]
    rows.append({"query": "median", "total": round(statistics.median(totals), 2)})
    print_table(rows, title=f"{args.protocol} inference per query (second run), {torch.get_num_threads()} threads, "
                            f"load average {os.getloadavg()[0]:.1f} (seconds)")
    return 0
