"""Procedural tabletop scenes for F3RM's tasks (object meshes and layout: numpy + trimesh, no Drake).

- ``generate_scene(task_family, seed, num_distractors=3, out_dir=None, role="test", settle=...)``
  writes a scene directory (SDF models, ``scene.dmd.yaml`` directives,
  ``scene.json`` ground truth) with the objects at the poses ``settle`` returns;
  ``f3rm_drake.systems.scene_settle.generate_settled_scene`` settles them with
  Drake. See ``docs/scenes.md``.
- ``TASK_FAMILIES`` the paper's five tasks; ``SCENE_FAMILIES`` adds ``"language"``.
"""

from f3rm_drake.scenes.generate import (
    DIRECTIVES_FILE,
    ROLES,
    SCENE_FAMILIES,
    SCENE_FILE,
    SCENE_FORMAT,
    SCENE_VERSION,
    TASK_FAMILIES,
    build_objects,
    generate_scene,
    scene_digest,
)
from f3rm_drake.scenes.labels import BACKGROUND_LABEL, FIRST_OBJECT_LABEL, ROBOT_LABEL, TABLE_LABEL
from f3rm_drake.scenes.objects import SceneObject
from f3rm_drake.scenes.sdf import BODY_LINK, SCENE_PACKAGE

__all__ = [
    "BACKGROUND_LABEL", "BODY_LINK", "DIRECTIVES_FILE", "FIRST_OBJECT_LABEL", "ROBOT_LABEL", "ROLES",
    "SCENE_FAMILIES", "SCENE_FILE", "SCENE_FORMAT", "SCENE_PACKAGE", "SCENE_VERSION", "TABLE_LABEL",
    "TASK_FAMILIES", "SceneObject", "build_objects", "generate_scene", "scene_digest",
]
