"""A synthetic mug scene with known answers, shared by the grasping tests: blob fields of mugs (body and
handle features), demo poses and the test pose, and the inference settings at test size."""

from __future__ import annotations

import numpy as np

from f3rm_drake.grasping.synthetic import BlobField, mug_blobs, random_unit_features

WS = ((0.2, -0.2, 0.005), (0.6, 0.2, 0.2))
DIM = 32
BODY, HANDLE, OTHER = random_unit_features(3, DIM, seed=0)


def X_z(angle: float, p) -> np.ndarray:
    X = np.eye(4)
    c, s = np.cos(angle), np.sin(angle)
    X[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    X[:3, 3] = p
    return X


def mug_field(*X_WOs, extra=None, teacher="synthetic") -> BlobField:
    parts = [mug_blobs(X, BODY, HANDLE) for X in X_WOs] + ([extra] if extra else [])
    return BlobField(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
                     np.concatenate([p[2] for p in parts]), bounds=WS, teacher=teacher)


#: The paper's algorithm at test size: fewer optimised poses and steps (CPU time budget).
FAST = dict(workspace=WS, max_poses=96, min_poses=48, steps=30, num_results=20)
DEMO_POSES = (X_z(0.3, [0.35, -0.05, 0.0]), X_z(-0.5, [0.45, 0.08, 0.0]))
TEST_POSE = X_z(1.2, [0.42, 0.0, 0.0])
