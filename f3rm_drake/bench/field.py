"""Field benchmark: fusion build time / memory / quality, nerf time per step and to quality,
hash-grid vs frequency-only feature heads, scene size on disk.

``python -m f3rm_drake.bench field [--scan DIR --teacher NAME] [--views 50 --width 640 --height 360
--dim 384] [--nerf-steps N] [--device cuda] [--skip-nerf]``. Without ``--scan`` it uses the
analytic synthetic scene (``fields.synthetic``) with a synthetic teacher of ``--dim`` features.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from f3rm_drake.bench.common import PeakMemory, print_table
from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.fields.components.heads import frequency_feature_head
from f3rm_drake.fields.fusion import FusionConfig
from f3rm_drake.fields.nerf import NerfConfig, device_config, train_nerf_field
from f3rm_drake.fields.scene import quantize, save_field
from f3rm_drake.fields.synthetic import FeatureFunction, synthetic_features, write_synthetic_scan
from f3rm_drake.fields.training import (build_fusion_field, evaluate_field, field_bounds, pose_refinement_report,
                                        split_frames)


def _dir_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def _boundary_cosine(field, dataset, frames, features) -> float | None:
    """Mean feature cosine on teacher cells whose 3x3 neighbourhood spans two labels (object boundaries)."""
    if not dataset.has_labels:
        return None
    u, v = features.pixel_centres()
    cos = []
    for i in frames:
        lab = dataset.load_labels(i)[dataset.intrinsics.pixel_index(u, v)]
        pad = np.pad(lab, 1, mode="edge")
        nb = np.stack([pad[1 + di:pad.shape[0] - 1 + di, 1 + dj:pad.shape[1] - 1 + dj]
                       for di in (-1, 0, 1) for dj in (-1, 0, 1)])
        edge = (nb != lab).any(0) & (lab > 0)
        if not edge.any():
            continue
        r = field.render_pixels(dataset.frames[i].X_WC, dataset.intrinsics, torch.as_tensor(u[edge]).float(),
                                torch.as_tensor(v[edge]).float(), ("feature",))
        t = torch.from_numpy(np.asarray(features.features[i], dtype=np.float32)[edge])
        cos.append(torch.nn.functional.cosine_similarity(r["feature"].cpu(), t, -1))
    return float(torch.cat(cos).mean()) if cos else None


def nerf_overrides(items: list[str]) -> dict:
    """``FIELD=VALUE`` strings (a JSON value, or a bare string) as ``NerfConfig`` overrides."""
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        if key not in {f.name for f in dataclasses.fields(NerfConfig)} or not value:
            raise SystemExit(f"--nerf-set {item!r}: expected FIELD=VALUE with a NerfConfig field")
        try:
            out[key] = json.loads(value)
        except ValueError:  # a bare string, e.g. sampler=proposal
            out[key] = value
    return out


def _bench_nerf(args, dataset: ScanDataset, features, tmp: Path) -> dict:
    """nerf at a reduced resolution: s per step, held-out metrics every ``--nerf-eval-every`` steps
    (first step / training seconds at which each target is met), then the feature stage."""
    if args.nerf_scan is not None:
        dataset, features = ScanDataset.load(args.nerf_scan), None
    train, held = split_frames(len(dataset))
    steps = args.nerf_steps
    overrides = dict(steps=steps, feature_steps=max(steps // 2, 1), **nerf_overrides(args.nerf_set))
    cfg = device_config(args.device, args.nerf_width, **overrides)
    eval_width = max(dataset.intrinsics.width // 2, 1)  # every 2nd pixel
    clock = {"train": 0.0, "last": time.perf_counter()}
    curve, reached = [], {}
    targets = {"psnr_db": lambda m: m["psnr_db"] >= 28.0, "depth_1cm": lambda m: m["depth_med_mm"] <= 10.0}

    def on_step(step: int, field) -> None:
        now = time.perf_counter()
        clock["train"] += now - clock["last"]
        if step % args.nerf_eval_every == 0 or step == steps:
            m = evaluate_field(field, dataset, held, None, max_width=eval_width)
            row = {"step": step, "train_s": clock["train"], "psnr_db": m.get("psnr"),
                   "depth_med_mm": 1000 * m["depth_error_median_m"] if m.get("depth_error_median_m") else None}
            curve.append(row)
            for name, ok in targets.items():
                if name not in reached and row["depth_med_mm"] is not None and ok(row):
                    reached[name] = (step, round(clock["train"], 1))
            print_table([row])
        clock["last"] = time.perf_counter()

    teacher = features.teacher if features is not None else "density"
    bounds = field_bounds(dataset)
    t0 = time.perf_counter()
    field = train_nerf_field(dataset, train, teacher, features, bounds, cfg, args.device, progress=True,
                             on_step=on_step)
    feature_s = time.perf_counter() - clock["last"]
    quantize(field).eval()
    m = evaluate_field(field, dataset, held, features)
    print_table(curve, title="nerf held-out metrics during stage 1 (every 2nd pixel; train_s excludes evaluation)")
    per_frame = []
    for i in held:
        mi = evaluate_field(field, dataset, [i], None, max_width=eval_width)
        depth_mm = 1000 * mi["depth_error_median_m"] if mi.get("depth_error_median_m") else None
        per_frame.append({"frame": i, "psnr_db": mi.get("psnr"), "depth_med_mm": depth_mm})
    print_table(per_frame, title="final nerf, per held-out frame (every 2nd pixel)")
    if field.refined_poses:
        report = pose_refinement_report(dataset, field.refined_poses)
        print_table([{"poses": k, **v} for k, v in report.items() if k != "refined_X_WC"],
                    title="pose refinement, training frames (error: against the scan's true poses)")
    row = {"field": f"nerf ({steps}+{cfg.feature_steps} steps, {args.nerf_width} px)",
           "build_s": clock["train"] + feature_s, "rgb_s_per_step": clock["train"] / max(steps, 1),
           "feature_stage_s": feature_s, "psnr_db": m.get("psnr"),
           "depth_med_mm": 1000 * m["depth_error_median_m"], "feat_cos": m.get("feature_cosine_mean"),
           "reached (step, s)": reached or None, "wall_s": time.perf_counter() - t0}
    if features is not None:
        row["feat_cos_boundary"] = _boundary_cosine(field, dataset, held, features)
    save_field(field, tmp / "scene_nerf")
    row["scene_mb"] = _dir_mb(tmp / "scene_nerf")
    return row


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m f3rm_drake.bench field", description=__doc__)
    p.add_argument("--scan", type=Path, default=None)
    p.add_argument("--teacher", default=None, help="teacher with cached features in --scan")
    p.add_argument("--views", type=int, default=50)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=360)
    p.add_argument("--dim", type=int, default=384)
    p.add_argument("--fusion-steps", type=int, default=None)
    p.add_argument("--nerf-steps", type=int, default=300)
    p.add_argument("--nerf-width", type=int, default=160, help="nerf image width on CPU (reduced resolution)")
    p.add_argument("--nerf-eval-every", type=int, default=100,
                   help="held-out RGB / depth metrics every N nerf steps (time to quality; not counted as training)")
    p.add_argument("--nerf-only", action="store_true", help="only the nerf part")
    p.add_argument("--nerf-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a NerfConfig field (JSON value), e.g. box_margin=0.2 or background=learned")
    p.add_argument("--nerf-scan", type=Path, default=None,
                   help="train the nerf on this scan instead (e.g. a Drake scan; RGB and depth metrics only)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--skip-nerf", action="store_true")
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="f3rm_bench_field_"))
    if args.nerf_only and args.nerf_scan is not None:
        nerf_scan = ScanDataset.load(args.nerf_scan)
        desc = f"{len(nerf_scan)} views {nerf_scan.intrinsics.width}x{nerf_scan.intrinsics.height}"
        print_table([_bench_nerf(args, nerf_scan, None, tmp)],
                    title=f"nerf benchmark ({args.nerf_scan}: {desc}, device {args.device})")
        return 0
    if args.scan is None:
        scan = write_synthetic_scan(tmp / "scan", args.views, args.width, args.height)
        dataset = ScanDataset.load(scan)
        features = synthetic_features(dataset, FeatureFunction(args.dim))
    else:
        from f3rm_drake.teachers import load_features

        scan, dataset = args.scan, ScanDataset.load(args.scan)
        features = load_features(scan, args.teacher)
    train, held = split_frames(len(dataset))
    bounds = field_bounds(dataset)
    rows = []
    hf, wf = features.features.shape[1:3]
    desc = f"{len(dataset)} views {dataset.intrinsics.width}x{dataset.intrinsics.height}, D={features.feature_dim}, "\
           f"{hf}x{wf} cells"
    print(f"scene: {'synthetic' if args.scan is None else scan} ({desc}); threads {torch.get_num_threads()}")

    if args.nerf_only:
        print_table([_bench_nerf(args, dataset, features, tmp)], title=f"nerf benchmark ({desc}, device {args.device})")
        return 0

    # -- fusion: build time, peak memory, quality, size ------------------------------------------
    import open3d  # noqa: F401  (import time is not build time)

    for name, head in (("fusion (hash grid)", None), ("fusion (frequency only)", frequency_feature_head())):
        cfg = FusionConfig() if head is None else dataclasses.replace(FusionConfig(), feature_head=head)
        if args.fusion_steps is not None:
            cfg = dataclasses.replace(cfg, steps=args.fusion_steps)
        dataset = ScanDataset.load(scan)  # each build decodes the files itself, as from a fresh process
        with PeakMemory(args.device) as mem:
            t0 = time.perf_counter()
            field = build_fusion_field(dataset, train, features.teacher, features, bounds, cfg, args.device,
                                       progress=True)
            build = time.perf_counter() - t0
        quantize(field).eval()
        t0 = time.perf_counter()
        m = evaluate_field(field, dataset, held, features)
        rows.append({"field": name, "build_s": build, "peak_rss_mb": mem.peak_mb,
                     **({"peak_gpu_mb": mem.peak_gpu_mb} if mem.peak_gpu_mb is not None else {}),
                     "psnr_db": m.get("psnr"),
                     "depth_med_mm": 1000 * m["depth_error_median_m"], "feat_cos": m.get("feature_cosine_mean"),
                     "feat_cos_objects": m.get("feature_cosine_object_mean"),
                     "feat_cos_boundary": _boundary_cosine(field, dataset, held, features),
                     "eval_s": time.perf_counter() - t0})
        if head is None:
            save_field(field, tmp / "scene_fusion")
            rows[-1]["scene_mb"] = _dir_mb(tmp / "scene_fusion")
        print_table(rows[-1:])

    # -- scene size for a 768-d teacher -----------------------------------------------------------
    f768 = dataclasses.replace(features, features=np.zeros((len(dataset), 1, 1, 768), np.float16), feature_dim=768)
    small = dataclasses.replace(FusionConfig(), steps=0)
    field = build_fusion_field(dataset, train[:2], "size-768", f768, bounds, small, "cpu", progress=False)
    save_field(field, tmp / "scene_768")
    size_768 = _dir_mb(tmp / "scene_768")
    print(f"scene size on disk, 768-d teacher (fusion): {size_768:.1f} MB")

    # -- nerf at reduced resolution ---------------------------------------------------------------
    if not args.skip_nerf:
        rows.append(_bench_nerf(args, dataset, features, tmp))
    print_table(rows, title=f"field benchmark ({desc}, device {args.device})")
    return 0
