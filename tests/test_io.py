"""Atomic writes and frame conventions: nothing half-written, conversions exact."""

import json

import numpy as np
import pytest

from f3rm_drake.frames import is_rigid_transform, opencv_to_opengl, opengl_to_opencv
from f3rm_drake.io import atomic_directory, atomic_write_json, read_json


def test_atomic_directory_leaves_nothing_on_error(tmp_path):
    out = tmp_path / "scan"
    with pytest.raises(RuntimeError):
        with atomic_directory(out) as tmp:
            (tmp / "half.txt").write_text("x")
            raise RuntimeError("crash")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_atomic_directory_overwrite_replaces_only_when_complete(tmp_path):
    out = tmp_path / "scene"
    with atomic_directory(out) as tmp:
        (tmp / "v1").write_text("1")
    with pytest.raises(FileExistsError):
        with atomic_directory(out):
            pass
    with pytest.raises(ValueError):
        with atomic_directory(out, overwrite=True) as tmp:
            (tmp / "v2").write_text("2")
            raise ValueError
    assert (out / "v1").exists() and not (out / "v2").exists()
    with atomic_directory(out, overwrite=True) as tmp:
        (tmp / "v2").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == ["v2"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]


def test_json_round_trip_and_truncation_message(tmp_path):
    path = tmp_path / "r.json"
    atomic_write_json(path, {"X": np.eye(4), "n": np.int64(3)})
    data = read_json(path)
    assert data["n"] == 3 and np.allclose(data["X"], np.eye(4))
    path.write_text(json.dumps({"a": 1})[:-2])
    with pytest.raises(ValueError, match="truncated"):
        read_json(path, "grasp results")


def test_camera_convention_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, rng.normal(size=3)
    gl = opencv_to_opengl(X)
    # OpenGL looks down -z: the optical axis (OpenCV +z) is the negated third column.
    assert np.allclose(gl[:3, 2], -X[:3, 2]) and np.allclose(gl[:3, 1], -X[:3, 1])
    assert np.allclose(opengl_to_opencv(gl), X)
    assert is_rigid_transform(X) and not is_rigid_transform(2 * X)
    X_nan = X.copy()
    X_nan[0, 3] = np.nan
    assert not is_rigid_transform(X_nan)
