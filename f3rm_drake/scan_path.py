"""Geometry of the selfie-stick scan: camera model and helical path (no Drake).

The paper's robot takes 50 images of the tabletop along "three helical passes
at different heights" with a RealSense D415 on a selfie stick. Here a pass is
an arc around the workspace centre at one radius whose height rises a little
from start to end (a helix turn); consecutive passes sweep in opposite
directions so the arm never has to jump back. Every view looks at the centre.

Azimuth 0 is the far side of the workspace (+x, opposite the robot); the arc
spans ``azimuth_deg`` either side, never behind the robot base.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from f3rm_drake.data.scan import CameraIntrinsics

#: D415 colour camera: about 65 x 40 degrees at 16:9 (square pixels).
D415_FOV_Y_DEG = 40.0
DEFAULT_VIEWS = 50
DEFAULT_WIDTH, DEFAULT_HEIGHT = 1280, 720


def d415_intrinsics(width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT) -> CameraIntrinsics:
    """D415-like pinhole intrinsics at any image size (40 deg vertical FOV).

    The focal length follows the height, so a 16:9 image spans about 65 deg
    horizontally, as the D415's colour camera does at 1280x720.
    """
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}; "
                         "pass e.g. --width 1280 --height 720")
    return CameraIntrinsics.from_fov(int(width), int(height), np.radians(D415_FOV_Y_DEG))


@dataclasses.dataclass(frozen=True)
class ScanPathConfig:
    """Three helical passes around ``center`` (world frame W, metres, degrees)."""

    #: Look-at point: the workspace centre, a little above the table.
    center: tuple[float, float, float] = (0.45, 0.0, 0.06)
    #: Horizontal distance of the camera from ``center``, one per pass.
    radii: tuple[float, ...] = (0.62, 0.55, 0.42)
    #: Camera height at the start of each pass.
    heights: tuple[float, ...] = (0.30, 0.50, 0.70)
    #: Height gained from the start to the end of a pass (the helix).
    rise: float = 0.06
    #: Azimuth span either side of the far side (+x), per pass.
    azimuth_deg: tuple[float, ...] = (100.0, 100.0, 100.0)

    def __post_init__(self) -> None:
        n = len(self.radii)
        if n == 0 or len(self.heights) != n or len(self.azimuth_deg) != n:
            raise ValueError("radii, heights and azimuth_deg need one entry per pass "
                             f"(got {len(self.radii)}, {len(self.heights)}, {len(self.azimuth_deg)})")
        if min(self.radii) <= 0:
            raise ValueError(f"pass radii must be positive, got {self.radii}")

    @property
    def num_passes(self) -> int:
        return len(self.radii)


def views_per_pass(num_views: int, num_passes: int) -> list[int]:
    """Splits ``num_views`` over the passes as evenly as possible (earlier passes first)."""
    if int(num_views) < 1:
        raise ValueError(f"a scan needs at least one view, got {num_views}")
    base, extra = divmod(int(num_views), num_passes)
    return [base + (1 if k < extra else 0) for k in range(num_passes)]


def helical_scan_positions(num_views: int = DEFAULT_VIEWS,
                           config: ScanPathConfig = ScanPathConfig()) -> np.ndarray:
    """(N, 3) camera positions in W along the passes, in scan order."""
    positions = []
    center = np.asarray(config.center, dtype=float)
    for k, n in enumerate(views_per_pass(num_views, config.num_passes)):
        if n == 0:
            continue
        half = np.radians(config.azimuth_deg[k])
        s = np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5])
        azimuth = -half + 2 * half * s
        if k % 2 == 1:  # alternate the sweep direction
            azimuth = azimuth[::-1]
        z = config.heights[k] + config.rise * s
        r = config.radii[k]
        positions.append(np.stack([center[0] + r * np.cos(azimuth),
                                   center[1] + r * np.sin(azimuth), z], axis=1))
    return np.concatenate(positions)


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 camera-to-world pose (OpenCV: x right, y down, z forward) at
    ``position`` looking at ``target`` with image "up" along ``up``."""
    position = np.asarray(position, dtype=float)
    z = np.asarray(target, dtype=float) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    X = np.eye(4)
    X[:3, 0], X[:3, 1], X[:3, 2], X[:3, 3] = x, np.cross(z, x), z, position
    return X


def helical_scan_poses(num_views: int = DEFAULT_VIEWS,
                       config: ScanPathConfig = ScanPathConfig()) -> np.ndarray:
    """(N, 4, 4) desired camera poses X_WC (OpenCV) looking at ``config.center``."""
    return np.stack([look_at(p, config.center) for p in helical_scan_positions(num_views, config)])


def pose_noise_transforms(num_views: int, rotation_deg: float, translation_m: float,
                          seed: int = 0) -> np.ndarray:
    """(N, 4, 4) random rigid motions X_CN simulating calibration error (seeded).

    A written pose is ``X_WC @ X_CN[i]``: a motion in the camera frame whose
    rotation vector and translation are Gaussian with root-mean-square size
    ``rotation_deg`` (degrees) and ``translation_m`` (metres). Zero noise
    gives identities.
    """
    if rotation_deg < 0 or translation_m < 0:
        raise ValueError(f"pose noise must be non-negative, got rotation {rotation_deg} deg, "
                         f"translation {translation_m} m")
    rng = np.random.default_rng(seed)
    rotvec = rng.normal(scale=np.radians(rotation_deg) / np.sqrt(3), size=(num_views, 3))
    shift = rng.normal(scale=translation_m / np.sqrt(3), size=(num_views, 3))
    X_CN = np.tile(np.eye(4), (num_views, 1, 1))
    X_CN[:, :3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    X_CN[:, :3, 3] = shift
    return X_CN
