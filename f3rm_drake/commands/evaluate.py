"""The paper's experiments in simulation: few-shot (Table 1) and language (Table 2)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from f3rm_drake.config import FIELDS, add_config_arguments

    parser.add_argument("--protocol", choices=("fewshot", "language"), required=True)
    parser.add_argument("--teacher", action="append", required=True,
                        help="teacher name (repeat for several rows), e.g. sim-oracle, density, rgb")
    parser.add_argument("--scenes", type=int, default=10,
                        help="test scenes per task (fewshot) or language scenes (default: %(default)s)")
    parser.add_argument("--first-seed", type=int, default=None,
                        help="seed of the first test scene (default: the protocol's development set, few-shot 100, "
                             "language 500); another seed set, e.g. 1000, is a second set of scenes")
    parser.add_argument("--tasks", nargs="*", default=None, help="few-shot tasks (default: all five)")
    parser.add_argument("--queries-per-scene", type=int, default=5, help="language queries per scene")
    parser.add_argument("--out", type=Path, required=True, help="evaluation directory (reused to resume)")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    parser.add_argument("--field", default=None, choices=FIELDS, help="field kind (default: the config's, fusion)")
    parser.add_argument("--device", default=None, help="torch device (default: the config's, cpu)")
    add_config_arguments(parser)
    parser.epilog = ("The settings are recorded in every trial; an --out made with other settings is refused "
                     "(one directory holds one setting).")


def teacher_unavailable(name: str, protocol: str, device: str = "cpu") -> str | None:
    """Why ``name`` cannot run here (missing weights, no text side), or None."""
    from f3rm_drake.teachers import MissingWeightsError, get_spec, get_teacher

    spec = get_spec(name)
    if protocol == "language" and not spec.has_text:
        return "no text encoder (language queries need one)"
    if spec.kind == "image":
        try:
            get_teacher(name, device=device)
        except MissingWeightsError as e:
            return f"weights missing: {str(e).splitlines()[0]}"
    return None


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from f3rm_drake.config import from_arguments
    from f3rm_drake.evaluation.harness import run_sweep, write_tables
    from f3rm_drake.evaluation.protocols import fewshot_trials, language_sessions
    from f3rm_drake.scenes import TASK_FAMILIES

    base = from_arguments(args, **{k: v for k, v in (("field", args.field), ("device", args.device)) if v})
    skipped, specs = {}, []
    for teacher in args.teacher:
        why = teacher_unavailable(teacher, args.protocol, base.device)
        if why:
            skipped[teacher] = f"skipped: {why}"
            print(f"[eval] skipping teacher {teacher}: {why}")
            continue
        if args.protocol == "fewshot":
            specs += fewshot_trials(teacher, args.scenes, tuple(args.tasks or TASK_FAMILIES), args.first_seed)
        else:
            specs += [{**s, "queries_per_scene": args.queries_per_scene}
                      for s in language_sessions(teacher, args.scenes, args.first_seed)]
    for teacher in dict.fromkeys(s["teacher"] for s in specs):  # one pipeline config per teacher, in order
        config = dataclasses.replace(base, teacher=teacher)
        mine = [s for s in specs if s["teacher"] == teacher]
        new = run_sweep(mine, args.out, config, workers=args.workers)
        errors = [r for r in new if r.get("status") == "error"]
        print(f"[eval] {teacher}: ran {len(new)} of {len(mine)} trials ({len(mine) - len(new)} already done)"
              + (f", {len(errors)} errors (retried on the next run): {errors[0]['error']}" if errors else ""))
    print(write_tables(args.out, args.protocol, skipped))
    print(f"records: {args.out / 'trials' / args.protocol}; tables: {args.out / (args.protocol + '.md')}, .csv")
    return 0
