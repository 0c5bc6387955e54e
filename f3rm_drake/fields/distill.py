"""Distillation of 2D supervision (colour, teacher features) into field heads.

Geometry is frozen while a head is distilled, so each supervising ray's
volume-rendering weights are fixed: they are computed once, and the rendered
value is estimated from ``k`` samples at the weight quantiles of the ray
(``acc * mean_i head(x_i)``; see ``rendering.weight_quantile_samples``). A
step then costs ``k`` head evaluations per ray instead of a full ray march.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import torch
import torch._dynamo  # noqa: F401  (torch.optim imports it lazily; importing it after Drake's VTK segfaults)
from tqdm import tqdm

from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.fields.bounded import BoundedField
from f3rm_drake.fields.rendering import camera_rays, composite_weights, sample_rays, weight_quantile_samples
from f3rm_drake.teachers.base import FeatureMaps


@dataclasses.dataclass
class RaySet:
    """Supervising rays: world origins / unit directions, targets, and the observed depth."""

    origins: torch.Tensor  # (R, 3)
    dirs: torch.Tensor  # (R, 3)
    targets: torch.Tensor  # (R, C), fp16 for features
    depth_t: torch.Tensor | None = None  # (R,) observed distance along the ray, 0 = none

    def subset(self, keep: torch.Tensor) -> "RaySet":
        return RaySet(self.origins[keep], self.dirs[keep], self.targets[keep],
                      None if self.depth_t is None else self.depth_t[keep])


def _frame_rays(dataset: ScanDataset, i: int, u: np.ndarray, v: np.ndarray, targets: torch.Tensor,
                with_depth: bool) -> RaySet:
    o, d, z_per_t = camera_rays(dataset.frames[i].X_WC, dataset.intrinsics,
                                torch.as_tensor(u, dtype=torch.float32), torch.as_tensor(v, dtype=torch.float32))
    depth_t = None
    if with_depth:
        depth = dataset.load_depth(i)
        rows = np.clip(np.floor(v).astype(int), 0, depth.shape[0] - 1).reshape(-1)
        cols = np.clip(np.floor(u).astype(int), 0, depth.shape[1] - 1).reshape(-1)
        depth_t = torch.as_tensor(depth[rows, cols]) / z_per_t
    return RaySet(o.contiguous(), d, targets, depth_t)


def _cat(sets: list[RaySet]) -> RaySet:
    return RaySet(torch.cat([s.origins for s in sets]), torch.cat([s.dirs for s in sets]),
                  torch.cat([s.targets for s in sets]),
                  None if sets[0].depth_t is None else torch.cat([s.depth_t for s in sets]))


def feature_rays(dataset: ScanDataset, frames: list[int], features: FeatureMaps, with_depth: bool) -> RaySet:
    """One ray per teacher feature cell of each frame (patch resolution), target = the cell's feature."""
    u, v = features.pixel_centres()
    sets = [_frame_rays(dataset, i, u, v, torch.from_numpy(np.asarray(features.features[i], dtype=np.float16))
                        .reshape(-1, features.feature_dim), with_depth) for i in frames]
    return _cat(sets)


def pixel_rays(dataset: ScanDataset, frames: list[int], per_view: int, generator: np.random.Generator,
               with_depth: bool) -> RaySet:
    """``per_view`` random pixels of each frame, target = RGB in [0, 1]."""
    w, h = dataset.intrinsics.width, dataset.intrinsics.height
    sets = []
    for i in frames:
        flat = generator.choice(w * h, size=min(per_view, w * h), replace=False)
        rows, cols = flat // w, flat % w
        rgb = torch.from_numpy(dataset.load_image(i)[rows, cols].astype(np.float32) / 255.0)
        sets.append(_frame_rays(dataset, i, cols + 0.5, rows + 0.5, rgb, with_depth))
    return _cat(sets)


@torch.no_grad()
def surface_samples(field: BoundedField, rays: RaySet, k: int, min_accumulation: float = 0.5,
                    chunk: int = 8192) -> tuple[torch.Tensor, RaySet]:
    """``k`` points per ray at the quantiles of its rendering weights (full occupancy-guided march).

    For the rays that hit (accumulation > ``min_accumulation``); returns ((R', k, 3) points, kept rays).
    """
    dev = field.bounds.device
    all_t, keep = [], []
    for s in range(0, rays.origins.shape[0], chunk):
        o, d = rays.origins[s:s + chunk].to(dev), rays.dirs[s:s + chunk].to(dev)
        ray_idx, t, delta = sample_rays(o, d, field.occupancy, field.render_step)
        w = composite_weights(field.density(o[ray_idx] + d[ray_idx] * t[:, None]), delta, ray_idx, o.shape[0])
        tk, acc = weight_quantile_samples(w, t, ray_idx, o.shape[0], k)
        all_t.append(tk.cpu())
        keep.append((acc > min_accumulation).cpu())
    return _points(rays, torch.cat(all_t), torch.cat(keep))


