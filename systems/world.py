"""The simulated world: the Panda welded on a table in front of the workspace.

World frame W = ``panda_link0`` (robot base); the table top is z = 0.
Scene objects (``f3rm_drake.scenes``) are added on top by model directives
(``add_scene``), each part's visual getting its render label from ``scene.json``.
The world grasps are executed and planned in (``build_world_plant``) adds pads
on the fingertips and the bin beside the workspace.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    Box,
    CollisionFilterDeclaration,
    GeometryInstance,
    LightParameter,
    MakePhongIllustrationProperties,
    PerceptionProperties,
    ProximityProperties,
    RenderEngineVtkParams,
    RenderLabel,
    Rgba,
    Role,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import LoadModelDirectives, Parser, ProcessModelDirectives
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex

from f3rm_drake.grasping.gripper import FINGER_OPEN
from f3rm_drake.io import read_json
from f3rm_drake.scenes.generate import DIRECTIVES_FILE, SCENE_FILE, SCENE_FORMAT, SCENE_VERSION
from f3rm_drake.scenes.labels import BACKGROUND_LABEL, FIRST_OBJECT_LABEL, ROBOT_LABEL, TABLE_LABEL
from f3rm_drake.scenes.sdf import BODY_LINK, SCENE_PACKAGE
from f3rm_drake.scenes.textures import table_texture_file
from f3rm_drake.systems.config import BIN_CENTER, BIN_SIZE, BIN_WALL
from f3rm_drake.systems.drake_models import ENV_VAR, PANDA_URL, make_parser

#: Render labels (saved in scan label images): 0 background, 50 table top,
#: 60 robot (arm, hand, selfie stick, camera), 100 and up scene object parts
#: (defined in ``f3rm_drake.scenes.labels``, re-exported here).
__all__ = ["ARM_DOFS", "BACKGROUND_LABEL", "FINGER_BODIES", "FINGER_OPEN", "FIRST_OBJECT_LABEL", "HAND_BODIES",
           "Q_HOME", "ROBOT_LABEL", "TABLE_LABEL", "TABLE_LOOKS", "ObjectAdder", "World", "WorldLook", "add_bin",
           "add_finger_pads", "add_panda", "add_scene", "add_table", "add_world", "body_key", "build_world_plant",
           "exclude_hand_self_collisions", "free_bodies", "load_scene_ground_truth", "place_objects",
           "random_look", "register_labelled_geometry", "render_engine_params", "set_render_label"]
#: Table extent in W: the top face is z = 0.
TABLE_MIN = np.array([-0.35, -0.75, -0.05])
TABLE_MAX = np.array([1.05, 0.75, 0.0])
TABLE_RGBA = (0.62, 0.47, 0.33, 1.0)
#: Mean colour of the table's wood texture (cameras see the texture, Meshcat TABLE_RGBA); lighter than
#: TABLE_RGBA because the camera renders a texture darker than the same diffuse colour.
TABLE_TEXTURE_RGB = (0.93, 0.86, 0.72)
#: ``add_objects(plant, parser) -> {object name: model instance}`` adds scene objects.
ObjectAdder = Callable[[MultibodyPlant, Parser], dict[str, ModelInstanceIndex]]

#: Panda arm joints (7) then the two finger joints.
ARM_DOFS = 7
#: Ready configuration above the table (the "home" pose): trials start there, scan IK restarts around it.
Q_HOME = np.array([0.0, -0.6, 0.0, -2.3, 0.0, 1.7, np.pi / 4])
FINGER_BODIES = ("panda_leftfinger", "panda_rightfinger")
HAND_BODIES = ("panda_hand",) + FINGER_BODIES
#: Flat rubber-like pads on the fingertips (the URDF has only two spheres per
#: finger, which let a grasped object spin): (centre in finger frame, size).
PAD_CENTER_Y = 0.006
PAD_SIZE = (0.02, 0.022, 0.024)
PAD_CENTER_Z = 0.046
#: Rubber on plastic, ceramic or wood: static / dynamic friction (Drake combines it with the object's
#: 0.9 / 0.8 to 0.95 / 0.85).
PAD_FRICTION = CoulombFriction(1.0, 0.9)
#: The pads are compliant hydroelastic (hard rubber, Pa; the scene objects are rigid): a pad presses a
#: pressure patch on what it holds, whose friction also resists a turn about the closing axis (torsion);
#: a rigid pad met the rigid objects at one point each, about which a held cup swung out of the hand.
PAD_MODULUS = 1e7
PAD_DISSIPATION = 5.0


@dataclasses.dataclass(frozen=True)
class WorldLook:
    """What cameras see around the scene objects: the key light (world frame, from above), the fill
    headlight (camera frame), the table texture's mean colour and the background (None: Drake's clear
    colour). The defaults are the look of every scan; ``random_look`` draws others for teacher training."""

    key_direction: tuple[float, float, float] = (0.3, 0.2, -1.0)
    key_intensity: float = 1.6
    key_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    fill_intensity: float = 0.8
    table_rgb: tuple[float, float, float] = TABLE_TEXTURE_RGB
    background_rgb: tuple[float, float, float] | None = None


#: Table colours ``random_look`` picks from (a few, so their textures are written once each).
TABLE_LOOKS = (TABLE_TEXTURE_RGB, (0.75, 0.55, 0.38), (0.55, 0.38, 0.25), (0.95, 0.95, 0.93), (0.45, 0.45, 0.47),
               (0.25, 0.25, 0.27), (0.60, 0.70, 0.80), (0.70, 0.80, 0.65), (0.85, 0.75, 0.60), (0.80, 0.55, 0.55))


def random_look(seed: int) -> WorldLook:
    """A seeded random ``WorldLook``: key light up to 55 deg from vertical at any azimuth, tinted, an
    exposure gain 0.6-1.4 on both lights, a table colour of ``TABLE_LOOKS``, any background colour."""
    rng = np.random.default_rng([seed, 0x100C])
    tilt, azimuth = np.radians(rng.uniform(0, 55)), rng.uniform(0, 2 * np.pi)
    tint = rng.uniform(0.75, 1.0, 3)
    gain = rng.uniform(0.6, 1.4)
    return WorldLook(key_direction=(float(np.sin(tilt) * np.cos(azimuth)), float(np.sin(tilt) * np.sin(azimuth)),
                                    float(-np.cos(tilt))),
                     key_intensity=float(1.6 * gain), key_rgb=tuple(float(x) for x in tint / tint.max()),
                     fill_intensity=float(0.8 * gain * rng.uniform(0.5, 1.2)),
                     table_rgb=TABLE_LOOKS[int(rng.integers(len(TABLE_LOOKS)))],
                     background_rgb=tuple(float(x) for x in rng.uniform(0.1, 1.0, 3)))


def render_engine_params(look: WorldLook = WorldLook()) -> RenderEngineVtkParams:
    """RenderEngineVtk settings that show the scene's colours: a key light from above
    and a fill headlight (Drake's default single light renders PBR colours dark)."""
    params = RenderEngineVtkParams()
    params.lights = [
        LightParameter(type="directional", direction=list(look.key_direction), intensity=look.key_intensity,
                       color=Rgba(*look.key_rgb), frame="world"),
        LightParameter(type="directional", direction=[0.0, 0.0, 1.0], intensity=look.fill_intensity, frame="camera"),
    ]
    if look.background_rgb is not None:
        params.default_clear_color = list(look.background_rgb)
    return params


@dataclasses.dataclass
class World:
    """Handles to the parts of the world in a plant."""

    plant: MultibodyPlant
    panda: ModelInstanceIndex
    table: ModelInstanceIndex


def add_table(plant: MultibodyPlant, texture_rgb=TABLE_TEXTURE_RGB) -> ModelInstanceIndex:
    """Welds the table box to the world with visual, collision and a render label; cameras see a wood
    texture of mean colour ``texture_rgb``."""
    instance = plant.AddModelInstance("table")
    body = plant.AddRigidBody("table_top", instance)
    size = TABLE_MAX - TABLE_MIN
    X_WB = RigidTransform(0.5 * (TABLE_MIN + TABLE_MAX))
    plant.WeldFrames(plant.world_frame(), body.body_frame(), X_WB)
    proximity = ProximityProperties()
    AddCompliantHydroelasticProperties(resolution_hint=0.05, hydroelastic_modulus=1e7,
                                       properties=proximity)
    register_labelled_geometry(plant, body, RigidTransform(), Box(*size), "table", TABLE_RGBA, TABLE_LABEL,
                               proximity, diffuse_map=table_texture_file(tuple(size[:2]), texture_rgb))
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


def add_world(plant: MultibodyPlant, parser=None, look: WorldLook = WorldLook()) -> World:
    """Adds the Panda and the table (its colour ``look.table_rgb``) to ``plant`` (call before ``Finalize``)."""
    parser = parser or make_parser(plant)
    panda = add_panda(plant, parser)
    table = add_table(plant, look.table_rgb)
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


def add_finger_pads(plant: MultibodyPlant, panda: ModelInstanceIndex) -> None:
    """Adds a flat, compliant collision pad inside each fingertip (call before ``Finalize``)."""
    for name, sign in zip(FINGER_BODIES, (1.0, -1.0)):
        body = plant.GetBodyByName(name, panda)
        props = ProximityProperties()
        AddContactMaterial(dissipation=PAD_DISSIPATION, friction=PAD_FRICTION, properties=props)
        AddCompliantHydroelasticProperties(resolution_hint=0.01, hydroelastic_modulus=PAD_MODULUS,
                                           properties=props)
        X_FP = RigidTransform([0.0, sign * PAD_CENTER_Y, PAD_CENTER_Z])
        plant.RegisterCollisionGeometry(body, X_FP, Box(*PAD_SIZE), f"{name}_pad", props)


def exclude_hand_self_collisions(plant: MultibodyPlant, scene_graph, panda: ModelInstanceIndex) -> None:
    """Filters contacts among the hand and its fingers (they touch when closed on nothing)."""
    bodies = [plant.GetBodyByName(n, panda) for n in HAND_BODIES]
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeWithin(plant.CollectRegisteredGeometries(bodies)))


