"""``python -m f3rm_drake.bench scan``: wall time and peak memory of a scan.

Each configuration (mode x image size) runs in its own process so its peak
memory is its own; the scene is generated once beforehand (not timed).
Defaults: 50 views of ``mug_handle`` seed 0, kinematic and dynamic, at
1280x720 and 640x360.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from f3rm_drake.bench.common import PeakMemory, print_table


def _parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m f3rm_drake.bench scan", description=__doc__)
    p.add_argument("--views", type=int, default=50)
    p.add_argument("--sizes", nargs="+", default=["1280x720", "640x360"], help="WxH image sizes")
    p.add_argument("--modes", nargs="+", default=["kinematic", "dynamic"], choices=["kinematic", "dynamic"])
    p.add_argument("--task", default="mug_handle")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="ignored: scans render with VTK (accepted for `bench all`)")
    p.add_argument("--one", nargs=4, metavar=("SCENE", "MODE", "SIZE", "OUT"), help=argparse.SUPPRESS)
    return p.parse_args(argv)


def _run_one(scene: str, mode: str, size: str, out: str, views: int) -> None:
    """Child process: one timed scan; prints a JSON line with the numbers."""
    from f3rm_drake.systems.scan import run_scan

    width, height = (int(x) for x in size.split("x"))
    with PeakMemory() as mem:
        t0 = time.perf_counter()
        run_scan(scene, out, views=views, width=width, height=height, mode=mode, progress=False)
        wall = time.perf_counter() - t0
    print(json.dumps({"wall_s": wall, "peak_mb": mem.peak_mb}))


def main(argv: list[str]) -> int:
    args = _parse_args(argv)
    if args.one:
        _run_one(*args.one, views=args.views)
        return 0
    from f3rm_drake.systems.scene_settle import generate_settled_scene

    rows = []
    with tempfile.TemporaryDirectory(prefix="f3rm_bench_scan_") as tmp:
        t0 = time.perf_counter()
        scene = generate_settled_scene(args.task, args.seed, out_dir=Path(tmp) / "scene")
        print(f"scene {args.task} seed {args.seed} generated in {time.perf_counter() - t0:.1f} s", flush=True)
        for mode in args.modes:
            for size in args.sizes:
                out = Path(tmp) / f"scan_{mode}_{size}"
                cmd = [sys.executable, "-m", "f3rm_drake.bench", "scan", "--views", str(args.views),
                       "--one", str(scene), mode, size, str(out)]
                done = subprocess.run(cmd, capture_output=True, text=True)
                if done.returncode != 0:
                    print(done.stderr[-2000:], file=sys.stderr)
                    return 1
                numbers = json.loads(done.stdout.strip().splitlines()[-1])
                rows.append({"mode": mode, "size": size, "views": args.views,
                             "wall_s": numbers["wall_s"], "s_per_view": numbers["wall_s"] / args.views,
                             "peak_rss_mb": numbers["peak_mb"]})
                print_table(rows[-1:])
    print_table(rows, title=f"scan benchmark ({args.views} views, {args.task} seed {args.seed})")
    return 0
