"""Few-shot 6-DOF grasp/place poses from demos or text in a feature field (no Drake import).

Public API: :class:`Demo` (+ ``load_demos``, ``save_demos``,
``make_demos_from_ground_truth``), :class:`Task` (+ ``make_task``,
``load_tasks``), :class:`InferenceConfig`, :func:`infer_poses`,
:func:`infer_language`, :class:`GraspResult`. Formats: ``docs/grasping.md``.
"""

from f3rm_drake.grasping.demos import Demo, load_demos, make_demos_from_ground_truth, save_demos
from f3rm_drake.grasping.inference import (
    GraspResult,
    collision_free_mask,
    InferenceConfig,
    infer_language,
    infer_poses,
    retrieve_task,
)
from f3rm_drake.grasping.task import Task, load_tasks, make_task

__all__ = [
    "Demo", "GraspResult", "collision_free_mask", "InferenceConfig", "Task", "infer_language", "infer_poses", "load_demos",
    "load_tasks", "make_demos_from_ground_truth", "make_task", "retrieve_task", "save_demos",
]
