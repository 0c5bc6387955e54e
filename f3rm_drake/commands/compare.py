"""Two evaluations compared trial by trial: the counts over the trials both ran, and the exact McNemar test.

Trials pair by their spec: the few-shot record id, the language session id and query. With one
directory and two teachers, the same scenes pair across the teachers (the ids without the teacher)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dirs", nargs="+", type=Path, metavar="DIR",
                        help="evaluation directories: A and B, or one holding both teachers")
    parser.add_argument("--protocol", choices=("fewshot", "language"), default="fewshot",
                        help="(default: %(default)s)")
    parser.add_argument("--teacher", action="append", default=[],
                        help="only this teacher's trials; once per run (A then B) to compare two teachers")
    parser.epilog = ("b: trials only A succeeded in, c: only B; p: the two-sided exact McNemar test of b "
                     "against c (docs/evaluation.md).")


def _sides(dirs: list[Path], teachers: list[str]) -> list[tuple[Path, str | None]]:
    """(directory, teacher or None: every teacher) of runs A and B."""
    if len(dirs) == 1 and len(teachers) == 2:
        return [(dirs[0], teachers[0]), (dirs[0], teachers[1])]
    if len(dirs) == 2 and len(teachers) <= 2:
        per_run = {0: [None, None], 1: teachers * 2, 2: teachers}[len(teachers)]
        return list(zip(dirs, per_run))
    raise ValueError("give two directories (with at most two --teacher), or one directory and two --teacher")


def _trial_key(record: dict, protocol: str, with_teacher: bool) -> str:
    """The trial's spec id (language: its session's id and query), without the teacher part unless
    ``with_teacher``."""
    parts = (record["id"] if protocol == "fewshot" else record["session"]).split("/")
    if not with_teacher:
        parts = [p for i, p in enumerate(parts) if i != 1]  # "<protocol>/<teacher>/..." (protocols.py)
    key = "/".join(parts)
    return key if protocol == "fewshot" else f"{key}: {record['query']}"


def paired_records(out: Path, protocol: str, teacher: str | None, with_teacher: bool) -> dict[str, dict]:
    """The finished trials of ``teacher`` (None: all) in ``out``, by trial key."""
    from f3rm_drake.evaluation.harness import load_records

    return {_trial_key(r, protocol, with_teacher): r for r in load_records(out, protocol)
            if teacher is None or r["teacher"] == teacher}


def _outcome(record: dict) -> str:
    return f"{'success' if record['success'] else 'failure'} ({record['reason']})"


def run(args: argparse.Namespace) -> int:
    from f3rm_drake.evaluation.statistics import mcnemar_exact
    from f3rm_drake.evaluation.tables import count_cell

    sides = _sides(args.dirs, args.teacher)
    with_teacher = any(t is None for _, t in sides) or sides[0][1] == sides[1][1]
    a, b = (paired_records(d, args.protocol, t, with_teacher) for d, t in sides)
    keys = sorted(k for k in a if k in b)
    names = [f"{d}" + (f" ({t})" if t else "") for d, t in sides]
    if not keys:
        raise ValueError(f"no {args.protocol} trial of {names[0]} pairs with one of {names[1]}")
    changed = [k for k in keys if bool(a[k]["success"]) != bool(b[k]["success"])]
    only_a = sum(bool(a[k]["success"]) for k in changed)
    only_b = len(changed) - only_a
    print(f"{args.protocol}: {len(keys)} paired trials ({len(a) - len(keys)} only in A, "
          f"{len(b) - len(keys)} only in B: left out)")
    for label, name, records in (("A", names[0], a), ("B", names[1], b)):
        print(f"{label} {name}: {count_cell(sum(bool(records[k]['success']) for k in keys), len(keys))}")
    print(f"b (only A succeeded) = {only_a}, c (only B succeeded) = {only_b}, "
          f"exact McNemar p = {mcnemar_exact(only_a, only_b):.4g}")
    print(f"changed trials ({len(changed)}):" if changed else "no trial changed")
    for k in changed:
        print(f"  {k}: {_outcome(a[k])} -> {_outcome(b[k])}")
    return 0
