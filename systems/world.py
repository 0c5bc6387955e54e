"""The simulated world: the Panda welded on a table in front of the workspace.

World frame W = ``panda_link0`` (robot base); the table top is z = 0.
Scene objects (``f3rm_drake.scenes``) are added on top by model directives
(``add_scene``), each part's visual getting its render label from ``scene.json``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    LightParameter,
    RenderEngineVtkParams,
    AddContactMaterial,
    Box,
    GeometryInstance,
    MakePhongIllustrationProperties,
    PerceptionProperties,
    ProximityProperties,
    RenderLabel,
    Rgba,
    Role,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.parsing import LoadModelDirectives, ProcessModelDirectives
from pydrake.multibody.tree import ModelInstanceIndex

from f3rm_drake.io import read_json
from f3rm_drake.scenes.generate import DIRECTIVES_FILE, SCENE_FILE, SCENE_FORMAT, SCENE_VERSION
from f3rm_drake.scenes.labels import BACKGROUND_LABEL, FIRST_OBJECT_LABEL, ROBOT_LABEL, TABLE_LABEL
from f3rm_drake.scenes.sdf import BODY_LINK, SCENE_PACKAGE
from f3rm_drake.scenes.textures import table_texture_file
from f3rm_drake.systems.drake_models import ENV_VAR, PANDA_URL, make_parser

#: Render labels (saved in scan label images): 0 background, 50 table top,
#: 60 robot (arm, hand, selfie stick, camera), 100 and up scene object parts
#: (defined in ``f3rm_drake.scenes.labels``, re-exported here).
__all__ = ["BACKGROUND_LABEL", "FIRST_OBJECT_LABEL", "ROBOT_LABEL", "TABLE_LABEL", "World", "add_panda",
           "add_scene", "add_table", "add_world", "load_scene_ground_truth", "register_labelled_geometry",
           "render_engine_params", "set_render_label"]
#: Table extent in W: the top face is z = 0.
TABLE_MIN = np.array([-0.35, -0.75, -0.05])
TABLE_MAX = np.array([1.05, 0.75, 0.0])
TABLE_RGBA = (0.62, 0.47, 0.33, 1.0)
#: Mean colour of the table's wood texture (cameras see the texture, Meshcat TABLE_RGBA). The
#: camera renders a texture darker than the same diffuse colour: this one gives a mean table
#: pixel of (0.60, 0.50, 0.37), against (0.66, 0.58, 0.50) for a TABLE_RGBA table.
TABLE_TEXTURE_RGB = (0.93, 0.86, 0.72)


def render_engine_params() -> RenderEngineVtkParams:
    """RenderEngineVtk settings that show the scene's colours: a key light from above
    and a fill headlight (Drake's default single light renders PBR colours dark)."""
    params = RenderEngineVtkParams()
    params.lights = [
        LightParameter(type="directional", direction=[0.3, 0.2, -1.0], intensity=1.6, frame="world"),
        LightParameter(type="directional", direction=[0.0, 0.0, 1.0], intensity=0.8, frame="camera"),
    ]
    return params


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
    proximity = ProximityProperties()
    AddCompliantHydroelasticProperties(resolution_hint=0.05, hydroelastic_modulus=1e7,
                                       properties=proximity)
    register_labelled_geometry(plant, body, RigidTransform(), Box(*size), "table", TABLE_RGBA, TABLE_LABEL,
                               proximity, diffuse_map=table_texture_file(tuple(size[:2]), TABLE_TEXTURE_RGB))
    return instance


def register_labelled_geometry(plant: MultibodyPlant, body, X_BG: RigidTransform, shape, name: str, rgba,
                               label: int, proximity: ProximityProperties | None = None,
                               diffuse_map: Path | None = None) -> None:
    """Registers ``shape`` on ``body`` as collision (friction 0.8 / 0.6 added) and as a visual
    coloured ``rgba`` with render label ``label`` (names ``<name>_collision``, ``<name>_visual``);
    cameras see the image ``diffuse_map`` on it instead of ``rgba`` when one is given."""
    proximity = ProximityProperties(proximity) if proximity is not None else ProximityProperties()
    AddContactMaterial(friction=CoulombFriction(0.8, 0.6), properties=proximity)
    plant.RegisterCollisionGeometry(body, X_BG, shape, f"{name}_collision", proximity)
    visual = GeometryInstance(X_BG, shape, f"{name}_visual")
    visual.set_illustration_properties(MakePhongIllustrationProperties(np.array(rgba)))
    perception = PerceptionProperties()
    perception.AddProperty("phong", "diffuse", Rgba(*rgba))
    if diffuse_map is not None:
        perception.AddProperty("phong", "diffuse_map", str(diffuse_map))
    perception.AddProperty("label", "id", RenderLabel(int(label)))
    visual.set_perception_properties(perception)
    plant.RegisterVisualGeometry(body, visual)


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
    if parser.scene_graph() is not None:
        for body_index in plant.GetBodyIndices(panda):
            set_render_label(plant, parser.scene_graph(), plant.get_body(body_index), ROBOT_LABEL)
    return panda


def add_world(plant: MultibodyPlant, parser=None) -> World:
    """Adds the Panda and the table to ``plant`` (call before ``Finalize``)."""
    parser = parser or make_parser(plant)
    panda = add_panda(plant, parser)
    table = add_table(plant)
    return World(plant, panda, table)


def set_render_label(plant: MultibodyPlant, scene_graph, body, label: int, names=None) -> None:
    """Gives ``body``'s visual geometries (those named in ``names``, else all) render label ``label``.

    Call before ``Finalize``. Geometry names are the SDF visual names
    (Drake scopes them as ``model::name``; both spellings match).
    """
    inspector = scene_graph.model_inspector()
    for geometry_id in plant.GetVisualGeometriesForBody(body):
        props = inspector.GetPerceptionProperties(geometry_id)
        if props is None:
            continue
        if names is not None and inspector.GetName(geometry_id).split("::")[-1] not in names:
            continue
        props = PerceptionProperties(props)
        props.UpdateProperty("label", "id", RenderLabel(int(label)))
        scene_graph.RemoveRole(plant.get_source_id(), geometry_id, Role.kPerception)
        scene_graph.AssignRole(plant.get_source_id(), geometry_id, props)


def load_scene_ground_truth(scene_dir) -> dict:
    """The ground truth of a scene directory (``scene.json``, format f3rm-drake-scene v1)."""
    truth = read_json(Path(scene_dir) / SCENE_FILE, "scene ground truth (scene.json)")
    if truth.get("format") != SCENE_FORMAT or truth.get("version") != SCENE_VERSION:
        raise ValueError(f"{Path(scene_dir) / SCENE_FILE} is not a {SCENE_FORMAT} v{SCENE_VERSION} file "
                         f"(format={truth.get('format')!r}, version={truth.get('version')!r}); "
                         f"regenerate it with f3rm_drake.scenes.generate_scene")
    return truth


def add_scene(plant: MultibodyPlant, parser, scene_dir, truth: dict | None = None,
              ) -> dict[str, ModelInstanceIndex]:
    """Adds a scene directory's objects (``scene.dmd.yaml``) to ``plant``; returns name -> instance.

    Call after ``add_world`` and before ``Finalize``. ``package://f3rm_scene``
    is mapped to ``scene_dir`` (so a copied scene loads from its new place) and
    every part's visual gets its render label from ``scene.json``.
    """
    scene_dir = Path(scene_dir).resolve()
    directives_path = scene_dir / DIRECTIVES_FILE
    if not directives_path.is_file():
        raise FileNotFoundError(f"no {DIRECTIVES_FILE} in {scene_dir}; is it a scene directory from "
                                f"f3rm_drake.scenes.generate_scene?")
    truth = truth or load_scene_ground_truth(scene_dir)
    package_map = parser.package_map()
    if package_map.Contains(SCENE_PACKAGE):
        package_map.Remove(SCENE_PACKAGE)
    package_map.Add(SCENE_PACKAGE, str(scene_dir))
    infos = ProcessModelDirectives(LoadModelDirectives(str(directives_path)), plant, parser)
    instances = {info.model_name: info.model_instance for info in infos}
    scene_graph = parser.scene_graph()
    for obj in truth["objects"]:
        if obj["name"] not in instances:
            raise ValueError(f"{directives_path} has no model {obj['name']!r} listed in {SCENE_FILE}")
        body = plant.GetBodyByName(BODY_LINK, instances[obj["name"]])
        if scene_graph is not None:
            for part in obj["parts"]:
                set_render_label(plant, scene_graph, body, part["label"], names={part["name"]})
    return instances
