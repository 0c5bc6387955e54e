"""Real cameras in nerfstudio scans: per-frame intrinsics and lens distortion.

nerfstudio's ``transforms.json`` may give the intrinsics per frame (a frame's keys
override the file's) and a lens model with distortion coefficients. Fields, teachers
and fusion here see one undistorted pinhole camera per scan (``ScanDataset.intrinsics``),
so a frame whose camera differs from it is resampled onto it when read
(``ScanDataset.load_image`` and the others): RGB bilinearly; depth, labels and masks
at the nearest pixel (a depth is the z of the point seen, which the lens does not
change); pixels whose ray leaves the frame's own image are masked out.

Models (``camera_model``): nerfstudio's perspective ones (``PINHOLE``, ``SIMPLE_PINHOLE``,
``SIMPLE_RADIAL``, ``RADIAL``, ``OPENCV``, ``FULL_OPENCV``: OpenCV's radial-tangential
lens with k1, k2, k3, p1, p2) and ``OPENCV_FISHEYE`` (equidistant, k1..k4); the maps are
OpenCV's (``initUndistortRectifyMap``). Pixel centres are at integer + 0.5, as everywhere
in f3rm-drake (OpenCV's are at integers: the maps shift by half a pixel).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Mapping

import cv2
import numpy as np

from f3rm_drake.data.camera import CameraIntrinsics

PERSPECTIVE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")
FISHEYE_MODEL = "OPENCV_FISHEYE"
DEFAULT_MODEL = "OPENCV"  # what nerfstudio's writers put; a file without camera_model is perspective
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy")
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")  # nerfstudio's order


@dataclasses.dataclass(frozen=True)
class Lens:
    """One frame's camera as its scan gives it: pinhole intrinsics (pixels) and distortion."""

    fx: float
    fy: float
    cx: float
    cy: float
    fisheye: bool = False
    distortion: tuple[float, ...] = (0.0,) * len(DISTORTION_KEYS)  # k1, k2, k3, k4, p1, p2

    @classmethod
    def from_json(cls, model: str, values: Mapping[str, Any], where: str) -> "Lens":
        """The lens of ``model`` from nerfstudio keys (``fl_x`` ... ``p2``); ValueError names ``where``."""
        if model not in PERSPECTIVE_MODELS and model != FISHEYE_MODEL:
            raise ValueError(f"{where}: camera_model {model!r} is not supported; f3rm-drake reads "
                             f"{', '.join(PERSPECTIVE_MODELS + (FISHEYE_MODEL,))}")
        missing = [k for k in INTRINSIC_KEYS if k not in values]
        if missing:
            raise ValueError(f"{where}: missing intrinsics key(s) {', '.join(missing)} (neither the frame "
                             "nor the file gives them)")
        fx, fy, cx, cy = (float(values[k]) for k in INTRINSIC_KEYS)
        coeffs = tuple(float(values.get(k, 0.0)) for k in DISTORTION_KEYS)
        if not np.all(np.isfinite([fx, fy, cx, cy, *coeffs])) or fx <= 0 or fy <= 0:
            raise ValueError(f"{where}: intrinsics must be finite with positive focal lengths, got "
                             f"fl_x={fx}, fl_y={fy}, cx={cx}, cy={cy}, distortion={coeffs}")
        fisheye = model == FISHEYE_MODEL
        if fisheye and any(coeffs[4:]):
            raise ValueError(f"{where}: {FISHEYE_MODEL} has no tangential terms, but p1/p2 are {coeffs[4:]}")
        if not fisheye and coeffs[3]:
            raise ValueError(f"{where}: k4 = {coeffs[3]} with the perspective model {model}: nerfstudio's "
                             "r^8 term has no OpenCV equivalent; undistort the images first")
        return cls(fx, fy, cx, cy, fisheye, coeffs)

    def is_pinhole(self, intrinsics: CameraIntrinsics) -> bool:
        """True when this lens is ``intrinsics`` exactly: no resampling."""
        return not any(self.distortion) and (self.fx, self.fy, self.cx, self.cy) == \
            (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix (pixel centres at integer + 0.5)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


def opencv_matrix(K: np.ndarray) -> np.ndarray:
    """``K`` with OpenCV's pixel centres (at integers)."""
    K = np.array(K, dtype=np.float64)
    K[:2, 2] -= 0.5
    return K


@functools.lru_cache(maxsize=4)
def resampling_maps(lens: Lens, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each pixel of the pinhole camera ``intrinsics``: where its ray meets ``lens``'s image.

    Returns ``(map_x, map_y, inside)``: float32 (H, W) source coordinates for ``cv2.remap``
    (OpenCV pixel centres) and a bool (H, W), True where that point lies within the source image.
    """
    size = (intrinsics.width, intrinsics.height)
    K_src, K_dst = opencv_matrix(lens.matrix()), opencv_matrix(intrinsics.K)
    k1, k2, k3, k4, p1, p2 = lens.distortion
    if lens.fisheye:
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K_src, np.array([k1, k2, k3, k4]), np.eye(3), K_dst,
                                                           size, cv2.CV_32FC1)
    else:
        map_x, map_y = cv2.initUndistortRectifyMap(K_src, np.array([k1, k2, p1, p2, k3]), None, K_dst, size,
                                                   cv2.CV_32FC1)
    inside = (map_x >= 0) & (map_x <= size[0] - 1) & (map_y >= 0) & (map_y <= size[1] - 1)
    return map_x, map_y, inside


def resample(image: np.ndarray, lens: Lens, intrinsics: CameraIntrinsics, interpolation: int) -> np.ndarray:
    """``image`` taken through ``lens`` as the pinhole camera ``intrinsics`` sees it (0 outside)."""
    map_x, map_y, _ = resampling_maps(lens, intrinsics)
    return cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
