"""The contract between teachers and the field learner (no Drake import).

A teacher turns an RGB image of W x H pixels into a feature grid of
Hf x Wf cells of dimension D. Feature cell (i, j) (row i, column j) is centred
on the continuous image pixel coordinate (pixel centres at integer + 0.5)::

    u = cell_to_pixel[0, 0] * j + cell_to_pixel[0, 1]
    v = cell_to_pixel[1, 0] * i + cell_to_pixel[1, 1]

The field learner casts one ray per feature cell through (u, v) with the scan's
intrinsics, so features are supervised at patch resolution and never upsampled.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class FeatureMaps:
    """Cached teacher features of a scan.

    ``features``: (N, Hf, Wf, D) float16 (possibly a read-only memmap), one grid
    per scan frame in scan order. ``cell_to_pixel``: (2, 2) affine map above.
    ``teacher``: registry name; ``feature_dim``: D; ``image_size``: (W, H) of the
    scan images the grid refers to.
    """

    features: np.ndarray
    cell_to_pixel: np.ndarray
    teacher: str
    feature_dim: int
    image_size: tuple[int, int]

    def pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(Hf, Wf) arrays of the image u and v each feature cell is centred on."""
        _, hf, wf, _ = self.features.shape
        jj, ii = np.meshgrid(np.arange(wf), np.arange(hf))
        a = self.cell_to_pixel
        return a[0, 0] * jj + a[0, 1], a[1, 0] * ii + a[1, 1]
