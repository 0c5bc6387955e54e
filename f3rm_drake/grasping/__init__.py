"""Few-shot 6-DOF grasp/place poses from demos or text in a feature field (no Drake import).

Public API: :class:`Demo` (+ ``load_demos``, ``save_demos``,
``make_demos_from_ground_truth``), :class:`Task` (+ ``make_task``,
``load_tasks``), :class:`InferenceConfig` (+ ``preset``, ``PRESETS``),
:func:`infer_poses`, :func:`infer_language`, :class:`GraspResult`,
``collision_free_mask``, ``retrieve_task``. Formats: ``docs/formats.md``.
"""

from f3rm_drake.grasping.collision import collision_free_mask
from f3rm_drake.grasping.config import PRESETS, InferenceConfig, preset
from f3rm_drake.grasping.demos import Demo, load_demos, make_demos_from_ground_truth, save_demos
from f3rm_drake.grasping.inference import GraspResult, infer_poses
from f3rm_drake.grasping.language import infer_language, retrieve_task
from f3rm_drake.grasping.task import Task, load_tasks, make_task

__all__ = [
    "Demo", "GraspResult", "InferenceConfig", "PRESETS", "Task", "collision_free_mask", "infer_language",
    "infer_poses", "load_demos", "load_tasks", "make_demos_from_ground_truth", "make_task", "preset",
    "retrieve_task", "save_demos",
]
