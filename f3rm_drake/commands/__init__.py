"""CLI sub-commands. Each module here defines ``HELP``, ``add_arguments(parser)``
and ``run(args) -> int``; ``f3rm_drake.cli`` lists them in ``COMMANDS``."""
