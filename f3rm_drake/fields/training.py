"""Training a field on a scan: ``train_field`` (scan + teacher features -> trained field, held-out metrics,
scene directory) and ``ensure_field`` (the scan's field loaded from its scene directory when that records the
same settings, else trained there)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
import warnings
from pathlib import Path
from typing import Any, Callable, ContextManager

import numpy as np
import torch

from f3rm_drake.data.alignment import scene_points
from f3rm_drake.data.registration import register_views, rigid_fit
from f3rm_drake.data.scan import ScanDataset, backproject_depth
from f3rm_drake.fields.bounded import BASELINE_TEACHERS, BoundedField, baseline_feature_dim
from f3rm_drake.fields.components.encodings import resolve_hash_backend
from f3rm_drake.fields.components.rendering import OccupancyGrid, image_pixels, seen_cells
from f3rm_drake.fields.distill import DistillTerm, depth_guided_samples, distill, feature_rays, pixel_rays
from f3rm_drake.fields.fusion import FusionConfig, FusionField, integrate_tsdf
from f3rm_drake.fields.nerf import NerfConfig, default_config, train_nerf_field
from f3rm_drake.fields.scene import CONFIG, field_dir, load_field, load_metrics, quantize, save_field
from f3rm_drake.frames import WORKSPACE_MAX, WORKSPACE_MIN, rotation_angle_deg
from f3rm_drake.teachers import FeatureMaps, extract_features, get_spec, load_features

FIELD_KINDS = ("fusion", "nerf")
#: Revision of each kind's training code, recorded in metrics.json; a field cached by an older revision is
#: stale. fusion 2: every view is integrated into every TSDF block; nerf 2: with pose refinement a scan with
#: depth is registered before training.
TRAINING_REVISION = {"fusion": 2, "nerf": 2}
#: Every HOLDOUT_EVERY-th frame (0, 10, 20, ...) is held out for the metrics.
HOLDOUT_EVERY = 10
#: The field's box extends this far below the workspace so it holds the table top (z = 0).
BELOW_WORKSPACE = 0.03


def split_frames(n: int, holdout_every: int = HOLDOUT_EVERY) -> tuple[list[int], list[int]]:
    """(train, held-out) frame indices; with fewer than 2 frames nothing is held out."""
    held = [i for i in range(n) if i % holdout_every == 0] if n >= 2 else []
    return [i for i in range(n) if i not in held], held


def workspace_of(dataset: ScanDataset) -> np.ndarray:
    """(2, 3) workspace box from the scan's ground truth, else the paper's workspace."""
    ws = (dataset.ground_truth or {}).get("workspace")
    if ws:
        return np.array([ws["min"], ws["max"]], dtype=float)
    return np.stack([WORKSPACE_MIN, WORKSPACE_MAX])


def field_bounds(dataset: ScanDataset) -> np.ndarray:
    """The field's box: the workspace, extended down to hold the table top."""
    b = workspace_of(dataset).copy()
    b[0, 2] -= BELOW_WORKSPACE
    return b


def validate_inputs(dataset: ScanDataset, kind: str, features: FeatureMaps | None, progress: bool = False) -> None:
    """Fails with a clear message on inputs training cannot use (before any training)."""
    if kind not in FIELD_KINDS:
        raise ValueError(f"unknown field kind {kind!r}; choose one of {', '.join(FIELD_KINDS)}")
    if kind == "fusion" and not dataset.has_depth:
        raise ValueError(f"the fusion field needs depth images but scan {dataset.root} has none for some frames; "
                         "use --field nerf for RGB-only scans")
    dataset.validate_images(progress)
    if features is None:
        return
    w, h = dataset.intrinsics.width, dataset.intrinsics.height
    if tuple(features.image_size) != (w, h):
        raise ValueError(f"teacher features were computed for {features.image_size[0]}x{features.image_size[1]} "
                         f"images but scan {dataset.root} is {w}x{h}; recompute them (`f3rm-drake features`)")
    if features.features.ndim != 4 or features.features.shape[0] != len(dataset):
        raise ValueError(f"teacher features hold {features.features.shape[0]} frames but the scan has "
                         f"{len(dataset)}; recompute them")
    if features.features.shape[-1] != features.feature_dim:
        raise ValueError(f"teacher features have dimension {features.features.shape[-1]}, "
                         f"metadata says {features.feature_dim}")


