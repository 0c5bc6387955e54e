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


@pytest.fixture(scope="session")
def tiny_scan(tmp_path_factory) -> Path:
    """Kinematic scan, 12 views at 160x90, of ``generate_settled_scene("mug_handle", seed=0)``
    (docs/formats.md#scan-directory); the scene is in ``tiny_scan / "scene"``."""
    from f3rm_drake.systems.scene_settle import generate_settled_scene
    from f3rm_drake.systems.scan import run_scan

    root = tmp_path_factory.mktemp("tiny_scan")
    scene = generate_settled_scene("mug_handle", seed=0, out_dir=root / "scene_src")
    return run_scan(scene, root / "scan", views=12, width=160, height=90, mode="kinematic", progress=False)
