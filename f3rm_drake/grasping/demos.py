"""Demonstrations: gripper poses X_WG that achieve a task in a demo scene.

JSON file (format ``f3rm-drake-demos``, version 1)::

    {"format": "f3rm-drake-demos", "version": 1,
     "demos": [{"task": "mug_handle", "scene": "runs/demoscene",
                "X_WG": [[4x4]], "quaternion_wxyz": [w, x, y, z],
                "translation": [x, y, z], "label": "..."}]}

``scene`` is the scan or field directory the demo was given in. ``X_WG`` is
authoritative; the quaternion and translation are written for readability and
checked against it on load.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from f3rm_drake.grasping.poses import check_pose, pose_to_json
from f3rm_drake.io import atomic_write_json, read_json

DEMOS_FORMAT = "f3rm-drake-demos"
DEMOS_VERSION = 1


@dataclasses.dataclass
class Demo:
    """One demonstration: ``task`` name, ``scene`` directory, gripper pose ``X_WG`` (4x4), ``label``."""

    task: str
    scene: str
    X_WG: np.ndarray
    label: str = ""

    def __post_init__(self) -> None:
        if not str(self.task).strip():
            raise ValueError("a demo needs a non-empty task name")
        self.X_WG = check_pose(self.X_WG, f"demo X_WG of task {self.task!r}")
        self.scene = str(self.scene)

    def to_json(self) -> dict:
        return {"task": self.task, "scene": self.scene, **pose_to_json(self.X_WG), "label": self.label}

    @classmethod
    def from_json(cls, d: dict) -> "Demo":
        missing = {"task", "scene", "X_WG"} - set(d)
        if missing:
            raise ValueError(f"demo entry lacks {sorted(missing)}: {d}")
        demo = cls(d["task"], d["scene"], np.asarray(d["X_WG"], dtype=float), d.get("label", ""))
        if "quaternion_wxyz" in d:
            w, x, y, z = d["quaternion_wxyz"]
            R = Rotation.from_quat([x, y, z, w]).as_matrix()
            if not np.allclose(R, demo.X_WG[:3, :3], atol=1e-4):
                raise ValueError(f"demo of task {demo.task!r}: quaternion_wxyz {d['quaternion_wxyz']} "
                                 f"disagrees with X_WG; fix or delete one of them")
        if "translation" in d and not np.allclose(d["translation"], demo.X_WG[:3, 3], atol=1e-6):
            raise ValueError(f"demo of task {demo.task!r}: translation {d['translation']} disagrees with X_WG")
        return demo


def save_demos(path: str | Path, demos: list[Demo]) -> None:
    """Writes ``demos`` atomically as a demos JSON file."""
    atomic_write_json(path, {"format": DEMOS_FORMAT, "version": DEMOS_VERSION,
                             "demos": [d.to_json() for d in demos]})


def load_demos(path: str | Path, task: str | None = None) -> list[Demo]:
    """Reads a demos JSON file (only the demos of ``task`` when given)."""
    data = read_json(path, "demos file")
    if not isinstance(data, dict) or data.get("format") != DEMOS_FORMAT:
        raise ValueError(f"{path} is not a demos file (expected format {DEMOS_FORMAT!r})")
    if data.get("version") != DEMOS_VERSION:
        raise ValueError(f"{path}: demos version {data.get('version')} is not supported (expected {DEMOS_VERSION})")
    demos = [Demo.from_json(d) for d in data.get("demos", [])]
    if task is not None:
        demos = [d for d in demos if d.task == task]
    return demos


def make_demos_from_ground_truth(scan_dir: str | Path, task: str) -> list[Demo]:
    """Demos of ``task`` from ``<scan_dir>/ground_truth.json``: each target object's canonical pose.

    Uses the first entry of ``task_poses[task]`` of each object (targets first;
    distractors only if no target has the task).
    """
    scan_dir = Path(scan_dir)
    gt = read_json(scan_dir / "ground_truth.json", "scan ground truth")
    objects = [o for o in gt.get("objects", []) if o.get("task_poses", {}).get(task)]
    targets = [o for o in objects if o.get("role") == "target"] or objects
    if not targets:
        known = sorted({t for o in gt.get("objects", []) for t in o.get("task_poses", {})})
        raise ValueError(f"no object in {scan_dir} has task poses for {task!r}; tasks there: {known}")
    return [Demo(task, str(scan_dir), np.asarray(o["task_poses"][task][0], dtype=float),
                 f"{task} on {o.get('description', o['name'])} ({o['name']})") for o in targets]
