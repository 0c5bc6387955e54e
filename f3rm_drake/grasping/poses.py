"""Batched rigid-pose helpers for the grasp optimiser (torch, no Drake).

Poses are 4x4 X_WG (gripper frame G in the world W, see ``f3rm_drake.frames``).
Rotations are optimised as an axis-angle increment ``omega`` applied to an
initial rotation: R = R0 @ exp([omega]x), smooth around omega = 0.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from f3rm_drake.frames import is_rigid_transform


def uniform_rotations(n: int, generator: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) rotations drawn uniformly (Haar) from SO(3) with ``generator`` (CPU)."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    return quaternion_wxyz_to_matrix(q)


def quaternion_wxyz_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(n, 4) unit quaternions (w, x, y, z) -> (n, 3, 3) rotation matrices."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(q.shape[:-1] + (3, 3))


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: (n, 3) axis-angle -> (n, 3, 3), with a smooth gradient at 0."""
    theta2 = (omega * omega).sum(-1, keepdim=True)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    zero = torch.zeros_like(omega[:, 0])
    wx, wy, wz = omega.unbind(-1)
    K = torch.stack([zero, -wz, wy, wz, zero, -wx, -wy, wx, zero], -1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(K)
    return eye + a[..., None] * K + b[..., None] * (K @ K)


def pose_to_json(X: np.ndarray) -> dict:
    """A pose as JSON fields: ``X_WG`` 4x4, ``quaternion_wxyz`` and ``translation``."""
    X = np.asarray(X, dtype=float)
    x, y, z, w = Rotation.from_matrix(X[:3, :3]).as_quat()
    return {"X_WG": X.tolist(), "quaternion_wxyz": [w, x, y, z], "translation": X[:3, 3].tolist()}


def check_pose(X, what: str = "pose") -> np.ndarray:
    """``X`` as a (4, 4) float array; ValueError naming ``what`` if not a finite rigid transform."""
    X = np.asarray(X, dtype=float)
    if X.shape != (4, 4):
        raise ValueError(f"{what} must be a 4x4 matrix, got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError(f"{what} contains NaN or infinite values: {X.tolist()}")
    if not is_rigid_transform(X, tol=1e-3):
        raise ValueError(f"{what} is not a rigid transform (orthonormal rotation, last row "
                         f"[0, 0, 0, 1]): {X.tolist()}")
    return X
