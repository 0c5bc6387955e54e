"""Frame conventions shared by every stage (no Drake import).

- World frame W = the robot base frame (``panda_link0``), z up, metres.
  The table top is the plane z = 0.
- Cameras: ``X_WC`` is camera-to-world in the OpenCV convention (x right,
  y down, z forward), as Drake's RgbdSensor uses. nerfstudio's
  ``transform_matrix`` is camera-to-world in the OpenGL convention (x right,
  y up, z backward); convert with :func:`opencv_to_opengl`.
- Gripper frame G: origin midway between the Panda fingertip pads, z along the
  approach direction (out of the palm), y along the finger opening axis. It is
  ``panda_hand`` translated by ``HAND_TO_GRIPPER_OFFSET`` along its z axis.
  All grasp and place poses (demos, tasks, inference, execution) are X_WG.
"""

from __future__ import annotations

import numpy as np

#: The paper's workspace in the robot base frame (public code: x 0.1..0.8,
#: z 0.005..0.35; we use the 0.8 m width the paper states).
WORKSPACE_MIN = np.array([0.1, -0.4, 0.005])
WORKSPACE_MAX = np.array([0.8, 0.4, 0.35])

#: Distance from the ``panda_hand`` frame origin to the fingertip-pad centre.
HAND_TO_GRIPPER_OFFSET = 0.1034

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def opencv_to_opengl(X_WC_cv: np.ndarray) -> np.ndarray:
    """Camera-to-world 4x4 in OpenCV convention -> OpenGL (nerfstudio) convention."""
    return np.asarray(X_WC_cv, dtype=float) @ _GL_FROM_CV


def opengl_to_opencv(X_WC_gl: np.ndarray) -> np.ndarray:
    """Camera-to-world 4x4 in OpenGL (nerfstudio) convention -> OpenCV convention."""
    return np.asarray(X_WC_gl, dtype=float) @ _GL_FROM_CV


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of the relative rotation R_a^T R_b, in degrees."""
    c = (np.trace(np.asarray(R_a).T @ np.asarray(R_b)) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def similarity_scale(X: np.ndarray, tol: float = 1e-4) -> float | None:
    """``s`` when ``X`` is a finite 4x4 similarity transform (``s`` times a rotation, plus a
    translation) with ``s > 0``, else None."""
    X = np.asarray(X, dtype=float)
    if X.shape != (4, 4) or not np.all(np.isfinite(X)):
        return None
    s = float(np.cbrt(np.linalg.det(X[:3, :3])))
    if s <= 0:
        return None
    rigid = X.copy()
    rigid[:3, :3] /= s
    return s if is_rigid_transform(rigid, tol) else None


def is_rigid_transform(X: np.ndarray, tol: float = 1e-4) -> bool:
    """True when ``X`` is a finite 4x4 rigid transform (rotation + translation)."""
    X = np.asarray(X, dtype=float)
    if X.shape != (4, 4) or not np.all(np.isfinite(X)):
        return False
    R = X[:3, :3]
    return (
        np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.allclose(X[3], [0, 0, 0, 1], atol=tol)
    )
