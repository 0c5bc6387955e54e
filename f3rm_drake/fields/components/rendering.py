"""Rays, occupancy-guided sampling and volume rendering of packed samples.

Samples are *packed*: one flat list over all rays of a batch, sorted by ray and
then by distance, with ``ray_idx`` naming each sample's ray (as nerfacc does).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from f3rm_drake.data.scan import CameraIntrinsics


def camera_rays(X_WC: np.ndarray | torch.Tensor, intrinsics: CameraIntrinsics, u: torch.Tensor,
                v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World rays through pixel coordinates (u, v) (pixel centres at integer + 0.5).

    ``X_WC``: one (4, 4) OpenCV camera-to-world pose, or (N, 4, 4), one per pixel; a
    tensor keeps gradients (pose refinement). Returns origins (N, 3), unit
    directions (N, 3) and ``z_per_t`` (N,): optical-axis depth per unit of ray distance.
    """
    dev, dt = u.device, u.dtype
    X = X_WC if isinstance(X_WC, torch.Tensor) else torch.as_tensor(np.asarray(X_WC), dtype=dt, device=dev)
    X = X.to(device=dev, dtype=dt)
    d_cam = torch.stack([(u.reshape(-1) - intrinsics.cx) / intrinsics.fx,
                         (v.reshape(-1) - intrinsics.cy) / intrinsics.fy,
                         torch.ones_like(u.reshape(-1))], dim=-1)
    d_cam = d_cam / d_cam.norm(dim=-1, keepdim=True)
    if X.dim() == 2:
        return X[:3, 3].expand_as(d_cam), d_cam @ X[:3, :3].T, d_cam[:, 2]
    return X[:, :3, 3], torch.einsum("nij,nj->ni", X[:, :3, :3], d_cam), d_cam[:, 2]


