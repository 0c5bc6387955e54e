"""Field inspection without Drake: surface point clouds and their colourings (RGB, feature PCA, text similarity)."""

from __future__ import annotations

import numpy as np
import torch

from f3rm_drake.fields.base import FeatureField


@torch.no_grad()
def surface_points(field: FeatureField, voxel: float = 0.0075, alpha_min: float = 0.5,
                   max_points: int = 200_000, chunk: int = 65536) -> torch.Tensor:
    """Centres of the voxels (size ``voxel``) over the field's bounds with alpha >= ``alpha_min``."""
    lo, hi = field.bounds[0], field.bounds[1]
    axes = [torch.arange(float(lo[k]) + voxel / 2, float(hi[k]), voxel, device=lo.device) for k in range(3)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    keep = torch.cat([field.alpha(grid[s:s + chunk], voxel) >= alpha_min for s in range(0, len(grid), chunk)])
    pts = grid[keep]
    if len(pts) > max_points:
        pts = pts[torch.randperm(len(pts), device=pts.device)[:max_points]]
    return pts


@torch.no_grad()
def batched(fn, x: torch.Tensor, chunk: int = 65536) -> torch.Tensor:
    """``fn`` applied to ``x`` in chunks of rows."""
    return torch.cat([fn(x[s:s + chunk]) for s in range(0, len(x), chunk)]) if len(x) else fn(x)


def pca_colors(features: torch.Tensor) -> np.ndarray:
    """(N, 3) RGB in [0, 1] from the first three principal components (robustly scaled)."""
    f = features.float() - features.float().mean(0)
    _, _, v = torch.pca_lowrank(f, q=min(3, f.shape[1]), center=False)
    p = (f @ v).cpu().numpy()
    if p.shape[1] < 3:
        p = np.concatenate([p, np.zeros((len(p), 3 - p.shape[1]))], 1)
    lo, hi = np.percentile(p, 2, axis=0), np.percentile(p, 98, axis=0)
    return np.clip((p - lo) / np.maximum(hi - lo, 1e-8), 0, 1)


def similarity(features: torch.Tensor, text_embedding: torch.Tensor) -> np.ndarray:
    """Cosine similarity (N,) of each feature with one text embedding."""
    f = torch.nn.functional.normalize(features.float(), dim=-1)
    q = torch.nn.functional.normalize(text_embedding.float().reshape(-1).to(f.device), dim=0)
    return (f @ q).cpu().numpy()


def heatmap_colors(values: np.ndarray) -> np.ndarray:
    """(N, 3) turbo colours of ``values`` scaled to their 1..99th percentile."""
    import matplotlib

    lo, hi = np.percentile(values, 1), np.percentile(values, 99)
    return matplotlib.colormaps["turbo"](np.clip((values - lo) / max(hi - lo, 1e-8), 0, 1))[:, :3]
