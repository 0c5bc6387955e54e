"""Scene objects: rigid bodies of labelled parts, and what the object families share.

Each ``make_*`` function (``mugs``, ``caterpillars``, ``screwdrivers``,
``cups_and_racks``, ``distractors``) takes a numpy Generator (and for task
objects an optional demo index) and returns a :class:`SceneObject` in its
object frame O: origin at the centre of its footprint on the table (z = 0 the
table plane when resting upright), z up. Task poses are X_WG gripper poses
(frame G of ``f3rm_drake.frames``) computed from the settled object pose X_WO.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import trimesh

from f3rm_drake.scenes.shapes import Part, Primitive, primitives_mesh, rot_y

DOWN = np.array([0.0, 0.0, -1.0])
UP = np.array([0.0, 0.0, 1.0])
#: How far below a rim top the fingertip centre pinches a wall.
RIM_GRASP_DEPTH = 0.008
#: Rest rotation of a z-axis object lying on its +x flat (object z -> world x, +x -> down).
LYING = rot_y(0.5 * np.pi)


def _no_poses(X_WO: np.ndarray) -> dict[str, list[np.ndarray]]:
    return {}


@dataclasses.dataclass
class SceneObject:
    """A rigid object made of labelled parts (see ``f3rm_drake.scenes.shapes.Part``).

    ``rest`` lists resting rotations R_WO (before a random yaw); ``welded``
    objects (racks, holders) are fixed to the world; ``layout`` replaces the
    collision primitives for footprint / rest-height computations when the
    collision geometry is a mesh (drake_models items); ``mount`` = (parent,
    X_PO) places the object on a welded parent instead of on the table;
    ``region`` ((x_min, y_min), (x_max, y_max)) overrides where its centre goes
    and ``yaw_range`` bounds its random yaw (+-, radians) about the rest pose;
    ``clearance`` (m), when set, is the free room ``layout`` keeps around it
    instead of its role's default.
    """

    category: str
    description: str
    attributes: dict
    parts: list[Part]
    mass: float
    rest: list[np.ndarray] = dataclasses.field(default_factory=lambda: [np.eye(3)])
    frames_O: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    task_poses: Callable[[np.ndarray], dict[str, list[np.ndarray]]] = _no_poses
    welded: bool = False
    dims: dict = dataclasses.field(default_factory=dict)
    layout: list[Primitive] | None = None
    mount: tuple["SceneObject", np.ndarray] | None = None
    region: tuple[tuple[float, float], tuple[float, float]] | None = None
    yaw_range: float = np.pi
    clearance: float | None = None
    name: str = ""

    def collision_primitives(self) -> list[Primitive]:
        """The pieces used for layout: ``layout`` or all parts' collision primitives."""
        if self.layout is not None:
            return list(self.layout)
        return [p for part in self.parts for p in part.collision]

    def hull(self) -> trimesh.Trimesh:
        """Convex hull of the collision pieces in O."""
        return primitives_mesh(self.collision_primitives()).convex_hull


def size_word(volume_litres: float, small: float, large: float) -> str:
    """'small' / 'medium' / 'large' from a bounding volume and two thresholds."""
    return "small" if volume_litres < small else "large" if volume_litres > large else "medium"
