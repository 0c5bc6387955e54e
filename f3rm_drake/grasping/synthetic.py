"""Synthetic feature fields with a known answer, for tests and benchmarks (no Drake).

``BlobField``: objects made of Gaussian density blobs, each carrying a
feature vector (the part's "semantics") and a colour; the feature at a point
is the density-weighted mix of the blobs' features. ``DenseGridField``: any
field resampled on a dense voxel grid and read back by trilinear
interpolation, which costs what a fusion field costs.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

from f3rm_drake.fields.base import FeatureField
from f3rm_drake.grasping.voxels import interpolate, trilinear_corners


class _QueryOnlyField(FeatureField):
    """A field that answers point queries; it does not render."""

    def render(self, X_WC, intrinsics, outputs=("rgb", "depth", "feature")):
        raise NotImplementedError(f"{type(self).__name__} is a synthetic query-only field; it cannot render")


class BlobField(_QueryOnlyField):
    """Sum of isotropic Gaussian blobs: centres (K, 3), radii (K,), peak density, features (K, D), colours (K, 3)."""

    def __init__(self, centres, radii, features, colors=None, peak_density: float = 400.0,
                 teacher: str = "synthetic", bounds=None) -> None:
        super().__init__()
        self.register_buffer("centres", torch.as_tensor(np.asarray(centres), dtype=torch.float32))
        k = len(self.centres)
        self.register_buffer("radii", torch.as_tensor(np.broadcast_to(radii, (k,)).copy(), dtype=torch.float32))
        self.register_buffer("features", torch.as_tensor(np.asarray(features), dtype=torch.float32))
        colors = np.full((k, 3), 0.5) if colors is None else colors
        self.register_buffer("colors", torch.as_tensor(np.asarray(colors), dtype=torch.float32))
        if bounds is None:
            lo = self.centres.min(0).values - 3 * self.radii.max()
            hi = self.centres.max(0).values + 3 * self.radii.max()
            bounds = torch.stack([lo, hi])
        self.register_buffer("bounds", torch.as_tensor(bounds, dtype=torch.float32))
        self.peak_density = peak_density
        self.teacher = teacher
        self.feature_dim = self.features.shape[1]

    def _weights(self, x: torch.Tensor) -> torch.Tensor:
        d2 = torch.cdist(x.to(self.centres.dtype), self.centres).square()
        return torch.exp(-0.5 * d2 / self.radii.square())

    def density(self, x):
        return self.peak_density * self._weights(x).sum(-1)

    def _mix(self, x, values):
        w = self._weights(x)
        return (w @ values) / (w.sum(-1, keepdim=True) + 1e-6)

    def color(self, x):
        return self._mix(x, self.colors)

    def feature(self, x):
        return self._mix(x, self.features)

    def density_and_feature(self, x):
        w = self._weights(x)
        return self.peak_density * w.sum(-1), (w @ self.features) / (w.sum(-1, keepdim=True) + 1e-6)


class DenseGridField(_QueryOnlyField):
    """Density, colour and features on the nodes of an (X, Y, Z) grid over ``bounds``, trilinearly interpolated.

    Values are stored channels-last, one row per node, so a query gathers 8
    contiguous rows (``torch.nn.functional.grid_sample`` is very slow on CPU
    for wide features). Features are kept in ``storage_dtype``.
    """

    def __init__(self, density: torch.Tensor, color: torch.Tensor, features: torch.Tensor, bounds,
                 teacher: str = "synthetic", storage_dtype: torch.dtype = torch.float16) -> None:
        super().__init__()
        shape = density.shape
        self.register_buffer("bounds", torch.as_tensor(bounds, dtype=torch.float32))
        self.register_buffer("shape", torch.tensor(shape))
        self.register_buffer("table", torch.cat([density.reshape(-1, 1), color.reshape(-1, 3)], 1).float())
        self.register_buffer("feature_table", features.reshape(-1, features.shape[-1]).to(storage_dtype))
        self.teacher = teacher
        self.feature_dim = features.shape[-1]

    @classmethod
    def from_field(cls, field: FeatureField, bounds, resolution: float, chunk: int = 65536,
                   storage_dtype: torch.dtype = torch.float16) -> "DenseGridField":
        """Samples ``field`` at the nodes of a grid of spacing about ``resolution`` over ``bounds``."""
        bounds = torch.as_tensor(bounds, dtype=torch.float32)
        axes = [torch.linspace(float(bounds[0, i]), float(bounds[1, i]),
                               int(round(float(bounds[1, i] - bounds[0, i]) / resolution)) + 1) for i in range(3)]
        pts = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        sig, col, feat = [], [], []
        with torch.no_grad():
            for i in range(0, len(pts), chunk):
                p = pts[i:i + chunk].to(field.bounds.device)
                s, f = field.density_and_feature(p)
                sig.append(s.cpu())
                col.append(field.color(p).cpu())
                feat.append(f.to(storage_dtype).cpu())
        shape = tuple(len(a) for a in axes)
        return cls(torch.cat(sig).reshape(shape), torch.cat(col).reshape(*shape, 3),
                   torch.cat(feat).reshape(*shape, -1), bounds, field.teacher, storage_dtype)

    def _corners(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        spacing = (self.bounds[1] - self.bounds[0]) / (self.shape - 1)
        return trilinear_corners(x, self.bounds[0], spacing, self.shape)

    def density(self, x):
        idx, w = self._corners(x)
        return interpolate(self.table[:, :1], idx, w)[:, 0]

    def color(self, x):
        idx, w = self._corners(x)
        return interpolate(self.table[:, 1:], idx, w)

    def feature(self, x):
        idx, w = self._corners(x)
        return interpolate(self.feature_table, idx, w)

    def density_and_feature(self, x):
        idx, w = self._corners(x)
        return interpolate(self.table[:, :1], idx, w)[:, 0], interpolate(self.feature_table, idx, w)


def random_unit_features(n: int, dim: int, seed: int) -> np.ndarray:
    """(n, dim) random unit vectors (synthetic "semantics" of object parts)."""
    v = np.random.default_rng(seed).normal(size=(n, dim))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def mug_blobs(X_WO: np.ndarray, body_feature: np.ndarray, handle_feature: np.ndarray,
              radius: float = 0.035, height: float = 0.08, blob: float = 0.008) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centres, radii, features) of a mug: a ring wall of blobs and a handle on +x, posed by X_WO.

    The handle grasp of this mug is :func:`mug_handle_grasp` (X_OG).
    """
    centres, feats = [], []
    for z in np.arange(blob, height, 1.5 * blob):
        for a in np.linspace(0, 2 * np.pi, int(2 * np.pi * radius / (1.5 * blob)), endpoint=False):
            centres.append([radius * np.cos(a), radius * np.sin(a), z])
            feats.append(body_feature)
    for a in np.linspace(-np.pi / 2, np.pi / 2, 7):  # handle arc in the x-z plane
        centres.append([radius + 0.02 + 0.02 * np.cos(a), 0.0, height / 2 + 0.025 * np.sin(a)])
        feats.append(handle_feature)
    centres = np.asarray(centres) @ X_WO[:3, :3].T + X_WO[:3, 3]
    return centres, np.full(len(centres), blob), np.asarray(feats)


def mug_handle_grasp() -> np.ndarray:
    """X_OG of a grasp on :func:`mug_blobs`' handle: approach along -x, fingers across the handle (y)."""
    X = np.eye(4)
    X[:3, :3] = np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]])  # G z = -O x, G y = O y
    X[:3, 3] = [0.035 + 0.04, 0.0, 0.04]
    return X


class LookupTextEncoder:
    """A deterministic stand-in text encoder: known phrases -> given vectors, others -> hash-seeded random.

    Returns L2-normalised (n, D) float32 embeddings like ``teachers.get_text_encoder``.
    """

    def __init__(self, known: dict[str, np.ndarray], dim: int) -> None:
        self.known, self.feature_dim = known, dim

    def __call__(self, texts: list[str]) -> torch.Tensor:
        out = [self.known[t] if t in self.known else
               random_unit_features(1, self.feature_dim, int(hashlib.sha1(t.encode()).hexdigest()[:8], 16))[0]
               for t in texts]
        v = torch.as_tensor(np.stack(out), dtype=torch.float32)
        return v / v.norm(dim=1, keepdim=True)
