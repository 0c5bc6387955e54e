"""``BoundedField``: the shared part of the fields defined on an axis-aligned box.

Subclasses implement the ``_density``, ``_color``, ``_feature`` and
``_intermediate`` methods on points normalised to [0, 1]^3; this class adds the
world-frame queries, the paper's baseline features, and volume rendering.
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np
import torch

from f3rm_drake.data.scan import CameraIntrinsics
from f3rm_drake.fields.base import FeatureField
from f3rm_drake.fields.components.rendering import (NEAR_PLANE, OccupancyGrid, accumulate, camera_rays,
                                                    composite_weights, image_pixels, sample_rays)

#: Teachers whose "feature" is read from the field itself (the paper's baselines).
BASELINE_TEACHERS = ("density", "rgb", "intermediate")
#: Step (m) of the alpha used by the density / rgb baselines (the grasp voxel size).
BASELINE_ALPHA_DELTA = 0.0075
#: Samples whose rendering weight is below this are skipped by colour / feature heads.
MIN_WEIGHT = 1e-4


def baseline_feature_dim(teacher: str, intermediate_dim: int) -> int | None:
    """D of a baseline teacher's feature (density: alpha; rgb: colour and alpha; intermediate: the
    ``intermediate_dim`` hidden features), None for any other teacher."""
    return {"density": 1, "rgb": 4, "intermediate": intermediate_dim}.get(teacher)


class BoundedField(FeatureField):
    """A field on the world box ``bounds`` (density 0 outside) with an occupancy grid."""

    kind: str = ""

    def __init__(self, teacher: str, feature_dim: int, bounds: torch.Tensor, render_step: float,
                 occupancy_resolution: tuple[int, int, int], intermediate_dim: int,
                 near_plane: float = NEAR_PLANE) -> None:
        super().__init__()
        self.teacher = teacher
        self.feature_dim = int(feature_dim)
        self.intermediate_dim = intermediate_dim
        self.render_step = float(render_step)
        self.near_plane = float(near_plane)  # m: rays start this far from the camera (training and rendering)
        self.render_chunk = 4096
        self.scan_path: str | None = None  # the scan it was trained on (recorded in the scene dir)
        # with pose refinement: frame index -> refined X_WC (in metrics.json, not in the weights)
        self.refined_poses: dict[int, np.ndarray] | None = None
        expected = baseline_feature_dim(teacher, intermediate_dim)
        if expected is not None and self.feature_dim != expected:
            raise ValueError(f"baseline teacher {teacher!r} has feature_dim {expected}, not {feature_dim}")
        self.register_buffer("bounds", torch.as_tensor(bounds, dtype=torch.float32).clone())
        self.occupancy = OccupancyGrid(self.bounds, occupancy_resolution)

    # -- subclass hooks (points in [0, 1]^3) -------------------------------------------------
    @abc.abstractmethod
    def _density(self, x01: torch.Tensor) -> torch.Tensor: ...

    @abc.abstractmethod
    def _color(self, x01: torch.Tensor) -> torch.Tensor: ...

    @abc.abstractmethod
    def _feature(self, x01: torch.Tensor) -> torch.Tensor:
        """The distilled teacher feature."""

    @abc.abstractmethod
    def _intermediate(self, x01: torch.Tensor) -> torch.Tensor:
        """The geometry / colour network's hidden features (the 'intermediate' baseline)."""

    def _density_and_color(self, x01: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Both in one pass where the colour shares the density network (NeRF); None otherwise."""
        return None

    @abc.abstractmethod
    def config_dict(self) -> dict[str, Any]:
        """JSON-serialisable arguments that rebuild this field (see ``fields.scene``)."""

    @classmethod
    @abc.abstractmethod
    def from_config(cls, config: dict[str, Any]) -> "BoundedField": ...

    # -- world-frame queries -----------------------------------------------------------------
    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.bounds[0]) / (self.bounds[1] - self.bounds[0])

    def _inside(self, x01: torch.Tensor) -> torch.Tensor:
        return ((x01 >= 0) & (x01 <= 1)).all(-1)

    def density(self, x: torch.Tensor) -> torch.Tensor:
        x01 = self.normalize(x)
        sigma = self._density(x01)
        return torch.where(self._inside(x01), sigma, torch.zeros_like(sigma))

    def color(self, x: torch.Tensor) -> torch.Tensor:
        return self._color(self.normalize(x))

    def feature(self, x: torch.Tensor) -> torch.Tensor:
        if self.teacher == "density":
            return self.alpha(x, BASELINE_ALPHA_DELTA)[:, None]
        if self.teacher == "rgb":
            return torch.cat([self.color(x), self.alpha(x, BASELINE_ALPHA_DELTA)[:, None]], dim=-1)
        if self.teacher == "intermediate":
            return self._intermediate(self.normalize(x))
        return self._feature(self.normalize(x))

    # -- rendering ---------------------------------------------------------------------------
    def render_rays(self, origins: torch.Tensor, dirs: torch.Tensor, outputs: tuple[str, ...],
                    t_min: torch.Tensor | None = None, t_max: torch.Tensor | None = None,
                    return_samples: bool = False) -> dict[str, torch.Tensor]:
        """Volume-renders rays (differentiable). Keys: ``rgb``, ``feature``, ``t`` (expected
        distance along the ray), ``accumulation``; with ``return_samples`` also the packed
        ``samples`` (ray_idx, t, weights, delta)."""
        n = origins.shape[0]
        ray_idx, t, delta = sample_rays(origins, dirs, self.occupancy, self.render_step, t_min, t_max,
                                        self.near_plane)
        pts = origins[ray_idx] + dirs[ray_idx] * t[:, None]
        x01 = self.normalize(pts)
        shared = self._density_and_color(x01) if "rgb" in outputs else None
        sigma = shared[0] if shared is not None else self._density(x01)
        sigma = torch.where(self._inside(x01), sigma, torch.zeros_like(sigma))
        weights = composite_weights(sigma, delta, ray_idx, n)
        out: dict[str, Any] = {"accumulation": torch.zeros(n, device=origins.device).index_add(0, ray_idx, weights)}
        keep = weights > MIN_WEIGHT
        w_k, idx_k, pts_k = weights[keep], ray_idx[keep], pts[keep]
        if "t" in outputs or "depth" in outputs:
            t_sum = accumulate(w_k, t[keep][:, None], idx_k, n)[:, 0]
            out["t"] = torch.where(out["accumulation"] > 1e-6, t_sum / out["accumulation"].clamp(min=1e-6),
                                   torch.zeros_like(t_sum))
        if "rgb" in outputs:
            rgb = shared[1][keep] if shared is not None else self.color(pts_k)
            out["rgb"] = accumulate(w_k, rgb, idx_k, n)
        if "feature" in outputs:
            out["feature"] = accumulate(w_k, self.feature(pts_k), idx_k, n)
        if return_samples:
            out["samples"] = (ray_idx, t, weights, delta)
        return out

    @torch.no_grad()
    def render_pixels(self, X_WC: np.ndarray, intrinsics: CameraIntrinsics, u: torch.Tensor, v: torch.Tensor,
                      outputs: tuple[str, ...] = ("rgb", "depth", "feature")) -> dict[str, torch.Tensor]:
        """Renders the pixels (u, v) (any shape) of a camera, in chunks of ``render_chunk`` rays."""
        shape = u.shape
        origins, dirs, z_per_t = camera_rays(X_WC, intrinsics, u.to(self.bounds.device).float(),
                                             v.to(self.bounds.device).float())
        want = tuple(outputs) + (("t",) if "depth" in outputs else ())
        parts: dict[str, list[torch.Tensor]] = {}
        for s in range(0, origins.shape[0], self.render_chunk):
            sl = slice(s, s + self.render_chunk)
            r = self.render_rays(origins[sl], dirs[sl], want)
            if "depth" in outputs:
                r["depth"] = r["t"] * z_per_t[sl]
            for key in outputs:
                parts.setdefault(key, []).append(r[key])
        result = {}
        for key in outputs:
            val = torch.cat(parts[key]) if parts.get(key) else torch.zeros(0, device=origins.device)
            result[key] = val.reshape(*shape, *val.shape[1:])
        return result

    def render(self, X_WC: np.ndarray, intrinsics: CameraIntrinsics,
               outputs: tuple[str, ...] = ("rgb", "depth", "feature")) -> dict[str, torch.Tensor]:
        unknown = set(outputs) - {"rgb", "depth", "feature", "accumulation"}
        if unknown:
            raise ValueError(f"unknown render outputs {sorted(unknown)}; choose from rgb, depth, feature, accumulation")
        u, v = image_pixels(intrinsics, device=self.bounds.device)
        return self.render_pixels(X_WC, intrinsics, u, v, outputs)
