"""``f3rm-drake`` console script: one sub-command per pipeline stage."""

from __future__ import annotations

import argparse
import importlib
import sys

#: sub-command name -> module in ``f3rm_drake.commands`` (imported lazily, so a
#: heavy dependency of one stage never slows the others' start-up).
COMMANDS = {
    "scan": "scan",
    "align": "align",
    "teachers": "teachers",
    "features": "features",
    "train": "train",
    "view": "view",
    "task": "task",
    "grasp": "grasp",
    "execute": "execute",
    "eval": "evaluate",
    "demo": "demo",
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="f3rm-drake", description=__doc__)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    # Only the chosen sub-command's module is imported.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, module in COMMANDS.items():
        if name == chosen:
            mod = importlib.import_module(f"f3rm_drake.commands.{module}")
            p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
        else:
            sub.add_parser(name, help=f"(see f3rm-drake {name} --help)")
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError) as e:
        print(f"f3rm-drake {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