def image_pixels(intrinsics: CameraIntrinsics, stride: int = 1, device="cpu",
                 dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """(H', W') pixel-centre coordinates u, v of every ``stride``-th pixel of an image."""
    us = torch.arange(0, intrinsics.width, stride, device=device, dtype=dtype) + 0.5
    vs = torch.arange(0, intrinsics.height, stride, device=device, dtype=dtype) + 0.5
    vv, uu = torch.meshgrid(vs, us, indexing="ij")
    return uu, vv


def ray_aabb(origins: torch.Tensor, dirs: torch.Tensor, bounds: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances of rays through the box ``bounds`` (2, 3); exit <= entry on a miss."""
    inv = 1.0 / torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    t0 = (bounds[0] - origins) * inv
    t1 = (bounds[1] - origins) * inv
    return torch.minimum(t0, t1).amax(-1), torch.maximum(t0, t1).amin(-1)


class OccupancyGrid(torch.nn.Module):
    """A boolean grid of cells over ``bounds`` that may hold density (skips empty space)."""

    def __init__(self, bounds: torch.Tensor, resolution: tuple[int, int, int]) -> None:
        super().__init__()
        self.register_buffer("bounds", bounds.clone().float())
        self.register_buffer("occupied", torch.ones(tuple(int(r) for r in resolution), dtype=torch.bool))

    @property
    def cell_size(self) -> torch.Tensor:
        return (self.bounds[1] - self.bounds[0]) / torch.tensor(self.occupied.shape, device=self.bounds.device)

    def cell_index(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 3) integer cell index of each point and whether it lies inside the bounds."""
        res = torch.tensor(self.occupied.shape, device=x.device)
        rel = (x - self.bounds[0]) / (self.bounds[1] - self.bounds[0])
        inside = ((rel >= 0) & (rel < 1)).all(-1)
        idx = (rel * res).long().clamp(min=torch.zeros_like(res), max=res - 1)
        return idx, inside

    def query(self, x: torch.Tensor) -> torch.Tensor:
        idx, inside = self.cell_index(x)
        return self.occupied[idx[:, 0], idx[:, 1], idx[:, 2]] & inside

    def cell_centres(self, cells: torch.Tensor | None = None) -> torch.Tensor:
        """(M, 3) world coordinates of the centres of the flat (C order) ``cells`` (default: all)."""
        rx, ry, rz = self.occupied.shape
        if cells is None:
            cells = torch.arange(rx * ry * rz, device=self.bounds.device)
        ijk = torch.stack([cells // (ry * rz), (cells // rz) % ry, cells % rz], -1)
        res = torch.tensor(self.occupied.shape, device=self.bounds.device)
        return self.bounds[0] + (ijk + 0.5) / res * (self.bounds[1] - self.bounds[0])


def seen_cells(grid: OccupancyGrid, X_WCs: np.ndarray, intrinsics: CameraIntrinsics, masks: list[np.ndarray],
               near: float, chunk: int = 262144) -> torch.Tensor:
    """Cells some camera sees (bool, the grid's shape): the centre projects into an unmasked pixel
    of a pose in ``X_WCs`` (F, 4, 4) more than ``near`` in front of it; dilated by one cell.

    Instant-NGP's untrained-cell marking: density elsewhere is never supervised, so it is
    left empty rather than as the initial fog that would veil a held-out view."""
    centres = grid.cell_centres().double()
    seen = torch.zeros(centres.shape[0], dtype=torch.bool, device=centres.device)
    K = torch.as_tensor(intrinsics.K, dtype=torch.float64, device=centres.device)
    for X_WC, mask in zip(X_WCs, masks):
        X_CW = torch.as_tensor(np.linalg.inv(X_WC), dtype=torch.float64, device=centres.device)
        mask_t = torch.tensor(mask, device=centres.device)  # a copy: scan arrays are read-only
        for s in range(0, centres.shape[0], chunk):
            p_C = centres[s:s + chunk] @ X_CW[:3, :3].T + X_CW[:3, 3]
            uv = (p_C @ K.T)[:, :2] / p_C[:, 2:].clamp(min=1e-9)
            col, row = uv[:, 0].floor().long(), uv[:, 1].floor().long()
            inside = (p_C[:, 2] > near) & (col >= 0) & (col < intrinsics.width) & (row >= 0) & \
                (row < intrinsics.height)
            hit = torch.zeros_like(inside)
            hit[inside] = mask_t[row[inside], col[inside]]
            seen[s:s + chunk] |= hit
    seen = seen.view(grid.occupied.shape)
    return torch.nn.functional.max_pool3d(seen[None, None].float(), 3, 1, 1)[0, 0] > 0


#: Samples start this far (m) from the camera (nerfstudio's nerfacto near plane). Density the
#: training views leave unconstrained next to a held-out camera would otherwise veil its view.
NEAR_PLANE = 0.05


def sample_rays(origins: torch.Tensor, dirs: torch.Tensor, grid: OccupancyGrid, step: float,
                t_min: torch.Tensor | None = None, t_max: torch.Tensor | None = None,
                near: float = NEAR_PLANE) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Packed samples in occupied cells, spaced ``step`` (m), within [max(near, t_min), t_max].

    The ray is first walked at the cell size; each occupied coarse sample is split
    into ``round(cell / step)`` fine samples. Returns ``ray_idx`` (S,), ``t`` (S,)
    and the fine spacing ``delta``.
    """
    tn, tf = ray_aabb(origins.detach(), dirs.detach(), grid.bounds)  # sample distances are constants
    tn = tn.clamp(min=near)
    if t_min is not None:
        tn = torch.maximum(tn, t_min)
    if t_max is not None:
        tf = torch.minimum(tf, t_max)
    coarse = float(grid.cell_size.min())
    length = (tf - tn).clamp(min=0)
    k_max = int(math.ceil(float(length.max()) / coarse)) if length.numel() else 0
    dev = origins.device
    if k_max == 0:
        return torch.zeros(0, dtype=torch.long, device=dev), torch.zeros(0, device=dev), step
    t = tn[:, None] + (torch.arange(k_max, device=dev, dtype=tn.dtype) + 0.5) * coarse
    valid = t < tf[:, None]
    ray_idx, k = valid.nonzero(as_tuple=True)
    tc = t[ray_idx, k]
    keep = grid.query(origins[ray_idx] + dirs[ray_idx] * tc[:, None])
    ray_idx, tc = ray_idx[keep], tc[keep]
    sub = max(1, int(round(coarse / step)))
    delta = coarse / sub
    offsets = (torch.arange(sub, device=dev, dtype=tc.dtype) + 0.5) * delta - 0.5 * coarse
    t_fine = (tc[:, None] + offsets).reshape(-1)
    return ray_idx.repeat_interleave(sub), t_fine, delta


def _ray_starts(ray_idx: torch.Tensor, num_rays: int) -> torch.Tensor:
    counts = torch.bincount(ray_idx, minlength=num_rays)
    return torch.cumsum(counts, 0) - counts


def composite_weights(sigma: torch.Tensor, delta: float, ray_idx: torch.Tensor, num_rays: int) -> torch.Tensor:
    """Volume-rendering weights T_i (1 - exp(-sigma_i delta)) of packed samples."""
    if sigma.numel() == 0:
        return sigma
    sd = sigma * delta
    cs = torch.cumsum(sd.double(), 0)
    excl = cs - sd.double()
    starts = _ray_starts(ray_idx, num_rays)
    before = (excl - excl[starts[ray_idx]]).to(sigma.dtype)  # optical depth before sample i on its ray
    return torch.exp(-before) * (1.0 - torch.exp(-sd))


def accumulate(weights: torch.Tensor, values: torch.Tensor, ray_idx: torch.Tensor, num_rays: int) -> torch.Tensor:
    """Per-ray sum of ``weights * values`` over packed samples: (num_rays, C)."""
    out = torch.zeros(num_rays, values.shape[-1], device=values.device, dtype=values.dtype)
    return out.index_add(0, ray_idx, weights[:, None].to(values.dtype) * values)


def weight_quantile_samples(weights: torch.Tensor, t: torch.Tensor, ray_idx: torch.Tensor, num_rays: int,
                            k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``k`` distances per ray at the weight quantiles (i + 0.5) / k, and each ray's accumulation.

    A deterministic Monte-Carlo estimate of the volume-rendered integral: the
    rendered value is ``acc * mean_i value(t_i)``. Returns ((num_rays, k), (num_rays,)).
    """
    acc = torch.zeros(num_rays, device=weights.device, dtype=weights.dtype).index_add(0, ray_idx, weights)
    if weights.numel() == 0:
        return torch.zeros(num_rays, k, device=t.device, dtype=t.dtype), acc
    cw = torch.cumsum(weights.double(), 0)
    starts = _ray_starts(ray_idx, num_rays)
    counts = torch.bincount(ray_idx, minlength=num_rays)
    base = torch.where(counts > 0, cw[starts.clamp(max=len(cw) - 1)] - weights[starts.clamp(max=len(cw) - 1)].double(),
                       torch.zeros_like(acc, dtype=torch.float64))
    q = (torch.arange(k, device=t.device, dtype=torch.float64) + 0.5) / k
    target = base[:, None] + q[None] * acc.double()[:, None]
    idx = torch.searchsorted(cw, target.reshape(-1)).reshape(num_rays, k)
    lo = starts[:, None]
    hi = (starts + counts - 1).clamp(min=0)[:, None]
    idx = torch.minimum(torch.maximum(idx, lo), hi).clamp(max=len(t) - 1)
    return t[idx], acc


def distortion_loss(weights: torch.Tensor, t: torch.Tensor, delta: float, ray_idx: torch.Tensor,
                    num_rays: int, scale: float = 1.0) -> torch.Tensor:
    """Mip-NeRF 360 distortion loss of packed samples (distances divided by ``scale``), mean over rays.

    sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 delta, in O(samples) with per-ray prefix sums.
    """
    if weights.numel() == 0:
        return weights.sum()
    m, d = t / scale, delta / scale
    starts = _ray_starts(ray_idx, num_rays)[ray_idx]

    def exclusive(x: torch.Tensor) -> torch.Tensor:
        cs = torch.cumsum(x, 0)
        ex = cs - x
        return ex - ex[starts]

    w_before, wm_before = exclusive(weights), exclusive(weights * m)
    inter = 2 * weights * (m * w_before - wm_before)
    intra = weights ** 2 * d / 3
    return (inter + intra).sum() / num_rays