def add_bin(plant: MultibodyPlant) -> ModelInstanceIndex:
    """Welds an open box (floor + 4 walls) at ``BIN_CENTER`` on the table."""
    instance = plant.AddModelInstance("bin")
    body = plant.AddRigidBody("bin_link", instance)
    plant.WeldFrames(plant.world_frame(), body.body_frame(), RigidTransform(BIN_CENTER))
    (sx, sy, sz), w = BIN_SIZE, BIN_WALL
    pieces = {"floor": ((sx, sy, w), (0, 0, w / 2)),
              "wall_px": ((w, sy, sz), (sx / 2, 0, sz / 2)), "wall_nx": ((w, sy, sz), (-sx / 2, 0, sz / 2)),
              "wall_py": ((sx, w, sz), (0, sy / 2, sz / 2)), "wall_ny": ((sx, w, sz), (0, -sy / 2, sz / 2))}
    for name, (size, p) in pieces.items():
        props = ProximityProperties()
        AddContactMaterial(friction=CoulombFriction(0.6, 0.5), properties=props)
        plant.RegisterCollisionGeometry(body, RigidTransform(p), Box(*size), f"bin_{name}", props)
        plant.RegisterVisualGeometry(body, RigidTransform(p), Box(*size), f"bin_{name}_visual",
                                     np.array([0.2, 0.35, 0.7, 1.0]))
    return instance