#: A scan whose unmasked depth points fall in the field's box less often than this is refused.
MIN_DEPTH_IN_BOX = 0.02


def check_scan_sees_box(dataset: ScanDataset, box: np.ndarray) -> None:
    """Fails before training when the scan cannot hold the field's box ``box`` (2, 3): no view
    sees it, or almost none of its depth points (without depth: of its point cloud's) lies in it.
    A real scan's world frame (``world_from_nerf``), depth units or workspace are then most likely wrong.
    Warns when fewer than half of the views see the box."""
    hint = ("the poses must be in the robot base frame W in metres (transforms.json `world_from_nerf` maps "
            "them there; `f3rm-drake align --data DIR` finds one from the depth or the point cloud), and the "
            "workspace is the paper's unless ground_truth.json gives one (docs/scan.md)")
    intr = dataset.intrinsics
    cells = OccupancyGrid(torch.as_tensor(box, dtype=torch.float32), (8, 8, 8))
    whole_image = [np.ones((intr.height, intr.width), dtype=bool)]
    seeing = sum(bool(seen_cells(cells, frame.X_WC[None], intr, whole_image, near=0.0).any())
                 for frame in dataset.frames)
    box_text = np.array2string(np.asarray(box), precision=3, separator=", ").replace("\n", "")
    if seeing == 0:
        raise ValueError(f"no view of scan {dataset.root} sees the field's box {box_text}: {hint}")
    if seeing < len(dataset) / 2:
        warnings.warn(f"only {seeing} of the {len(dataset)} views of scan {dataset.root} see the field's box")
    if not dataset.has_depth and dataset.point_cloud is None:
        return
    pts = scene_points(dataset, stride=8)  # the depth's points, else the point cloud's
    share = ((pts >= box[0]) & (pts <= box[1])).all(1).mean() if len(pts) else 1.0
    if share >= MIN_DEPTH_IN_BOX:
        return
    if not dataset.has_depth:
        raise ValueError(f"only {100 * share:.1f} % of the points of the point cloud {dataset.point_cloud.path} lie "
                         f"in the field's box {box_text}: {hint}")
    distance = np.median(np.concatenate([  # for the hint on depth units
        np.linalg.norm(backproject_depth(dataset.load_masked_depth(i), intr, f.X_WC, stride=8)[0] - f.X_WC[:3, 3],
                       axis=1) for i, f in enumerate(dataset.frames)]))
    raise ValueError(f"only {100 * share:.1f} % of the depth points of scan {dataset.root} lie in the field's box "
                     f"{box_text} (their median distance from the camera is {distance:.3g} m): check "
                     f"depth_unit_scale_factor ({dataset.depth_scale} m per unit); {hint}")


def _resolve_teacher(dataset: ScanDataset, teacher: str | FeatureMaps) -> tuple[str, FeatureMaps | None]:
    if isinstance(teacher, FeatureMaps):
        return teacher.teacher, teacher
    if teacher in BASELINE_TEACHERS:
        return teacher, None
    return teacher, load_features(dataset, teacher)


