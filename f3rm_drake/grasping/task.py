"""Tasks: query points in the gripper frame and the field's features at the demos.

JSON file (format ``f3rm-drake-task``, version 1)::

    {"format": "f3rm-drake-task", "version": 1, "name": "mug_handle",
     "teacher": "clip-vit-l14-336", "feature_dim": 768, "voxel_size": 0.0075,
     "query_points": [[x, y, z] * N_q],            # in G, metres
     "query_point_distribution": {"mean": [...], "std": [...], "seed": 0},
     "demos": [{"scene", "X_WG", "quaternion_wxyz", "translation", "label",
                "density": [N_q],                  # raw sigma (1/m) at X_WG @ query_points
                "features": [[D] * N_q]}],         # raw teacher features there
     "embedding": [[D] * N_q]}                     # Z_M at voxel_size (readability)

alpha = 1 - exp(-density * delta) is recomputed for the delta of each
inference, so one task serves any voxel size (paper Sec. 3.2).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
import yaml

from f3rm_drake.fields.base import FeatureField
from f3rm_drake.frames import WORKSPACE_MAX, WORKSPACE_MIN
from f3rm_drake.grasping.demos import Demo
from f3rm_drake.io import atomic_write_json, read_json

TASK_FORMAT = "f3rm-drake-task"
TASK_VERSION = 1
TASK_CONFIGS = Path(__file__).with_name("task_configs.yaml")
DEFAULT_VOXEL_SIZE = 0.0075


def query_point_distribution(task_name: str, config_path: str | Path = TASK_CONFIGS) -> dict:
    """The task's query-point Gaussian {num_points, mean, std, seed} (``default`` if unlisted)."""
    configs = yaml.safe_load(Path(config_path).read_text())
    cfg = dict(configs.get(task_name, configs["default"]))
    if len(cfg["mean"]) != 3 or len(cfg["std"]) != 3 or min(cfg["std"]) <= 0:
        raise ValueError(f"{config_path}: task {task_name!r} needs a 3-vector mean and a positive 3-vector std")
    return cfg


def sample_query_points(distribution: dict) -> np.ndarray:
    """(N_q, 3) points in G drawn from N(mean, diag(std^2)) with the distribution's seed."""
    rng = np.random.default_rng(distribution["seed"])
    pts = rng.normal(distribution["mean"], distribution["std"], size=(distribution["num_points"], 3))
    return pts.astype(np.float32)


def field_device(field: FeatureField) -> torch.device:
    """The device a field expects its query points on."""
    return field.bounds.device


def alpha_from_density(density: torch.Tensor, delta: float) -> torch.Tensor:
    """alpha = 1 - exp(-sigma * delta) (paper Eq. 1)."""
    return 1.0 - torch.exp(-density * delta)


@dataclasses.dataclass
class Task:
    """A task learnt from demos (see the module docstring for the JSON file).

    ``query_points`` (N_q, 3) in G; ``demo_density`` (N_demo, N_q) raw sigma;
    ``demo_features`` (N_demo, N_q, D) raw features; ``demos`` the demos they came from.
    """

    name: str
    teacher: str
    feature_dim: int
    query_points: np.ndarray
    demo_density: np.ndarray
    demo_features: np.ndarray
    demos: list[Demo]
    voxel_size: float = DEFAULT_VOXEL_SIZE
    query_point_distribution: dict = dataclasses.field(default_factory=dict)

    def demo_embeddings(self, delta: float) -> np.ndarray:
        """(N_demo, N_q, D) alpha-weighted demo features z_T for step ``delta``."""
        alpha = 1.0 - np.exp(-self.demo_density * delta)
        return alpha[..., None] * self.demo_features

    def embedding(self, delta: float) -> np.ndarray:
        """Task embedding Z_M (N_q, D): the mean of the demo embeddings."""
        return self.demo_embeddings(delta).mean(axis=0)

    def retrieval_feature(self, delta: float) -> np.ndarray:
        """(D,) Z_M averaged over the query points, compared with text queries."""
        return self.embedding(delta).mean(axis=0)

    def check_field(self, field: FeatureField) -> None:
        """ValueError when ``field`` has another teacher or feature dimension than the task."""
        if field.teacher != self.teacher or int(field.feature_dim) != int(self.feature_dim):
            raise ValueError(
                f"task {self.name!r} was made with teacher {self.teacher!r} (D={self.feature_dim}) but the "
                f"field has teacher {field.teacher!r} (D={field.feature_dim}); re-make the task from its "
                f"demos with a field of the same teacher (f3rm-drake task ...)")

    def to_json(self) -> dict:
        demos = [{**d.to_json(), "density": self.demo_density[i].tolist(),
                  "features": self.demo_features[i].tolist()} for i, d in enumerate(self.demos)]
        return {"format": TASK_FORMAT, "version": TASK_VERSION, "name": self.name,
                "teacher": self.teacher, "feature_dim": int(self.feature_dim),
                "voxel_size": self.voxel_size, "query_points": self.query_points.tolist(),
                "query_point_distribution": self.query_point_distribution, "demos": demos,
                "embedding": self.embedding(self.voxel_size).tolist()}

    @classmethod
    def from_json(cls, data: dict, source: str = "task") -> "Task":
        if not isinstance(data, dict) or data.get("format") != TASK_FORMAT:
            raise ValueError(f"{source} is not a task file (expected format {TASK_FORMAT!r})")
        if data.get("version") != TASK_VERSION:
            raise ValueError(f"{source}: task version {data.get('version')} is not supported (expected {TASK_VERSION})")
        demos = [Demo.from_json({"task": data["name"], **d}) for d in data["demos"]]
        task = cls(name=data["name"], teacher=data["teacher"], feature_dim=int(data["feature_dim"]),
                   query_points=np.asarray(data["query_points"], dtype=np.float32),
                   demo_density=np.asarray([d["density"] for d in data["demos"]], dtype=np.float32),
                   demo_features=np.asarray([d["features"] for d in data["demos"]], dtype=np.float32),
                   demos=demos, voxel_size=float(data.get("voxel_size", DEFAULT_VOXEL_SIZE)),
                   query_point_distribution=data.get("query_point_distribution", {}))
        n_q = len(task.query_points)
        if task.demo_features.shape[1:] != (n_q, task.feature_dim) or task.demo_density.shape[1:] != (n_q,):
            raise ValueError(f"{source}: demo features {task.demo_features.shape} / density "
                             f"{task.demo_density.shape} do not match {n_q} query points of dimension "
                             f"{task.feature_dim}")
        return task

    def save(self, path: str | Path) -> None:
        """Writes the task JSON atomically."""
        atomic_write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "Task":
        return cls.from_json(read_json(path, "task file"), str(path))


