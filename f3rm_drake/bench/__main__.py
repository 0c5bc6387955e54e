"""``python -m f3rm_drake.bench {scan,teachers,field,registration,grasp,trial,cluster,all,nerf-peer,queries,
segmentation} [args]``.

Each benchmark module in this package defines ``main(argv) -> int`` and prints
its numbers (wall time, throughput, peak memory) as a table. ``all`` runs the
first seven. The others run only when named: ``nerf-peer`` (the nerf against
nerfstudio's nerfacto, which it installs in a venv of its own; needs ``--scan``),
``queries`` (inference time per query on the evaluation's own scans) and
``segmentation`` (a teacher's text segmentation, 2D and 3D).
"""

from __future__ import annotations

import importlib
import sys

BENCHES = ["scan", "teachers", "field", "registration", "grasp", "trial", "cluster"]
#: Benchmarks that ``all`` leaves out.
NAMED_ONLY = ["nerf-peer", "queries", "segmentation"]


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in BENCHES + NAMED_ONLY + ["all"]:
        print(__doc__)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    names = BENCHES if argv[0] == "all" else [argv[0]]
    rc = 0
    for name in names:
        print(f"== bench {name} ==", flush=True)
        rc |= importlib.import_module(f"f3rm_drake.bench.{name.replace('-', '_')}").main(argv[1:])
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
