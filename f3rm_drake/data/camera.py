"""The pinhole camera of a scan (no lens distortion; ``f3rm_drake.data.lens`` resamples onto it)."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels (pixel centres at integer + 0.5)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @classmethod
    def from_fov(cls, width: int, height: int, fov_y: float) -> "CameraIntrinsics":
        """Intrinsics with a vertical field of view ``fov_y`` (radians), centred."""
        f = 0.5 * height / np.tan(0.5 * fov_y)
        return cls(width, height, f, f, width / 2.0, height / 2.0)

    def pixel_index(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer (rows, cols) of the pixels holding image points (u, v), clipped to the image."""
        rows = np.clip(np.floor(np.asarray(v)).astype(int), 0, self.height - 1)
        return rows, np.clip(np.floor(np.asarray(u)).astype(int), 0, self.width - 1)

    def scaled(self, width: int, height: int) -> "CameraIntrinsics":
        """The same camera resampled to ``width`` x ``height`` pixels."""
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)
