"""The ``FeatureField`` interface used by the grasp optimiser (no Drake import).

Points are (N, 3) tensors in the world (robot base) frame W, metres, on the
field's device. Every query is differentiable with respect to the points, so
poses can be optimised through the field.
"""

from __future__ import annotations

import abc

import numpy as np
import torch

from f3rm_drake.data.scan import CameraIntrinsics


class FeatureField(torch.nn.Module, abc.ABC):
    """Density, colour and teacher features of a scene.

    Attributes: ``teacher`` (teacher registry name; for the paper's baselines
    ``density``, ``rgb`` and ``intermediate`` the feature is read from the
    field itself), ``feature_dim`` (D), ``bounds`` ((2, 3) world AABB the field
    is defined on; outside it density is 0).
    """

    teacher: str
    feature_dim: int
    bounds: torch.Tensor

    @abc.abstractmethod
    def density(self, x: torch.Tensor) -> torch.Tensor:
        """Volume density sigma (1/m), shape (N,)."""

    @abc.abstractmethod
    def color(self, x: torch.Tensor) -> torch.Tensor:
        """RGB in [0, 1], shape (N, 3)."""

    @abc.abstractmethod
    def feature(self, x: torch.Tensor) -> torch.Tensor:
        """The teacher's feature (or the baseline feature), shape (N, D)."""

    def alpha(self, x: torch.Tensor, delta: float) -> torch.Tensor:
        """Opacity of a step ``delta`` (m): 1 - exp(-sigma(x) * delta), shape (N,)."""
        return 1.0 - torch.exp(-self.density(x) * delta)

    def density_and_feature(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(sigma, feature) in one call; subclasses may share work between the two."""
        return self.density(x), self.feature(x)

    @abc.abstractmethod
    def render(
        self,
        X_WC: np.ndarray,
        intrinsics: CameraIntrinsics,
        outputs: tuple[str, ...] = ("rgb", "depth", "feature"),
    ) -> dict[str, torch.Tensor]:
        """Renders a camera (X_WC camera-to-world, OpenCV convention).

        Returns the requested images: ``rgb`` (H, W, 3), ``depth`` (H, W) metres
        along the optical axis, ``feature`` (H, W, D), ``accumulation`` (H, W).
        """
