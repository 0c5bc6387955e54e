"""The shared state of one inference run: field, config, device and dtype, counts and stage timings."""

from __future__ import annotations

import time

import torch

from f3rm_drake.fields.base import FeatureField
from f3rm_drake.grasping.config import InferenceConfig
from f3rm_drake.grasping.task import alpha_from_density, field_device


class InferenceRun:
    """One run of :func:`infer_poses` / :func:`infer_language` over ``field`` with ``config``.

    ``counts`` and ``timings`` (seconds per stage, see :meth:`lap`) end up in the ``GraspResult``.
    """

    def __init__(self, field: FeatureField, config: InferenceConfig) -> None:
        self.field, self.cfg = field, config
        self.device = torch.device(config.device) if config.device else field_device(field)
        self.dtype = getattr(torch, config.dtype)
        self.timings: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self._t = time.perf_counter()

    def fork(self) -> "InferenceRun":
        """A run over the same field and config with a copy of the counts so far, no timings, its clock at now
        (for a search that runs beside others)."""
        other = InferenceRun(self.field, self.cfg)
        other.device, other.dtype, other.counts = self.device, self.dtype, dict(self.counts)
        return other

    def lap(self, stage: str) -> None:
        """Adds the time since the last lap to ``timings[stage]``."""
        if self.device.type == "cuda":  # the stage's queued kernels are its time, not the next stage's
            torch.cuda.synchronize(self.device)
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self._t
        self._t = now

    def alpha_features(self, x: torch.Tensor) -> torch.Tensor:
        """alpha-weighted features f_alpha(x), (N, D), differentiable."""
        sigma, f = self.field.density_and_feature(x)
        return alpha_from_density(sigma.to(self.dtype), self.cfg.voxel_size)[:, None] * f.to(self.dtype)
