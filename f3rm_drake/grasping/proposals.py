"""Where the search starts: the workspace voxel grid, its occupied voxels, the feature cache, rotation proposals."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from f3rm_drake.grasping.collision import free_poses, lifted
from f3rm_drake.grasping.optimisation import Cost, evaluate
from f3rm_drake.grasping.poses import uniform_rotations
from f3rm_drake.grasping.run import InferenceRun
from f3rm_drake.grasping.task import alpha_from_density
from f3rm_drake.grasping.voxels import FeatureCache, orthonormal_basis


@dataclasses.dataclass
class VoxelGrid:
    """The workspace's voxel centres ``origin + spacing * ijk`` (ijk < ``shape``) and f_alpha at the
    voxels the feature cache holds (flat indices ``ids``, x-major)."""

    origin: torch.Tensor
    spacing: float
    shape: list[int]
    ids: torch.Tensor
    features: torch.Tensor

    def pieces(self, voxels: torch.Tensor) -> torch.Tensor:
        """(N,) label of the piece of 26-connected ``voxels`` (grid centres) each belongs to."""
        from scipy import ndimage

        ijk = torch.round((voxels - self.origin.to(voxels)) / self.spacing).long().cpu().numpy()
        grid = np.zeros(self.shape, dtype=bool)
        grid[tuple(ijk.T)] = True
        labels, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
        return torch.as_tensor(labels[tuple(ijk.T)], device=voxels.device)

    def connected(self, voxels: torch.Tensor, seed: int) -> torch.Tensor:
        """(N,) mask of the ``voxels`` (grid centres) 26-connected to ``voxels[seed]`` through one another."""
        piece = self.pieces(voxels)
        return piece == piece[seed]


@torch.no_grad()
def occupied_voxels(run: InferenceRun) -> tuple[torch.Tensor, torch.Tensor, VoxelGrid]:
    """Workspace voxel centres with alpha >= alpha_free, their f_alpha, and the grid (with the cache's voxels)."""
    cfg, h = run.cfg, run.cfg.voxel_size
    lo, hi = (torch.as_tensor(b, dtype=run.dtype) for b in cfg.workspace)
    b = run.field.bounds.detach().cpu().to(run.dtype)
    lo, hi = torch.maximum(lo, b[0]), torch.minimum(hi, b[1])
    axes = [torch.arange(float(lo[i]) + h / 2, float(hi[i]), h, dtype=run.dtype) for i in range(3)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    run.counts["voxels"] = len(grid)
    keep_alpha = min(cfg.cache_alpha, cfg.alpha_free) if cfg.feature_cache else cfg.alpha_free
    ids, alphas = [], []
    for i in range(0, len(grid), cfg.chunk_points):
        a = alpha_from_density(run.field.density(grid[i:i + cfg.chunk_points].to(run.device)).to(run.dtype), h)
        sel = torch.nonzero(a >= keep_alpha)[:, 0]
        ids.append(i + sel)
        alphas.append(a[sel])
    ids, alphas = torch.cat(ids), torch.cat(alphas)
    x = grid.to(run.device)[ids]
    fa = torch.cat([run.alpha_features(x[i:i + cfg.chunk_points]) for i in range(0, len(x), cfg.chunk_points)]) \
        if len(x) else torch.zeros(0, run.field.feature_dim, dtype=run.dtype, device=run.device)
    occupied = alphas >= cfg.alpha_free
    run.counts["occupied_voxels"] = int(occupied.sum())
    voxel_grid = VoxelGrid(torch.stack([a[0] for a in axes]), h, [len(a) for a in axes], ids, fa)
    return x[occupied], fa[occupied], voxel_grid


def build_cache(run: InferenceRun, grid: VoxelGrid, vectors: torch.Tensor) -> FeatureCache | None:
    """The grid's f_alpha on a basis spanning ``vectors`` (rows) and the scene's main directions
    (None without ``feature_cache``)."""
    cfg = run.cfg
    if not cfg.feature_cache:
        return None
    V = orthonormal_basis(vectors, cfg.subspace_dim)
    if cfg.scene_pca_dim and len(grid.features):
        rest = grid.features - (grid.features @ V) @ V.T
        _, vecs = torch.linalg.eigh((rest.T @ rest).double())
        V = torch.linalg.qr(torch.cat([V, vecs[:, -cfg.scene_pca_dim:].to(V.dtype)], 1))[0]
    cache = FeatureCache(grid.origin.to(run.device), grid.spacing, grid.shape, grid.ids, grid.features, V)
    run.counts["cache_voxels"], run.counts["cache_dim"] = len(grid.ids), V.shape[1]
    return cache


def propose(run: InferenceRun, voxels: torch.Tensor, query_points: torch.Tensor, cost: Cost
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``rotations_per_voxel`` random rotations per voxel, raised above the floor and scored; the best
    ``max_poses`` (whose hand is free with ``collision_before_optimisation``) as (t, R0, cost).

    With ``screen_points``, all are first scored at that many of the query points and only the best
    ``screen_keep`` scored at all of them."""
    cfg = run.cfg
    gen = torch.Generator().manual_seed(cfg.seed)
    n_r = cfg.rotations_per_voxel
    R0 = uniform_rotations(len(voxels) * n_r, gen).to(run.device, run.dtype)
    t = lifted(cfg, voxels.repeat_interleave(n_r, dim=0), R0)
    run.counts["proposals"] = len(t)
    if cfg.screen_points is not None and cfg.screen_points < len(query_points) and len(t) > cfg.screen_keep:
        idx = torch.linspace(0, len(query_points) - 1, cfg.screen_points, device=query_points.device).round().long()
        coarse = evaluate(run, t, R0, torch.zeros_like(t), query_points[idx], cost.at(idx), backward=False)
        screened = torch.argsort(coarse, stable=True)[:cfg.screen_keep]
        t, R0 = t[screened], R0[screened]
        run.counts["proposals_screened"] = len(t)
    scores = evaluate(run, t, R0, torch.zeros_like(t), query_points, cost, backward=False)
    order = torch.argsort(scores, stable=True)
    if cfg.collision_before_optimisation:  # as the public code
        free, run.counts["proposals_checked"], run.counts["proposals_below_floor"] = free_poses(
            run, t[order], R0[order], cfg.max_poses)
        run.counts["proposals_free"] = len(free)
        keep = order[free] if len(free) else order[: cfg.max_poses]  # all collide: the result says so
    else:
        keep = order[: cfg.max_poses]
    return t[keep], R0[keep], scores[keep]
