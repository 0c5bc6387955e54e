"""Test-wide settings: offline drake_models, few threads, deterministic seeds."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

_SHARED_MODELS = Path(__file__).resolve().parents[2] / "shared" / "drake_models"
if not os.environ.get("F3RM_DRAKE_MODELS") and _SHARED_MODELS.is_dir():
    os.environ["F3RM_DRAKE_MODELS"] = str(_SHARED_MODELS)
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(autouse=True)
def _seed_everything():
    import numpy as np
    import torch

    np.random.seed(0)
    torch.manual_seed(0)
    yield
