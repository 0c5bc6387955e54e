"""Registration benchmark: a scan with simulated pose error, its depth views registered
(``data.registration``), and fields built on the written, the registered and the true poses,
all evaluated at the TRUE held-out poses.

``python -m f3rm_drake.bench registration [--scan DIR] [--task mug_handle --seed 100 --views 50
--width 640 --height 360 --pose-noise 1.0 0.01 --noise-seed 0] [--teacher sim-oracle]
[--field fusion|nerf --nerf-steps 300 --nerf-feature-steps 300] [--device cuda]``. ``--scan``
must hold its true poses (``ground_truth.json["cameras"]["true_X_WC"]``, as written by
``f3rm-drake scan --pose-noise``); without it a generated scene is scanned with that noise.
``--field nerf`` trains ``nerf.cpu_config`` (on another device the paper's ``NerfConfig``) at the
scan's width (use ``--width 320 --height 180`` on a CPU) and adds a fourth field: the written poses
with the nerf's own SO3xR3 refinement.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from f3rm_drake.bench.common import print_table
from f3rm_drake.data.registration import register_views
from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.fields.bounded import BASELINE_TEACHERS
from f3rm_drake.fields.scene import quantize
from f3rm_drake.fields.training import build_fusion_field, evaluate_field, field_bounds, pose_refinement_report, \
    split_frames


def _scan(args, tmp: Path) -> Path:
    from f3rm_drake.systems.scan import run_scan
    from f3rm_drake.systems.scene_settle import generate_settled_scene

    scene = generate_settled_scene(args.task, args.seed, out_dir=tmp / "scene")
    return run_scan(scene, tmp / "scan", views=args.views, width=args.width, height=args.height,
                    pose_noise=tuple(args.pose_noise), seed=args.noise_seed, progress=True)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m f3rm_drake.bench registration", description=__doc__)
    p.add_argument("--scan", type=Path, default=None, help="a scan with its true poses in ground_truth.json")
    p.add_argument("--task", default="mug_handle", help="scene family of the generated scene")
    p.add_argument("--seed", type=int, default=100, help="scene seed")
    p.add_argument("--views", type=int, default=50)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--pose-noise", type=float, nargs=2, default=(1.0, 0.01), metavar=("ROT_DEG", "TRANS_M"))
    p.add_argument("--noise-seed", type=int, default=0)
    p.add_argument("--teacher", default="sim-oracle", help="teacher whose features the fields distil")
    p.add_argument("--field", choices=("fusion", "nerf"), default="fusion", help="the field built on each set of poses")
    p.add_argument("--nerf-steps", type=int, default=300, help="nerf: RGB steps")
    p.add_argument("--nerf-feature-steps", type=int, default=300, help="nerf: feature distillation steps")
    p.add_argument("--device", default="cpu", help="torch device of the teacher and the fields")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        scan = args.scan or _scan(args, Path(tmp))
        dataset = ScanDataset.load(scan)
        true = ((dataset.ground_truth or {}).get("cameras") or {}).get("true_X_WC")
        if true is None:
            raise SystemExit(f"{scan} has no true poses (ground_truth.json cameras.true_X_WC); "
                             "scan with `f3rm-drake scan --pose-noise ...`")
        truth = dataset.with_poses(dict(enumerate(np.asarray(true, dtype=float))))
        features = None
        if args.teacher not in BASELINE_TEACHERS:
            from f3rm_drake.teachers import extract_features

            features = extract_features(scan, args.teacher, progress=True, device=args.device)
        box = field_bounds(dataset)
        train, held = split_frames(len(dataset))
        t0 = time.perf_counter()
        registered = register_views(dataset, box, progress=True)
        register_s = time.perf_counter() - t0
        report = pose_refinement_report(dataset, registered)
        print_table([{"poses": k, **v} for k, v in report.items() if k != "refined_X_WC"],
                    title=f"registration of {len(dataset)} views in {register_s:.1f} s (error: against the true poses)")
        teacher = features.teacher if features else args.teacher
        builds = [("written (noisy)", dataset, False), ("registered", dataset.with_poses(registered), False),
                  ("true", truth, False)]
        if args.field == "nerf":
            from f3rm_drake.fields.nerf import device_config, train_nerf_field

            builds.insert(1, ("written + SO3xR3", dataset, True))
        rows = []
        for name, views, so3 in builds:
            t0 = time.perf_counter()
            if args.field == "fusion":
                field = build_fusion_field(views, train, teacher, features, box, device=args.device, progress=False)
            else:
                cfg = device_config(args.device, dataset.intrinsics.width, steps=args.nerf_steps,
                                    feature_steps=args.nerf_feature_steps, pose_refinement=so3)
                field = train_nerf_field(views, train, teacher, features, box, cfg, args.device, progress=True)
            build_s = time.perf_counter() - t0
            m = evaluate_field(quantize(field).eval(), truth, held, features)
            row = {"poses": name, "field_build_s": build_s, "psnr_db": m.get("psnr"),
                   "depth_med_mm": 1000 * m["depth_error_median_m"], "feat_cos": m.get("feature_cosine_mean"),
                   "feat_cos_object_mean": m.get("feature_cosine_object_mean")}
            if so3:  # where the nerf's own refinement left the training poses
                error = pose_refinement_report(dataset, field.refined_poses)["error_after"]
                row["poses"] += f" (left {error['rotation_deg_mean']:.2f} deg / {error['translation_mm_mean']:.1f} mm)"
            rows.append(row)
        print_table(rows, title=f"{args.field} fields on each set of poses, evaluated at the true held-out poses")
    return 0