def build_fusion_field(dataset: ScanDataset, frames: list[int], teacher: str, features: FeatureMaps | None,
                       bounds: np.ndarray, config: FusionConfig | None = None, device: str | torch.device = "cpu",
                       progress: bool = True, seed: int = 0) -> FusionField:
    """TSDF geometry from ``frames``' depth, then colour (+ features) distilled into hash-grid heads
    (``config.steps`` steps)."""
    cfg = config or FusionConfig()
    sdf, grid_bounds = integrate_tsdf(dataset, frames, bounds, cfg.voxel_size, cfg.trunc_voxels, cfg.depth_max,
                                      progress)
    feature_dim = features.feature_dim if features is not None else \
        baseline_feature_dim(teacher, cfg.color_head.hidden_dim)
    with torch.random.fork_rng(devices=[]):  # the heads' initial weights from ``seed``; the caller's RNG untouched
        torch.default_generator.manual_seed(seed)  # the CPU one (the heads are built on the CPU)
        backend = resolve_hash_backend(cfg.hash_backend, device)
        field = FusionField(teacher, feature_dim, grid_bounds, sdf.shape, cfg.trunc_voxels * cfg.voxel_size,
                            cfg.sigma_max, cfg.surface_width, cfg.color_head.with_hash_backend(backend),
                            cfg.feature_head.with_hash_backend(backend) if features is not None else None).to(device)
    field.set_sdf(torch.from_numpy(sdf).to(device))
    rng = np.random.default_rng(seed)
    pts, rgb_rays = depth_guided_samples(field, pixel_rays(dataset, frames, cfg.color_rays_per_view, rng, True),
                                         cfg.samples_per_ray, cfg.depth_window)
    terms = [DistillTerm("rgb", pts, rgb_rays.targets, field.color)]
    params = list(field.color_head.parameters())
    if features is not None:
        pts, f_rays = depth_guided_samples(field, feature_rays(dataset, frames, features, True),
                                           cfg.samples_per_ray, cfg.depth_window)
        terms.append(DistillTerm("feature", pts, f_rays.targets, field.feature))
        params += list(field.feature_head.parameters())
    dataset.decoded.clear()  # distillation reads no files: their memory goes to it
    distill(params, terms, cfg.steps, cfg.rays_per_batch, cfg.lr, device, progress, desc="fusion heads",
            seed=seed)
    return field


def _cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.cosine_similarity(a.float(), b.float(), dim=-1, eps=1e-8)


