"""Voxel grids: trilinear interpolation and the projected feature cache used by the optimiser.

The optimiser evaluates the alpha-weighted features f_alpha at 100 query
points per pose for thousands of poses and many steps. Querying a 384-d field
that often is too slow on a CPU, so :class:`FeatureCache` stores f_alpha at
the workspace voxels (the paper's own discretisation, delta = voxel size)
projected onto a small orthonormal basis V that contains the task embedding's
rows (and the text query), so <f_alpha, Z_i> is exact up to interpolation,
plus the residual energy |f_alpha|^2 - |V^T f_alpha|^2 so norms stay right.
Free-space voxels read as zero (f_alpha ~ 0 there).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def trilinear_corners(x: torch.Tensor, origin: torch.Tensor, spacing: torch.Tensor, shape: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 8) flat node indices (x-major) and trilinear weights of points ``x`` (N, 3).

    Nodes are at ``origin + i * spacing`` for i < ``shape``; points outside get
    zero weights. The weights carry the gradient with respect to ``x``.
    """
    u = (x - origin) / spacing
    inside = ((u >= 0) & (u <= shape - 1)).all(-1, keepdim=True)
    u = torch.minimum(u.clamp_min(0), (shape - 1).to(u.dtype))
    i0 = torch.minimum(u.detach().floor().long(), shape - 2)
    w1 = u - i0
    strides = torch.stack([shape[1] * shape[2], shape[2], torch.ones_like(shape[2])])
    bits = torch.tensor([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], device=x.device)
    idx = (i0 * strides).sum(-1, keepdim=True) + (bits * strides).sum(-1)  # no integer matmul on CUDA
    w = torch.stack([1 - w1, w1], -1) * inside[..., None]  # (N, 3, 2)
    w = (w[:, 0, :, None, None] * w[:, 1, None, :, None] * w[:, 2, None, None, :]).reshape(-1, 8)
    return idx, w


def interpolate(table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Sum over the 8 corners of w * table[idx] (one corner at a time, so memory stays at a few (N, C))."""
    out = 0
    for c in range(idx.shape[1]):
        out = out + w[:, c:c + 1] * table[idx[:, c]].to(w.dtype)
    return out


def orthonormal_basis(vectors: torch.Tensor, max_dim: int, energy: float = 0.9999) -> torch.Tensor:
    """(D, r) orthonormal columns spanning the rows of ``vectors`` up to ``energy`` of their energy."""
    _, s, vh = torch.linalg.svd(vectors.double(), full_matrices=False)
    frac = torch.cumsum(s * s, 0) / (s * s).sum().clamp_min(1e-30)
    r = min(max_dim, int((frac < energy).sum()) + 1, len(s))
    return vh[:r].T.to(vectors.dtype)


class FeatureCache:
    """f_alpha of the workspace voxels projected onto ``basis``, read back by trilinear interpolation.

    ``origin`` (3,), ``spacing`` (scalar), ``shape`` (3,) define the voxel
    centres; ``voxel_ids`` (n,) are the flat (x-major) indices of the voxels of ``fa`` (n, D). The
    cache holds V^T f_alpha and the residual energy on the dense box of nodes around those voxels
    (``volume`` (1, r + 1, X, Y, Z), zero on its faces and wherever no voxel is given) and reads it
    with ``grid_sample``, one fused kernel, faster than gathering 8 rows per point
    (docs/notes/2026-12-21-inference-time.md); points outside the grid read zero, as by
    :func:`trilinear_corners`.
    """

    def __init__(self, origin, spacing: float, shape, voxel_ids: torch.Tensor, fa: torch.Tensor,
                 basis: torch.Tensor) -> None:
        device, dtype = fa.device, fa.dtype
        self.origin = torch.as_tensor(origin, device=device, dtype=dtype)
        self.spacing = torch.as_tensor(spacing, device=device, dtype=dtype)
        self.shape = torch.as_tensor(shape, device=device)
        self.basis = basis
        proj = fa @ basis
        residual = ((fa * fa).sum(1) - (proj * proj).sum(1)).clamp_min(0)
        values = torch.cat([proj, residual[:, None]], 1)
        ijk = torch.stack(torch.unravel_index(voxel_ids.to(device), tuple(self.shape.tolist())), 1) \
            if len(voxel_ids) else torch.zeros(1, 3, dtype=torch.long, device=device)
        self.box_lo, box_hi = ijk.min(0).values - 1, ijk.max(0).values + 1  # the box's nodes, a zero node around
        size = (box_hi - self.box_lo + 1).tolist()
        volume = torch.zeros(*size, values.shape[1], device=device, dtype=dtype)
        if len(voxel_ids):
            volume[tuple((ijk - self.box_lo).T)] = values
        # grid_sample's axes are (W, H, D) = the box's (z, y, x); align_corners maps -1 / 1 to its end nodes.
        self.volume = volume.permute(3, 0, 1, 2)[None].contiguous()
        self._scale = 2 / (torch.as_tensor(size, device=device, dtype=dtype) - 1)

    def __call__(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(projected f_alpha (N, r), residual energy (N,)) at points ``x`` (N, 3)."""
        u = (x - self.origin) / self.spacing
        inside = ((u >= 0) & (u <= self.shape - 1)).all(-1, keepdim=True)
        g = ((u - self.box_lo) * self._scale - 1).flip(-1)
        out = F.grid_sample(self.volume, g.reshape(1, -1, 1, 1, 3), mode="bilinear", padding_mode="zeros",
                            align_corners=True).reshape(self.volume.shape[1], -1).T * inside
        return out[:, :-1], out[:, -1]