@torch.no_grad()
def depth_guided_samples(field: BoundedField, rays: RaySet, k: int, half_width: float = 0.008,
                         window_samples: int = 16, min_accumulation: float = 0.5,
                         chunk: int = 65536) -> tuple[torch.Tensor, RaySet]:
    """Like :func:`surface_samples` but renders only the observed depth +- ``half_width``.

    ``window_samples`` evenly spaced samples cover the window; rays without depth,
    or whose surface is not inside the window, are dropped.
    """
    dev = field.bounds.device
    offsets = torch.linspace(-half_width, half_width, window_samples, device=dev)
    delta = float(offsets[1] - offsets[0])
    all_t, keep = [], []
    for s in range(0, rays.origins.shape[0], chunk):
        o, d = rays.origins[s:s + chunk].to(dev), rays.dirs[s:s + chunk].to(dev)
        dt = rays.depth_t[s:s + chunk].to(dev)
        t = dt[:, None] + offsets  # (R, n)
        sigma = field.density((o[:, None] + d[:, None] * t[..., None]).reshape(-1, 3)).reshape(t.shape)
        alpha = 1 - torch.exp(-sigma * delta)
        trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1)
        cw = torch.cumsum(alpha * trans, 1)
        acc = cw[:, -1]
        q = (torch.arange(k, device=dev, dtype=cw.dtype) + 0.5) / k
        idx = torch.searchsorted(cw.contiguous(), (q[None] * acc[:, None]).contiguous()).clamp(max=window_samples - 1)
        all_t.append(torch.gather(t, 1, idx).cpu())
        keep.append(((acc > min_accumulation) & (dt > 0)).cpu())
    return _points(rays, torch.cat(all_t), torch.cat(keep))


def _points(rays: RaySet, t: torch.Tensor, keep: torch.Tensor) -> tuple[torch.Tensor, RaySet]:
    rays = rays.subset(keep)
    return rays.origins[:, None, :] + rays.dirs[:, None, :] * t[keep][..., None], rays


@dataclasses.dataclass
class DistillTerm:
    """One supervised head: fixed sample points (R, k, 3), targets (R, C), and the head."""

    name: str
    points: torch.Tensor
    targets: torch.Tensor
    predict: Callable[[torch.Tensor], torch.Tensor]  # world points (N, 3) -> (N, C)


def make_optimizer(params, lr: float) -> torch.optim.Optimizer:
    """Adam as in nerfstudio (eps 1e-15), fused (one kernel over all tensors, ~10x faster on CPU here)."""
    params = [p for p in params if p.requires_grad]
    try:
        return torch.optim.Adam(params, lr=lr, eps=1e-15, fused=bool(params))
    except (RuntimeError, TypeError):  # a device without fused Adam
        return torch.optim.Adam(params, lr=lr, eps=1e-15)


def distill(params, terms: list[DistillTerm], steps: int, rays_per_batch: int, lr: float,
            device: torch.device | str, progress: bool = True, desc: str = "distil",
            seed: int = 0) -> list[float]:
    """Adam on the mean squared error of every term; lr decays x0.1 over the run. Returns the loss history."""
    opt = make_optimizer(params, lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.1 ** (s / max(steps, 1)))
    gen = torch.Generator().manual_seed(seed)
    terms = [t for t in terms if t.points.shape[0] > 0]
    history = []
    bar = tqdm(range(steps), desc=desc, disable=not progress, leave=False)
    for _ in bar:
        loss = torch.zeros((), device=device)
        for term in terms:
            idx = torch.randint(0, term.points.shape[0], (min(rays_per_batch, term.points.shape[0]),), generator=gen)
            pts = term.points[idx].to(device)
            pred = term.predict(pts.reshape(-1, 3)).reshape(*pts.shape[:2], -1).mean(1)
            loss = loss + torch.mean((pred - term.targets[idx].to(device, torch.float32)) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        history.append(loss.item())
        bar.set_postfix(loss=f"{history[-1]:.4g}")
    return history
