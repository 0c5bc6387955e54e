"""The paper's experiments in simulation: few-shot (Table 1) and language (Table 2)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "run the few-shot or language evaluation (resumable; tables beside the paper's numbers)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--protocol", choices=("fewshot", "language"), required=True)
    parser.add_argument("--teacher", action="append", required=True,
                        help="teacher name (repeat for several rows), e.g. sim-oracle, density, rgb")
    parser.add_argument("--scenes", type=int, default=10,
                        help="test scenes per task (fewshot) or language scenes (default: %(default)s)")
    parser.add_argument("--tasks", nargs="*", default=None, help="few-shot tasks (default: all five)")
    parser.add_argument("--queries-per-scene", type=int, default=5, help="language queries per scene")
    parser.add_argument("--out", type=Path, required=True, help="evaluation directory (reused to resume)")
    parser.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    parser.add_argument("--field", default="fusion", choices=("fusion", "nerf"))
    parser.add_argument("--views", type=int, default=None, help="scan views (default: PipelineConfig's, 30)")
    parser.add_argument("--width", type=int, default=None, help="scan image width (default: 640)")
    parser.add_argument("--height", type=int, default=None, help="scan image height (default: 360)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--inference", action="append", default=[], metavar="KEY=VALUE",
                        help="override a grasping.InferenceConfig field for this protocol's inference, the value "
                             "as JSON or else a string (e.g. hand_floor=null, retrieval=text); repeatable. "
                             "Recorded in every trial; an --out made with other settings is refused")
    parser.add_argument("--fusion", action="append", default=[], metavar="KEY=VALUE",
                        help="override a fields.fusion.FusionConfig field of every fusion field this sweep trains "
                             "(e.g. steps=1000 rays_per_batch=256); repeatable. Cached fields trained otherwise are "
                             "retrained; recorded and checked like --inference")


def parse_overrides(items: list[str], config_class=None, flag: str = "--inference") -> dict:
    """``["key=value", ...]`` as a dict of overrides of the dataclass ``config_class`` (default
    ``InferenceConfig``): values JSON, else strings; only its scalar and tuple fields (no nested
    configs, no ``device``)."""
    import dataclasses
    import json

    if config_class is None:
        from f3rm_drake.grasping import InferenceConfig as config_class
    default_config = config_class()
    fields = {f.name: f for f in dataclasses.fields(config_class)
              if f.name != "device" and not dataclasses.is_dataclass(getattr(default_config, f.name))}
    defaults = {name: getattr(default_config, name) for name in fields}
    overrides = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in defaults:
            raise ValueError(f"{flag} {item!r}: expected KEY=VALUE with KEY one of "
                             f"{', '.join(sorted(defaults))}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        default = defaults[key]
        if value is None and default is not None and "None" not in str(fields[key].type):
            raise ValueError(f"{flag} {item!r}: {key} cannot be null (type {fields[key].type})")
        kind = {bool: bool, int: int, float: (int, float), str: str, tuple: list}.get(type(default))
        if value is not None and kind and (not isinstance(value, kind) or isinstance(value, bool) != (kind is bool)):
            raise ValueError(f"{flag} {item!r}: {key} must be of type {type(default).__name__} "
                             f"(default {default!r})")
        overrides[key] = tuple(value) if isinstance(value, list) else value
    return overrides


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
    from f3rm_drake.evaluation.harness import run_sweep, write_tables
    from f3rm_drake.evaluation.protocols import fewshot_trials, language_sessions
    from f3rm_drake.fields.fusion import FusionConfig
    from f3rm_drake.scenes import TASK_FAMILIES
    from f3rm_drake.systems.pipeline import PipelineConfig

    skipped, specs = {}, []
    for teacher in args.teacher:
        why = teacher_unavailable(teacher, args.protocol, args.device)
        if why:
            skipped[teacher] = f"skipped: {why}"
            print(f"[eval] skipping teacher {teacher}: {why}")
            continue
        if args.protocol == "fewshot":
            specs += fewshot_trials(teacher, args.scenes, tuple(args.tasks or TASK_FAMILIES))
        else:
            specs += [{**s, "queries_per_scene": args.queries_per_scene}
                      for s in language_sessions(teacher, args.scenes)]
    sizes = {k: v for k, v in (("views", args.views), ("width", args.width), ("height", args.height)) if v}
    overrides = parse_overrides(args.inference)
    fusion = parse_overrides(args.fusion, FusionConfig, "--fusion")
    if fusion and args.field != "fusion":
        raise ValueError(f"--fusion applies to --field fusion, not {args.field}")
    section = "inference" if args.protocol == "fewshot" else "language"  # the PipelineConfig field overridden
    configs = {}
    for teacher in dict.fromkeys(s["teacher"] for s in specs):  # one pipeline config per teacher, in order
        config = PipelineConfig(teacher=teacher, field=args.field, device=args.device, **sizes)
        setattr(config, section, {**getattr(config, section), **overrides})
        config.fusion = {**config.fusion, **fusion}
        configs[teacher] = config
    for teacher, config in configs.items():
        mine = [s for s in specs if s["teacher"] == teacher]
        new = run_sweep(mine, args.out, config, workers=args.workers)
        errors = [r for r in new if r.get("status") == "error"]
        print(f"[eval] {teacher}: ran {len(new)} of {len(mine)} trials ({len(mine) - len(new)} already done)"
              + (f", {len(errors)} errors (retried on the next run): {errors[0]['error']}" if errors else ""))
    print(write_tables(args.out, args.protocol, skipped))
    print(f"records: {args.out / 'trials' / args.protocol}; tables: {args.out / (args.protocol + '.md')}, .csv")
    return 0
