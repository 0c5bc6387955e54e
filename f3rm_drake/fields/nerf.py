"""The ``nerf`` field: a hash-grid RGB NeRF (nerfacto-like), then a distilled feature field.

Stage 1 fits density and colour to the scan's unmasked pixels (4096 rays per batch, Adam
lr 1e-2, distortion loss, an occupancy grid for empty-space skipping (or, with
``sampler="proposal"``, nerfacto's proposal networks to place the training samples), optional
SO3xR3 camera refinement for scans without depth; ``train_field`` registers a scan
with depth before). Stage 2 freezes the geometry and distils the teacher
into the feature head with one ray per feature cell (the intrinsics rescaled to
the feature grid, never upsampled features; see ``fields.distill``). The field
is bounded to the scan's box, so no scene contraction is needed.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import Any, Callable, ClassVar

import numpy as np
import torch
from tqdm import tqdm

from f3rm_drake.data.registration import RegistrationConfig
from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.fields.bounded import BoundedField, baseline_feature_dim
from f3rm_drake.fields.components.encodings import HashEncodingConfig, hash_encoding, resolve_hash_backend
from f3rm_drake.fields.components.heads import FieldHead, HeadConfig, mlp
from f3rm_drake.fields.components.proposals import (ProposalConfig, ProposalNetwork, interlevel_loss, packed,
                                                    propose)
from f3rm_drake.fields.components.rendering import (NEAR_PLANE, accumulate, camera_rays, composite_weights,
                                                    distortion_loss, ray_aabb, seen_cells)
from f3rm_drake.fields.distill import (READBACK_EVERY, DistillTerm, distill, feature_rays, make_optimizer,
                                      surface_samples)
from f3rm_drake.heap import retained_heap
from f3rm_drake.io import atomic_write_bytes
from f3rm_drake.teachers.base import FeatureMaps


@dataclasses.dataclass
class NerfConfig:
    """NeRF + feature-field settings (defaults: the paper's, see ``docs/fields.md``)."""

    kind: ClassVar[str] = "nerf"
    density_grid: HashEncodingConfig = dataclasses.field(
        default_factory=lambda: HashEncodingConfig(16, 2, 19, 16, 2048, init_scale=1e-4))
    geo_feature_dim: int = 15
    hidden_dim: int = 64
    feature_head: HeadConfig = dataclasses.field(default_factory=HeadConfig)
    steps: int = 2000
    feature_steps: int = 2000
    rays_per_batch: int = 4096
    feature_rays_per_batch: int = 4096
    lr: float = 1e-2
    distortion_weight: float = 0.002
    # Where stage 1 samples its rays: "occupancy" (uniform steps of ``render_samples`` in the occupied cells)
    # or "proposal" (nerfacto's proposal networks, ``proposal``). Rendering always marches the occupancy grid.
    sampler: str = "occupancy"
    proposal: ProposalConfig = dataclasses.field(default_factory=ProposalConfig)
    render_samples: int = 512  # fine samples across the diagonal of the given bounds
    occupancy_resolution: int = 128  # cells along the box's longest side (cubic cells)
    occupancy_every: int = 16
    occupancy_alpha: float = 0.01  # a cell is occupied when its (decayed max) alpha exceeds min(this, mean)
    occupancy_decay: float = 0.95
    warmup_steps: int = 64  # before the first occupancy update every cell is sampled; then all cells are
    occupancy_warmup_updates: int = 256  # re-evaluated until this step, a random quarter + the occupied after
    density_scale: float = 30.0  # 1/m; sigma = density_scale * exp(raw - 1)
    box_margin: float = 0.3  # m the NeRF box extends the given bounds in x, y (to hold the table around them)
    near_plane: float = NEAR_PLANE  # m; samples start this far from the camera (training and rendering)
    background: str = "random"  # colour behind the box while training: "random" per ray, or one "learned" colour
    # Refine the camera poses: a scan with depth is registered first (data.registration, as for fusion) and
    # trained on the registered poses; without depth the training poses get SO3xR3 corrections (``pose_lr``),
    # trained with the field. Each step's pose gradient is mostly noise, which Adam turns into steps of about
    # ``pose_lr``: the poses random-walk by ~pose_lr x sqrt(steps) (radians, metres), so the rate is low
    # (docs/notes/2026-12-18-nerf-pose-rate.md).
    pose_refinement: bool = False
    registration: RegistrationConfig = dataclasses.field(default_factory=RegistrationConfig)
    pose_lr: float = 1e-4
    samples_per_feature_ray: int = 2
    max_image_width: int = 640  # RGB supervision at most this wide (the paper: 640x480)
    checkpoint_every: int = 500
    hash_backend: str = "auto"  # hash grids: "auto" (tiny-cuda-nn on CUDA if importable, else torch), "torch", "tcnn"

    def __post_init__(self) -> None:
        if self.background not in ("random", "learned"):
            raise ValueError(f"NerfConfig.background must be 'random' or 'learned', not {self.background!r}")
        if self.sampler not in ("occupancy", "proposal"):
            raise ValueError(f"NerfConfig.sampler must be 'occupancy' or 'proposal', not {self.sampler!r}")
        if isinstance(self.proposal, dict):
            self.proposal = ProposalConfig(**self.proposal)


def cpu_config(max_image_width: int = 160, **overrides: Any) -> NerfConfig:
    """The paper's NeRF sized for a CPU at a reduced resolution: 1024 rays per step, a density grid
    of 12 levels up to 512 (finer cells than a ``max_image_width``-px pixel are never seen), 256
    samples across the bounds' diagonal, a 128-cell occupancy grid."""
    return dataclasses.replace(
        NerfConfig(), density_grid=HashEncodingConfig(12, 2, 19, 16, 512, init_scale=1e-4), rays_per_batch=1024,
        feature_rays_per_batch=2048, render_samples=256, warmup_steps=16, max_image_width=max_image_width,
        **overrides)


#: RGB supervision width of the CPU setting (``default_config``; docs/notes/2026-12-18-nerf-cpu-default-config.md).
CPU_IMAGE_WIDTH = 320


def default_config(device: str | torch.device = "cpu") -> NerfConfig:
    """What a nerf trains with unless told otherwise: the paper's ``NerfConfig`` on a GPU, ``cpu_config`` at
    ``CPU_IMAGE_WIDTH`` on a CPU (where the paper's setting is slow)."""
    return cpu_config(CPU_IMAGE_WIDTH) if torch.device(device).type == "cpu" else NerfConfig()


def device_config(device: str | torch.device, max_image_width: int, **overrides: Any) -> NerfConfig:
    """``cpu_config`` on a CPU, else the paper's ``NerfConfig``, at ``max_image_width`` (the benchmarks' choice)."""
    if torch.device(device).type == "cpu":
        return cpu_config(max_image_width, **overrides)
    return NerfConfig(max_image_width=max_image_width, **overrides)


def _trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return torch.exp(x.clamp(-15.0, 15.0))


def nerf_box(bounds: np.ndarray | torch.Tensor, margin: float) -> torch.Tensor:
    """The NeRF's box: ``bounds`` extended ``margin`` (m) in x and y.

    The cameras see the table around the workspace; outside the box only the learned
    background colour can explain it, so a box that stops at the workspace grows
    floaters on its faces (no contraction on a tabletop: a bigger box is enough).
    """
    box = torch.as_tensor(np.asarray(bounds), dtype=torch.float32).clone()
    box[0, :2] -= margin
    box[1, :2] += margin
    return box


def occupancy_shape(bounds: torch.Tensor, resolution: int) -> tuple[int, int, int]:
    """Cells per axis so that the longest side has ``resolution`` cells and cells are near cubic."""
    ext = (bounds[1] - bounds[0]).double()
    return tuple(max(1, int(round(float(e / ext.max()) * resolution))) for e in ext)


class NerfField(BoundedField):
    """Density hash grid + geometry MLP, view-independent colour MLP, hash-grid feature head."""

    kind = "nerf"

    def __init__(self, teacher: str, feature_dim: int, bounds, density_grid: HashEncodingConfig,
                 geo_feature_dim: int, hidden_dim: int, render_step: float, occupancy_resolution: int,
                 feature_head: HeadConfig | None, density_scale: float, near_plane: float = NEAR_PLANE) -> None:
        res = int(occupancy_resolution)
        bounds = torch.as_tensor(bounds, dtype=torch.float32)
        super().__init__(teacher, feature_dim, bounds, render_step, occupancy_shape(bounds, res), hidden_dim,
                         near_plane)
        self.config_args = {"density_grid": dataclasses.asdict(density_grid), "geo_feature_dim": geo_feature_dim,
                            "hidden_dim": hidden_dim, "render_step": render_step, "occupancy_resolution": res,
                            "density_scale": float(density_scale), "near_plane": self.near_plane}
        self.grid = hash_encoding(density_grid)
        self.geo_mlp = mlp(self.grid.output_dim, hidden_dim, 1, 1 + geo_feature_dim)
        self.color_mlp = mlp(geo_feature_dim, hidden_dim, 2, 3)
        self.background = torch.nn.Parameter(torch.zeros(3))  # colour of rays that leave the box
        self.feature_head = FieldHead(feature_head, feature_dim) if feature_head is not None else None
        # per-cell decayed maximum of the sampled alpha (Instant-NGP's density grid); not saved
        self.register_buffer("occupancy_alpha", torch.zeros(self.occupancy.occupied.shape), persistent=False)
        # the cells the training views see (``rendering.seen_cells``): only they may be occupied; not saved
        self.register_buffer("trainable", torch.ones(self.occupancy.occupied.shape, dtype=torch.bool),
                             persistent=False)

    def _geo(self, x01: torch.Tensor) -> torch.Tensor:
        return self.geo_mlp(self.grid(x01))

    def _sigma(self, geo: torch.Tensor) -> torch.Tensor:
        return _trunc_exp(geo[:, 0] - 1.0) * self.config_args["density_scale"]

    def _density(self, x01: torch.Tensor) -> torch.Tensor:
        return self._sigma(self._geo(x01))

    def _color(self, x01: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.color_mlp(self._geo(x01)[:, 1:]))

    def _density_and_color(self, x01: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        geo = self._geo(x01)
        return self._sigma(geo), torch.sigmoid(self.color_mlp(geo[:, 1:]))

    def _feature(self, x01: torch.Tensor) -> torch.Tensor:
        if self.feature_head is None:
            raise ValueError(f"this field was trained without a feature head (teacher {self.teacher!r})")
        return self.feature_head(x01)

    def _intermediate(self, x01: torch.Tensor) -> torch.Tensor:
        return self.geo_mlp[:-1](self.grid(x01))

    def config_dict(self) -> dict[str, Any]:
        return {"teacher": self.teacher, "feature_dim": self.feature_dim, "bounds": self.bounds.tolist(),
                **self.config_args,
                "feature_head": dataclasses.asdict(self.feature_head.config) if self.feature_head else None}

    @classmethod
    def from_config(cls, c: dict[str, Any]) -> "NerfField":
        return cls(c["teacher"], c["feature_dim"], c["bounds"], HashEncodingConfig(**c["density_grid"]),
                   c["geo_feature_dim"], c["hidden_dim"], c["render_step"], c["occupancy_resolution"],
                   HeadConfig.from_dict(c["feature_head"]) if c["feature_head"] is not None else None,
                   c.get("density_scale", c["occupancy_resolution"] / min(np.ptp(np.asarray(c["bounds"]), 0))),
                   c.get("near_plane", NEAR_PLANE))

    @torch.no_grad()
    def update_occupancy(self, alpha_threshold: float, decay: float = 0.95, all_cells: bool = True,
                         chunk: int = 65536, generator: torch.Generator | None = None) -> None:
        """Instant-NGP's occupancy update: alpha at a jittered point per cell, kept as a decayed maximum.

        Evaluates every trainable cell, or (``all_cells=False``) those among a random quarter plus
        the occupied ones; a cell is occupied when it is trainable and its value exceeds
        ``min(alpha_threshold, mean value)``. Random numbers come from the CPU ``generator``
        (default: torch's), so training can restore them.
        """
        occ, ema = self.occupancy, self.occupancy_alpha.view(-1)
        n = ema.numel()
        if all_cells:
            cells = torch.arange(n, device=ema.device)
        else:
            random = torch.randint(0, n, (n // 4,), generator=generator).to(ema.device)
            cells = torch.unique(torch.cat([random, occ.occupied.view(-1).nonzero().view(-1)]))
        cells = cells[self.trainable.view(-1)[cells]]
        pts = occ.cell_centres(cells)
        pts = pts + (torch.rand(pts.shape, generator=generator).to(pts) - 0.5) * occ.cell_size
        alpha = torch.cat([1 - torch.exp(-self.density(pts[s:s + chunk]) * self.render_step)
                           for s in range(0, len(pts), chunk)])
        ema[cells] = torch.maximum(ema[cells] * decay, alpha)
        occ.occupied.view(-1).copy_((ema > min(alpha_threshold, float(ema.mean()))) & self.trainable.view(-1))


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (N, 3, 3) of axis-angle vectors (N, 3) (Rodrigues)."""
    theta = w.norm(dim=-1, keepdim=True).clamp(min=1e-8)
    k = w / theta
    K = torch.zeros(w.shape[0], 3, 3, device=w.device, dtype=w.dtype)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(1, 2)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    return torch.eye(3, device=w.device, dtype=w.dtype) + s * K + (1 - c) * (K @ K)


class PoseRefinement(torch.nn.Module):
    """SO3 x R3 corrections of the training poses: X' = [R exp(w) | t + dt]."""

    def __init__(self, poses: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("poses", poses.float())
        self.delta = torch.nn.Parameter(torch.zeros(poses.shape[0], 6))

    def forward(self, frame_idx: torch.Tensor) -> torch.Tensor:
        X = self.poses[frame_idx]
        d = self.delta[frame_idx]
        R = X[:, :3, :3] @ so3_exp(d[:, :3])
        t = X[:, :3, 3:] + d[:, 3:, None]
        return torch.cat([torch.cat([R, t], 2), X[:, 3:]], 1)  # out of place: autograd needs R's inputs


def _checkpoint_path(out: Path) -> Path:
    return out.parent / f".{out.name}.checkpoint.pt"


@retained_heap()
def train_nerf_field(dataset: ScanDataset, frames: list[int], teacher: str, features: FeatureMaps | None,
                     bounds: np.ndarray, config: NerfConfig | None = None, device: str | torch.device = "cpu",
                     progress: bool = True, checkpoint_dir: Path | None = None, resume: bool = False, seed: int = 0,
                     on_step: Callable[[int, NerfField], None] | None = None) -> NerfField:
    """Stage 1 (RGB NeRF, ``config.steps``) then stage 2 (feature distillation, ``config.feature_steps``).

    ``on_step(step, field)`` is called after every stage-1 step (e.g. held-out metrics in a benchmark).
    """
    cfg = config or default_config(device)
    device = torch.device(device)
    torch.manual_seed(seed)
    bounds_t = nerf_box(bounds, cfg.box_margin)
    diag = float((bounds_t[1] - bounds_t[0]).norm())
    step_size = float(np.linalg.norm(np.ptp(np.asarray(bounds, dtype=float), 0))) / cfg.render_samples
    feature_dim = features.feature_dim if features is not None else baseline_feature_dim(teacher, cfg.hidden_dim)
    backend = resolve_hash_backend(cfg.hash_backend, device)
    field = NerfField(teacher, feature_dim, bounds_t, dataclasses.replace(cfg.density_grid, backend=backend),
                      cfg.geo_feature_dim, cfg.hidden_dim, step_size, cfg.occupancy_resolution,
                      cfg.feature_head.with_hash_backend(backend) if features is not None else None,
                      cfg.density_scale, cfg.near_plane).to(device)
    # RGB supervision at most max_image_width wide (intrinsics rescaled, images area-resampled)
    intr = dataset.intrinsics
    scale = min(1.0, cfg.max_image_width / intr.width)
    w, h = max(1, round(intr.width * scale)), max(1, round(intr.height * scale))
    intr_s = intr.scaled(w, h)
    import cv2

    images = torch.from_numpy(np.stack([cv2.resize(dataset.load_image(i), (w, h), interpolation=cv2.INTER_AREA)
                                        for i in frames])).reshape(-1, 3)  # (F * h * w, 3) uint8
    # rays are drawn among the pixels wholly inside their frame's mask
    masks = [dataset.load_mask(i) for i in frames]
    kept = torch.from_numpy(np.flatnonzero(np.stack([
        cv2.resize(m.astype(np.uint8) * 255, (w, h), interpolation=cv2.INTER_AREA) == 255
        for m in masks]))).to(torch.int32)
    if kept.numel() == 0:
        raise ValueError(f"the masks of scan {dataset.root} leave no pixel to train the nerf on")
    X_WCs = np.stack([dataset.frames[i].X_WC for i in frames])
    poses = PoseRefinement(torch.as_tensor(X_WCs)).to(device)
    field.trainable.copy_(seen_cells(field.occupancy, X_WCs, intr, masks, field.near_plane))
    field.occupancy.occupied &= field.trainable
    del masks
    dataset.decoded.clear()  # training reads no files: their memory goes to it
    params = [p for n, p in field.named_parameters() if not n.startswith("feature_head")]
    proposals = torch.nn.ModuleList(
        [ProposalNetwork(dataclasses.replace(g, backend=backend), cfg.proposal.hidden_dim, cfg.density_scale)
         for g in cfg.proposal.grids]).to(device) if cfg.sampler == "proposal" else None
    if proposals is not None:
        params += list(proposals.parameters())
    opt = make_optimizer(params, cfg.lr)
    pose_opt = make_optimizer(poses.parameters(), cfg.pose_lr) if cfg.pose_refinement else None
    start = 0
    ckpt = _checkpoint_path(checkpoint_dir) if checkpoint_dir is not None else None
    if resume:
        if ckpt is None or not ckpt.is_file():
            raise FileNotFoundError(f"no checkpoint to resume from ({ckpt}); train without --resume")
        state = torch.load(ckpt, map_location=device, weights_only=False)
        changed = sorted(k for k, v in _resumable_settings(cfg).items() if state.get("settings", {}).get(k, v) != v)
        if changed:
            raise ValueError(f"checkpoint {ckpt} was trained with other settings ({', '.join(changed)}): resume with "
                             "the ones it started with (the same flags), or train afresh without --resume")
        field.load_state_dict(state["field"])
        if proposals is not None:
            proposals.load_state_dict(state["proposals"])
        field.occupancy_alpha.copy_(state["occupancy_alpha"])
        poses.load_state_dict(state["poses"])
        opt.load_state_dict(state["opt"])
        if pose_opt is not None and state.get("pose_opt"):
            pose_opt.load_state_dict(state["pose_opt"])
        start = int(state["step"])
    gen = torch.Generator().manual_seed(seed)
    if resume and "rng" in state:  # the random stream as it was: a resumed run equals an uninterrupted one
        gen.set_state(state["rng"].cpu())  # map_location moved it with the rest
    bar = tqdm(range(start, cfg.steps), desc="nerf rgb", disable=not progress, initial=start, total=cfg.steps)
    for step in bar:
        if step >= cfg.warmup_steps and step % cfg.occupancy_every == 0:
            field.update_occupancy(cfg.occupancy_alpha, cfg.occupancy_decay,
                                   all_cells=step < cfg.occupancy_warmup_updates, generator=gen)
        pixel = kept[torch.randint(0, kept.numel(), (cfg.rays_per_batch,), generator=gen)].long()
        fi, rows, cols = pixel // (w * h), pixel % (w * h) // w, pixel % w
        target = images[pixel].to(device).float() / 255.0
        X = poses(fi.to(device))
        if pose_opt is None:
            X = X.detach()
        o, d, _ = camera_rays(X, intr_s, (cols.float() + 0.5).to(device), (rows.float() + 0.5).to(device))
        if proposals is None:
            r = field.render_rays(o, d, ("rgb",), return_samples=True)
        else:
            r = _render_proposed(field, proposals, cfg.proposal, o, d, cfg.proposal.anneal(step), gen)
        bg = torch.rand(len(o), 3, generator=gen).to(device) if cfg.background == "random" else \
            torch.sigmoid(field.background)
        rgb = r["rgb"] + (1 - r["accumulation"])[:, None] * bg
        ray_idx, t, weights, delta = r["samples"]
        loss = torch.mean((rgb - target) ** 2)
        if proposals is not None:
            loss = loss + cfg.proposal.interlevel_weight * r["interlevel"]
        if cfg.distortion_weight > 0:
            loss = loss + cfg.distortion_weight * distortion_loss(weights, t, delta, ray_idx, len(o), diag)
        opt.zero_grad(set_to_none=True)
        if pose_opt is not None:
            pose_opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if pose_opt is not None:
            pose_opt.step()
        if step % READBACK_EVERY == 0 or step == cfg.steps - 1:
            psnr = -10 * np.log10(max(float(torch.mean((rgb.detach() - target) ** 2)), 1e-10))
            bar.set_postfix(loss=f"{loss.item():.4g}", psnr=f"{psnr:.1f}", samples=len(ray_idx) // len(o))
        if on_step is not None:
            on_step(step + 1, field)
        if ckpt is not None and (step + 1) % cfg.checkpoint_every == 0 and step + 1 < cfg.steps:
            buf = io.BytesIO()
            torch.save({"step": step + 1, "settings": _resumable_settings(cfg), "field": field.state_dict(),
                        "proposals": proposals.state_dict() if proposals is not None else None,
                        "occupancy_alpha": field.occupancy_alpha, "poses": poses.state_dict(), "rng": gen.get_state(),
                        "opt": opt.state_dict(), "pose_opt": pose_opt.state_dict() if pose_opt else None}, buf)
            atomic_write_bytes(ckpt, buf.getvalue())
    if cfg.steps > 0:
        field.update_occupancy(cfg.occupancy_alpha, cfg.occupancy_decay, generator=gen)
    if cfg.pose_refinement:
        with torch.no_grad():
            refined = poses(torch.arange(len(frames), device=device)).cpu().double().numpy()
        field.refined_poses = dict(zip(frames, refined))
    if features is not None and cfg.feature_steps > 0:
        _distill_features(field, dataset, frames, features, cfg, device, progress, seed)
    if ckpt is not None and ckpt.is_file():
        ckpt.unlink()
    return field


def _render_proposed(field: NerfField, proposals: torch.nn.ModuleList, config: ProposalConfig,
                     origins: torch.Tensor, dirs: torch.Tensor, anneal: float,
                     generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Training rays rendered at proposal samples (``proposals.propose``) between the near plane and the box's
    far side: ``rgb``, ``accumulation``, the packed ``samples`` (ray_idx, t, weights, delta) and the
    ``interlevel`` loss."""
    n = origins.shape[0]
    near, far = ray_aabb(origins.detach(), dirs.detach(), field.bounds)
    near = near.clamp(min=field.near_plane)
    far = torch.maximum(far, near)  # a ray that misses the box gets empty bins

    def points01(ray_idx: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x01 = field.normalize(origins[ray_idx] + dirs[ray_idx] * t[:, None])
        return x01, field._inside(x01)

    edges, level_edges, level_weights = propose(proposals, config, points01, near, far, anneal, generator)
    ray_idx, t, delta = packed(edges)
    x01, inside = points01(ray_idx, t)
    sigma, rgb = field._density_and_color(x01)
    weights = composite_weights(torch.where(inside, sigma, torch.zeros_like(sigma)), delta, ray_idx, n)
    return {"rgb": accumulate(weights, rgb, ray_idx, n),
            "accumulation": torch.zeros(n, device=origins.device).index_add(0, ray_idx, weights),
            "samples": (ray_idx, t, weights, delta),
            "interlevel": interlevel_loss(edges, weights.view(n, -1), level_edges, level_weights)}


def _resumable_settings(cfg: NerfConfig) -> dict[str, Any]:
    """The settings a checkpoint records and a resumed run must share: all but the step counts."""
    return {k: repr(v) for k, v in dataclasses.asdict(cfg).items() if k not in ("steps", "feature_steps")}


def _distill_features(field: NerfField, dataset: ScanDataset, frames: list[int], features: FeatureMaps,
                      cfg: NerfConfig, device: torch.device, progress: bool, seed: int) -> None:
    """Stage 2: the teacher at patch resolution, geometry frozen, one ray per feature cell."""
    refined = np.stack([field.refined_poses[i] for i in frames]) if cfg.pose_refinement else None
    rays = feature_rays(dataset, frames, features, with_depth=False, poses=refined)  # from the refined poses
    for p in field.parameters():
        p.requires_grad_(False)
    pts, kept = surface_samples(field, rays, cfg.samples_per_feature_ray)
    for p in field.feature_head.parameters():
        p.requires_grad_(True)
    distill(list(field.feature_head.parameters()), [DistillTerm("feature", pts, kept.targets, field.feature)],
            cfg.feature_steps, cfg.feature_rays_per_batch, cfg.lr, device, progress, desc="nerf features",
            seed=seed)