def build_world_plant(plant: MultibodyPlant, scene_graph, add_objects: ObjectAdder | None
                      ) -> tuple[World, dict[str, ModelInstanceIndex]]:
    """Panda (with finger pads) + table + bin + scene objects in ``plant``, not finalised."""
    parser = make_parser(plant)
    world = add_world(plant, parser)
    add_finger_pads(plant, world.panda)
    add_bin(plant)
    objects = add_objects(plant, parser) if add_objects is not None else {}
    return world, objects


def free_bodies(plant: MultibodyPlant, instance: ModelInstanceIndex) -> list:
    """Bodies of ``instance`` that are no joint's child (before ``Finalize``: they will float)."""
    children = {plant.get_joint(j).child_body().index() for j in plant.GetJointIndices(instance)}
    return [plant.get_body(b) for b in plant.GetBodyIndices(instance) if b not in children]


def body_key(plant: MultibodyPlant, body) -> str:
    """``model instance::body`` name, unique within a plant."""
    return f"{plant.GetModelInstanceName(body.model_instance())}::{body.name()}"


def place_objects(plant: MultibodyPlant, objects: dict[str, ModelInstanceIndex],
                  poses: dict[str, RigidTransform] | None, weld: set[str] | None) -> None:
    """Puts each object's free bodies at ``poses[body_key]`` (default: where the scene
    put them), welded to the world if ``weld`` is None or names the object, else
    floating. Call before ``Finalize``."""
    for name, instance in objects.items():
        for body in free_bodies(plant, instance):
            X_WB = (poses or {}).get(body_key(plant, body))
            if X_WB is None:
                X_WB = plant.GetDefaultFloatingBaseBodyPose(body)
            if weld is None or name in weld:
                plant.WeldFrames(plant.world_frame(), body.body_frame(), X_WB)
            else:
                plant.SetDefaultFloatingBaseBodyPose(body, X_WB)