@torch.no_grad()
def evaluate_field(field: BoundedField, dataset: ScanDataset, frames: list[int], features: FeatureMaps | None,
                   max_width: int = 160) -> dict[str, Any]:
    """Held-out quality: RGB PSNR, depth error, feature cosine (see ``docs/fields.md#held-out-metrics``).

    RGB and depth are rendered at every ``stride``-th pixel (``stride = W // max_width``);
    with depth, PSNR counts pixels whose true surface is inside the field's box
    (``psnr_all`` counts all) and the depth error those inside the workspace;
    feature cosine is over teacher cells whose true surface is inside the box. On a scan with
    label images, ``feature_cosine_by_object`` is that cosine per ground-truth object and
    ``feature_cosine_object_mean`` their mean: a field that gives a small object a big
    neighbour's feature fails it while the cell mean, dominated by the table, barely moves.
    Masked pixels (the scan's ``mask_path``) count nowhere.
    """
    if not frames:
        return {"heldout_frames": []}
    intr = dataset.intrinsics
    stride = max(1, intr.width // max_width)
    box = field.bounds.cpu().numpy()
    ws = workspace_of(dataset)
    se_box, se_all, depth_err, cos, cos_labels = [], [], [], [], []
    u, v = image_pixels(intr, stride)
    rows, cols = intr.pixel_index(u.numpy(), v.numpy())
    for i in frames:
        X_WC = dataset.frames[i].X_WC
        r = field.render_pixels(X_WC, intr, u, v, ("rgb", "depth"))
        gt_rgb = torch.from_numpy(dataset.load_image(i)[rows, cols].astype(np.float32) / 255.0)
        frame_mask = dataset.load_mask(i)
        frame_depth = dataset.load_depth(i) if dataset.frames[i].depth_path is not None else None
        unmasked = frame_mask[rows, cols]
        se = ((r["rgb"].cpu().clamp(0, 1) - gt_rgb) ** 2).mean(-1)
        se_all.append(se[torch.from_numpy(unmasked)])
        if frame_depth is not None:
            gt_d = frame_depth[rows, cols]
            pts = _backproject(X_WC, intr, u.numpy(), v.numpy(), gt_d)
            in_box = unmasked & (gt_d > 0) & np.all((pts >= box[0]) & (pts <= box[1]), -1)
            in_ws = unmasked & (gt_d > 0) & np.all((pts >= ws[0]) & (pts <= ws[1]), -1)
            se_box.append(se[torch.from_numpy(in_box)])
            depth_err.append(np.abs(r["depth"].cpu().numpy() - gt_d)[in_ws])
        if features is not None and field.teacher not in BASELINE_TEACHERS:
            fu, fv = features.pixel_centres()
            fu_t, fv_t = torch.as_tensor(fu, dtype=torch.float32), torch.as_tensor(fv, dtype=torch.float32)
            rf = field.render_pixels(X_WC, intr, fu_t, fv_t, ("feature", "accumulation"))
            c = _cosine(rf["feature"].cpu(), torch.from_numpy(np.asarray(features.features[i], dtype=np.float32)))
            f_rows, f_cols = intr.pixel_index(fu, fv)
            mask = frame_mask[f_rows, f_cols]
            if frame_depth is not None:
                gt_d = frame_depth[f_rows, f_cols]
                pts = _backproject(X_WC, intr, fu, fv, gt_d)
                mask &= (gt_d > 0) & np.all((pts >= box[0]) & (pts <= box[1]), -1)
            else:
                mask &= rf["accumulation"].cpu().numpy() > 0.5
            cos.append(c[torch.from_numpy(mask)])
            if dataset.has_labels:
                cos_labels.append(dataset.load_labels(i)[f_rows, f_cols][mask])
    psnr = lambda se: float(-10 * torch.log10(torch.cat(se).mean().clamp(min=1e-10))) if se else None  # noqa: E731
    out: dict[str, Any] = {"heldout_frames": frames, "eval_stride": stride,
                           "psnr": psnr(se_box) if se_box else psnr(se_all), "psnr_all": psnr(se_all)}
    if depth_err:
        e = np.concatenate(depth_err)
        out["depth_error_median_m"] = float(np.median(e)) if e.size else None
        out["depth_error_mean_m"] = float(np.mean(e)) if e.size else None
    if cos:
        c = torch.cat(cos)
        out["feature_cosine_mean"] = float(c.mean()) if c.numel() else None
        if cos_labels and c.numel():
            out["feature_cosine_by_object"] = _cosine_by_object(c.numpy(), np.concatenate(cos_labels), dataset)
            out["feature_cosine_object_mean"] = float(np.mean(list(out["feature_cosine_by_object"].values())))
    return out


def _cosine_by_object(cos: np.ndarray, labels: np.ndarray, dataset: ScanDataset) -> dict[str, float]:
    """Mean cosine of the cells of each ground-truth object (its parts together; not the background)."""
    objects = {int(k): e.get("object", str(k)) if isinstance(e, dict) else str(k)
               for k, e in (dataset.ground_truth or {}).get("labels", {}).items()}
    ids, inverse = np.unique(labels, return_inverse=True)
    names = np.array([objects.get(int(i), str(int(i))) for i in ids])[inverse.reshape(-1)]
    return {name: float(cos[names == name].mean()) for name in sorted(set(names.tolist()) - {"background"})}


def _backproject(X_WC: np.ndarray, intr, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
    x = (u - intr.cx) / intr.fx * depth
    y = (v - intr.cy) / intr.fy * depth
    p = np.stack([x, y, depth], -1)
    return p @ X_WC[:3, :3].T + X_WC[:3, 3]


def _pose_errors(X_a: np.ndarray, X_b: np.ndarray) -> dict[str, float]:
    """Mean rotation (deg) and translation (mm) between two stacks of poses (N, 4, 4)."""
    angle = [rotation_angle_deg(a[:3, :3], b[:3, :3]) for a, b in zip(X_a, X_b)]
    return {"rotation_deg_mean": float(np.mean(angle)),
            "translation_mm_mean": float(1000 * np.linalg.norm(X_a[:, :3, 3] - X_b[:, :3, 3], axis=1).mean())}


def pose_refinement_report(dataset: ScanDataset, refined: dict[int, np.ndarray]) -> dict[str, Any]:
    """The refined poses (``refined_X_WC``, frame index -> 4x4), how far refinement moved
    them, and, where the scan has its true poses (a simulated scan with pose noise:
    ``cameras.true_X_WC`` in its ground truth), their mean error before and after; also after the
    rigid motion of all cameras that best aligns their centres with the true ones (refinement
    cannot see a motion of the whole scan, ``drift``)."""
    frames = sorted(refined)
    written = np.stack([dataset.frames[i].X_WC for i in frames])
    after = np.stack([refined[i] for i in frames])
    report: dict[str, Any] = {"refined_X_WC": {str(i): refined[i].tolist() for i in frames},
                              "correction": _pose_errors(written, after)}
    true = ((dataset.ground_truth or {}).get("cameras") or {}).get("true_X_WC")
    if true is not None:
        true = np.asarray(true, dtype=float)[frames]
        report["error_before"], report["error_after"] = _pose_errors(written, true), _pose_errors(after, true)
        T = rigid_fit(after[:, :3, 3], true[:, :3, 3])
        report["error_after_aligned"] = _pose_errors(T @ after, true)
        report["drift"] = _pose_errors(T[None], np.eye(4)[None])
    return report


def effective_config(field: str, config: FusionConfig | NerfConfig | None = None,
                     device: str | torch.device = "cpu") -> FusionConfig | NerfConfig:
    """The settings a ``train_field`` call trains with: ``config``, by default the kind's (for a nerf
    ``nerf.default_config(device)``)."""
    if config is not None:
        return config
    return FusionConfig() if field == "fusion" else default_config(device)


def trained_with(scene_dir: str | Path, config: FusionConfig | NerfConfig, device: str | torch.device = "cpu") -> bool:
    """Whether the scene directory's ``metrics.json`` records exactly these settings, its kind's current
    ``TRAINING_REVISION`` and the hash grid backend the settings pick on ``device`` (a cached field trained
    otherwise is stale). A setting added after the field was trained counts as its default (new settings
    default to the behaviour before them; fields without a recorded backend have PyTorch grids)."""
    metrics = load_metrics(scene_dir) or {}
    recorded = metrics.get("config")
    if not isinstance(recorded, dict) or metrics.get("revision", 1) != TRAINING_REVISION.get(metrics.get("field")):
        return False
    if metrics.get("hash_backend", "torch") != resolve_hash_backend(config.hash_backend, device):
        return False
    as_json = lambda c: json.loads(json.dumps(dataclasses.asdict(c)))  # noqa: E731 (tuples as lists)
    return _with_defaults(recorded, as_json(type(config)())) == as_json(config)


def _with_defaults(recorded: dict, defaults: dict) -> dict:
    """``recorded`` with the keys it lacks taken from ``defaults`` (nested dicts merged)."""
    out = dict(recorded)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(value, dict) and isinstance(out[key], dict):
            out[key] = _with_defaults(out[key], value)
    return out


def train_field(scan_dir: str | Path, teacher: str | FeatureMaps, field: str = "fusion",
                device: str | torch.device = "cpu", out: str | Path | None = None, *,
                config: FusionConfig | NerfConfig | None = None, resume: bool = False, progress: bool = True,
                bounds: np.ndarray | None = None, evaluate: bool = True, seed: int = 0,
                downscale: int | None = None) -> BoundedField:
    """Trains a field on a scan and (with ``out``) writes its scene directory.

    ``teacher``: a teacher registry name (features from ``teachers.load_features``),
    a baseline name (``density``, ``rgb``, ``intermediate``), or ``FeatureMaps``.
    ``field``: ``fusion`` (needs depth) or ``nerf``. ``config``: the ``FusionConfig`` or ``NerfConfig`` it
    trains with, steps included (default: ``effective_config``). ``resume`` continues a ``nerf`` run from
    ``out``'s checkpoint. ``downscale``: read the scan at 1/N of its size (``ScanDataset.load``; default:
    nerfstudio's ``images_N`` choice). With pose refinement (either config's ``pose_refinement``) the
    refined poses go to the metrics. On a scan with depth every view is registered first
    (``data.registration``; a nerf then trains on the registered poses without its own SO3xR3 refinement)
    and the field is evaluated at the registered poses; a nerf on a scan without depth refines its
    training poses by SO3xR3 while it trains.
    """
    scan_dir = Path(scan_dir)
    dataset = ScanDataset.load(scan_dir, downscale=downscale)
    teacher_name, features = _resolve_teacher(dataset, teacher)
    validate_inputs(dataset, field, features, progress)
    train, held = split_frames(len(dataset))
    box = np.asarray(bounds, dtype=float) if bounds is not None else field_bounds(dataset)
    check_scan_sees_box(dataset, box)
    device = torch.device(device)
    t0 = time.perf_counter()
    if field == "fusion" and resume:
        raise ValueError("--resume applies to the nerf field only (fusion builds in seconds)")
    cfg = effective_config(field, config, device=device)
    # every view, the held-out ones too: they are evaluated at their registered poses
    refined = register_views(dataset, box, cfg.registration, progress) \
        if cfg.pose_refinement and dataset.has_depth else None
    views = dataset.with_poses(refined) if refined else dataset  # the poses the field is built and evaluated with
    if field == "fusion":
        result: BoundedField = build_fusion_field(views, train, teacher_name, features, box, cfg, device,
                                                  progress, seed)
    else:
        # registered poses are not refined again (the photometric refinement is for scans without depth)
        result = train_nerf_field(views, train, teacher_name, features, box,
                                  dataclasses.replace(cfg, pose_refinement=False) if refined else cfg, device,
                                  progress, checkpoint_dir=Path(out) if out is not None else None, resume=resume,
                                  seed=seed)
    if refined:
        result.refined_poses = refined
    build_s = time.perf_counter() - t0
    quantize(result).eval()
    result.scan_path = str(scan_dir.resolve())
    metrics: dict[str, Any] = {"format": "f3rm-drake-field-metrics", "version": 1, "field": field,
                               "revision": TRAINING_REVISION[field],
                               "teacher": teacher_name, "train_frames": len(train), "build_seconds": build_s,
                               "downscale": dataset.downscale,
                               "device": str(device), "hash_backend": resolve_hash_backend(cfg.hash_backend, device)}
    metrics["config"] = dataclasses.asdict(cfg)
    if result.refined_poses:
        metrics["pose_refinement"] = pose_refinement_report(dataset, result.refined_poses)
    if evaluate:
        metrics.update(evaluate_field(result, views, held, features))
    if out is not None:
        save_field(result, out, metrics=metrics)
    result.metrics = metrics
    return result


def ensure_field(scan_dir: str | Path, teacher: str, config: FusionConfig | NerfConfig,
                 device: str | torch.device = "cpu", out: str | Path | None = None, *, progress: bool = False,
                 evaluate: bool = False,
                 timer: Callable[[str], ContextManager[Any]] | None = None) -> BoundedField:
    """The scan's field of ``teacher`` trained with ``config`` (its kind: ``config.kind``), loaded from its
    scene directory ``out`` (default ``scene.field_dir(scan_dir, teacher, config.kind)``) when that records
    these settings (``trained_with``), else trained and written there: the teacher's features extracted
    first (``teachers.extract_features``, for a teacher that is no field baseline), then ``train_field``.
    ``timer(stage)``, when given, times the extraction (stage "teacher") and the training ("field")."""
    out = Path(out) if out is not None else field_dir(scan_dir, teacher, config.kind)
    if (out / CONFIG).is_file() and trained_with(out, config, device):
        return load_field(out, device=device)
    timer = timer or (lambda stage: contextlib.nullcontext())
    if get_spec(teacher).kind != "field":
        with timer("teacher"):
            extract_features(scan_dir, teacher, progress=progress, device=device)
    with timer("field"):
        return train_field(scan_dir, teacher, config.kind, device=device, out=out, config=config,
                           progress=progress, evaluate=evaluate)