def load_tasks(path: str | Path) -> list[Task]:
    """One task file, or every ``*.json`` task in a directory (sorted by name)."""
    path = Path(path)
    files = sorted(path.glob("*.json")) if path.is_dir() else [path]
    if not files:
        raise FileNotFoundError(f"no task files (*.json) in {path}; make them with `f3rm-drake task`")
    return [Task.load(f) for f in files]


def make_task(name: str, demos: list[Demo], fields: FeatureField | dict[str, FeatureField],
              query_points: np.ndarray | None = None, voxel_size: float = DEFAULT_VOXEL_SIZE,
              workspace: tuple = (WORKSPACE_MIN, WORKSPACE_MAX), config_path: str | Path = TASK_CONFIGS) -> Task:
    """Samples the fields at the demos' query points and builds the task.

    ``fields`` is one field for all demos or a mapping demo.scene -> field.
    Query points default to the task's Gaussian in ``task_configs.yaml``.
    """
    if not demos:
        raise ValueError(f"task {name!r} needs at least one demo")
    distribution = {}
    if query_points is None:
        distribution = query_point_distribution(name, config_path)
        query_points = sample_query_points(distribution)
    query_points = np.asarray(query_points, dtype=np.float32)
    lo, hi = np.asarray(workspace[0]), np.asarray(workspace[1])
    densities, features, teachers = [], [], set()
    for demo in demos:
        field = fields if isinstance(fields, FeatureField) else fields.get(demo.scene)
        if field is None:
            raise ValueError(f"no field given for demo scene {demo.scene!r} (have {sorted(fields)})")
        teachers.add((field.teacher, int(field.feature_dim)))
        t = demo.X_WG[:3, 3]
        b = field.bounds.detach().cpu().numpy()
        if np.any(t < lo) or np.any(t > hi) or np.any(t < b[0]) or np.any(t > b[1]):
            raise ValueError(f"demo {demo.label or demo.task!r} at {t.round(3).tolist()} is outside the "
                             f"workspace {lo.tolist()}..{hi.tolist()} or the field bounds {b.tolist()}")
        points = query_points @ demo.X_WG[:3, :3].T + demo.X_WG[:3, 3]
        with torch.no_grad():
            x = torch.as_tensor(points, dtype=torch.float32, device=field_device(field))
            sigma, f = field.density_and_feature(x)
        densities.append(sigma.float().cpu().numpy())
        features.append(f.float().cpu().numpy())
    if len(teachers) > 1:
        raise ValueError(f"the demos of task {name!r} come from fields of different teachers: {sorted(teachers)}")
    (teacher, dim), = teachers
    return Task(name=name, teacher=teacher, feature_dim=dim, query_points=query_points,
                demo_density=np.stack(densities), demo_features=np.stack(features), demos=list(demos),
                voxel_size=voxel_size, query_point_distribution=distribution)
