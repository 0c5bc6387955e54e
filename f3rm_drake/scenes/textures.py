"""Procedural textures of the simulated world (numpy + OpenCV, no Drake).

The table is wooden: planks with grain, so that its images carry texture. A uniform table
top leaves an RGB-only NeRF free to put it at any depth (every view of a uniform surface
agrees with every depth), which is not what a real table does to it.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from f3rm_drake.io import atomic_write_bytes

#: Bump when ``wood_texture`` changes what it draws (the file name carries it).
WOOD_TEXTURE_VERSION = 1
TEXTURE_DIR = Path(__file__).resolve().parents[2] / "models" / "generated" / "textures"


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]) -> np.ndarray:
    coarse = rng.standard_normal((cells[0] + 3, cells[1] + 3)).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def wood_texture(extent_m: tuple[float, float], base_rgb, size: int = 1024, plank_m: float = 0.15,
                 seed: int = 0) -> np.ndarray:
    """(size, size, 3) uint8 RGB planks ``plank_m`` wide along the image's rows, with wavy
    grain, per-plank brightness and dark seams, averaging about ``base_rgb`` (in [0, 1]);
    ``extent_m`` (width, height) is the surface it covers, which sets the scale of the grain."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    x_m, y_m = x / size * extent_m[0], y / size * extent_m[1]
    plank = np.floor(y_m / plank_m).astype(int)
    phase = rng.uniform(0, 10, plank.max() + 1)[plank]
    warp = 0.015 * _smooth_noise(rng, (size, size), (8, 8))
    rings = np.sin(2 * np.pi * ((y_m + warp) * 40.0 + phase + 0.6 * np.sin(3.0 * x_m + phase)))
    fine = _smooth_noise(rng, (size, size), (256, 24))
    shade = rng.uniform(0.85, 1.15, plank.max() + 1)[plank] * (1.0 + 0.12 * rings + 0.06 * fine)
    seam = np.abs(y_m / plank_m - np.round(y_m / plank_m)) * plank_m < 0.0015
    shade[seam] *= 0.55
    rgb = np.clip(np.asarray(base_rgb, dtype=np.float32)[:3] * shade[..., None], 0.0, 1.0)
    return (rgb * 255).round().astype(np.uint8)


def table_texture_file(extent_m: tuple[float, float], base_rgb) -> Path:
    """A PNG of ``wood_texture(extent_m, base_rgb)``, written once (atomically) under
    ``models/generated/textures``."""
    key = "_".join(f"{v:.3f}" for v in (*extent_m, *base_rgb[:3]))
    path = TEXTURE_DIR / f"table_wood_v{WOOD_TEXTURE_VERSION}_{key}.png"
    if not path.is_file():
        ok, png = cv2.imencode(".png", cv2.cvtColor(wood_texture(extent_m, base_rgb), cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError("OpenCV could not encode the table texture")
        atomic_write_bytes(path, png.tobytes())
    return path
