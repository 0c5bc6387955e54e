"""The simulated world: the Panda welded on a table in front of the workspace.

World frame W = ``panda_link0`` (robot base); the table top is z = 0.
Scene objects (``f3rm_drake.scenes``) are added on top by model directives.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    Box,
    GeometryInstance,
    MakePhongIllustrationProperties,
    PerceptionProperties,
    ProximityProperties,
    RenderLabel,
    Rgba,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex

from f3rm_drake.systems.drake_models import ENV_VAR, PANDA_URL, make_parser

#: Render labels (saved in scan label images): 0 background, 50 table top,
#: 60 robot (arm, hand, selfie stick, camera), 100 and up scene object parts.
BACKGROUND_LABEL = 0
TABLE_LABEL = 50
ROBOT_LABEL = 60
FIRST_OBJECT_LABEL = 100
#: Table extent in W: the top face is z = 0.
TABLE_MIN = np.array([-0.35, -0.75, -0.05])
TABLE_MAX = np.array([1.05, 0.75, 0.0])
TABLE_RGBA = (0.62, 0.47, 0.33, 1.0)


@dataclasses.dataclass
class World:
    """Handles to the parts of the world in a plant."""

    plant: MultibodyPlant
    panda: ModelInstanceIndex
    table: ModelInstanceIndex


def add_table(plant: MultibodyPlant) -> ModelInstanceIndex:
    """Welds the table box to the world with visual, collision and a render label."""
    instance = plant.AddModelInstance("table")
    body = plant.AddRigidBody("table_top", instance)
    size = TABLE_MAX - TABLE_MIN
    X_WB = RigidTransform(0.5 * (TABLE_MIN + TABLE_MAX))
    plant.WeldFrames(plant.world_frame(), body.body_frame(), X_WB)
    shape = Box(*size)
    proximity = ProximityProperties()
    AddContactMaterial(friction=CoulombFriction(0.8, 0.6), properties=proximity)
    AddCompliantHydroelasticProperties(resolution_hint=0.05, hydroelastic_modulus=1e7,
                                       properties=proximity)
    plant.RegisterCollisionGeometry(body, RigidTransform(), shape, "table_collision", proximity)
    visual = GeometryInstance(RigidTransform(), shape, "table_visual")
    visual.set_illustration_properties(MakePhongIllustrationProperties(np.array(TABLE_RGBA)))
    perception = PerceptionProperties()
    perception.AddProperty("phong", "diffuse", Rgba(*TABLE_RGBA))
    perception.AddProperty("label", "id", RenderLabel(TABLE_LABEL))
    visual.set_perception_properties(perception)
    plant.RegisterVisualGeometry(body, visual)
    return instance


def add_panda(plant: MultibodyPlant, parser=None) -> ModelInstanceIndex:
    """Adds the Panda arm + hand (drake_models) welded at the origin of W."""
    parser = parser or make_parser(plant)
    try:
        (panda,) = parser.AddModels(url=PANDA_URL)
    except RuntimeError as e:
        if "drake_models" not in str(e):
            raise
        raise RuntimeError(
            f"Drake's drake_models package (the Panda) is missing and could not be downloaded. "
            f"Set {ENV_VAR} to a local drake_models copy. Drake said: {str(e).splitlines()[0]}") from e
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("panda_link0", panda))
    return panda


def add_world(plant: MultibodyPlant, parser=None) -> World:
    """Adds the Panda and the table to ``plant`` (call before ``Finalize``)."""
    parser = parser or make_parser(plant)
    panda = add_panda(plant, parser)
    table = add_table(plant)
    return World(plant, panda, table)
