"""Field benchmark: fusion build time / memory / quality, nerf time per step and to quality,
hash-grid vs frequency-only feature heads, scene size on disk.

``python -m f3rm_drake.bench field [--scan DIR --teacher NAME] [--views 50 --width 640 --height 360
--dim 384] [--nerf-steps N] [--device cuda] [--skip-nerf]``. Without ``--scan`` it uses the
analytic synthetic scene (``fields.synthetic``) with a synthetic teacher of ``--dim`` features.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from f3rm_drake.bench.common import PeakMemory, print_table
from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.fields.fusion import FusionConfig
from f3rm_drake.fields.heads import frequency_feature_head
from f3rm_drake.fields.nerf import NerfConfig, train_nerf_field
from f3rm_drake.fields.synthetic import FeatureFunction, synthetic_features, write_synthetic_scan
from f3rm_drake.fields.training import build_fusion_field, evaluate_field, field_bounds, split_frames


def _dir_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def _boundary_cosine(field, dataset, frames, features) -> float | None:
    """Mean feature cosine on teacher cells whose 3x3 neighbourhood spans two labels (object boundaries)."""
    if not dataset.has_labels:
        return None
    u, v = features.pixel_centres()
    cos = []
    for i in frames:
        lab = dataset.load_labels(i)[np.clip(v.astype(int), 0, dataset.intrinsics.height - 1),
                                     np.clip(u.astype(int), 0, dataset.intrinsics.width - 1)]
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
    p.add_argument("--device", default="cpu")
    p.add_argument("--skip-nerf", action="store_true")
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="f3rm_bench_field_"))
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

    # -- fusion: build time, peak memory, quality, size ------------------------------------------
    import open3d  # noqa: F401  (import time is not build time)

    for name, head in (("fusion (hash grid)", None), ("fusion (frequency only)", frequency_feature_head())):
        cfg = FusionConfig() if head is None else dataclasses.replace(FusionConfig(), feature_head=head)
        with PeakMemory() as mem:
            t0 = time.perf_counter()
            field = build_fusion_field(dataset, train, features.teacher, features, bounds, cfg, args.device,
                                       args.fusion_steps, progress=True)
            build = time.perf_counter() - t0
        field.quantize_().eval()
        t0 = time.perf_counter()
        m = evaluate_field(field, dataset, held, features)
        rows.append({"field": name, "build_s": build, "peak_rss_mb": mem.peak_mb, "psnr_db": m.get("psnr"),
                     "depth_med_mm": 1000 * m["depth_error_median_m"], "feat_cos": m.get("feature_cosine_mean"),
                     "feat_cos_boundary": _boundary_cosine(field, dataset, held, features),
                     "eval_s": time.perf_counter() - t0})
        if head is None:
            field.save(str(tmp / "scene_fusion"))
            rows[-1]["scene_mb"] = _dir_mb(tmp / "scene_fusion")
        print_table(rows[-1:])

    # -- scene size for a 768-d teacher -----------------------------------------------------------
    f768 = dataclasses.replace(features, features=np.zeros((len(dataset), 1, 1, 768), np.float16), feature_dim=768)
    small = dataclasses.replace(FusionConfig(), steps=0)
    field = build_fusion_field(dataset, train[:2], "size-768", f768, bounds, small, "cpu", 0, progress=False)
    field.save(str(tmp / "scene_768"))
    size_768 = _dir_mb(tmp / "scene_768")
    print(f"scene size on disk, 768-d teacher (fusion): {size_768:.1f} MB")

    # -- nerf at reduced resolution ---------------------------------------------------------------
    if not args.skip_nerf:
        cfg = NerfConfig(steps=args.nerf_steps, feature_steps=max(args.nerf_steps // 2, 1),
                         max_image_width=args.nerf_width)
        if args.device == "cpu":  # a lighter sampler so CPU steps stay short
            cfg = dataclasses.replace(cfg, rays_per_batch=1024, feature_rays_per_batch=2048, render_samples=256,
                                      occupancy_resolution=64)
        t0 = time.perf_counter()
        field = train_nerf_field(dataset, train, features.teacher, features, bounds, cfg, args.device,
                                 progress=True)
        total = time.perf_counter() - t0
        field.quantize_().eval()
        m = evaluate_field(field, dataset, held, features)
        rows.append({"field": f"nerf ({args.nerf_steps}+{cfg.feature_steps} steps, {args.nerf_width} px)",
                     "build_s": total, "s_per_step": total / (cfg.steps + cfg.feature_steps),
                     "psnr_db": m.get("psnr"), "depth_med_mm": 1000 * m["depth_error_median_m"],
                     "feat_cos": m.get("feature_cosine_mean"),
                     "feat_cos_boundary": _boundary_cosine(field, dataset, held, features)})
        field.save(str(tmp / "scene_nerf"))
        rows[-1]["scene_mb"] = _dir_mb(tmp / "scene_nerf")
    print_table(rows, title=f"field benchmark ({desc}, device {args.device})")
    return 0
