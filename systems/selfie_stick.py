"""The selfie stick: a 0.5 m rod held in the Panda hand with a D415 at its tip.

The stick is welded to ``panda_hand`` between the fingers (the fingers are
held closed on it). The camera's optical frame C (OpenCV: x right, y down,
z forward) sits at the tip; the stick leaves the top of the camera, tilted
towards the scene (see ``X_StickCamera``), so neither the stick nor the hand
is ever in view.

Every robot geometry (arm, hand, stick, camera) renders with
``ROBOT_LABEL``: Drake's default per-body labels would collide with ours.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from pydrake.geometry import (
    AddContactMaterial,
    ClippingRange,
    CollisionFilterDeclaration,
    ColorRenderCamera,
    Cylinder,
    DepthRange,
    DepthRenderCamera,
    GeometryInstance,
    MakePhongIllustrationProperties,
    MakeRenderEngineVtk,
    PerceptionProperties,
    ProximityProperties,
    RenderCameraCore,
    RenderLabel,
    Rgba,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import FixedOffsetFrame, ModelInstanceIndex, RigidBody, SpatialInertia, UnitInertia
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from f3rm_drake.data.scan import CameraIntrinsics
from f3rm_drake.systems.drake_models import make_parser
from f3rm_drake.systems.world import ROBOT_LABEL, WorldLook, render_engine_params, set_render_label

D415_URL = "package://drake_models/realsense2_description/urdf/d415.urdf"
RENDERER = "f3rm_vtk"
STICK_LENGTH = 0.5  # from the grip point to the camera mount, metres
STICK_RADIUS = 0.012
STICK_MASS = 0.15
STICK_RGBA = (0.15, 0.15, 0.17, 1.0)
#: Grip point on the ``panda_hand`` z axis (between the finger pads).
GRIP_Z = 0.095
#: Each finger's joint position when closed on the stick.
FINGER_GRIP_POSITION = STICK_RADIUS
#: Depth range of the sensor (metres); the D415 sees about 0.3 m to 10 m.
DEPTH_RANGE = (0.1, 4.0)
#: Tilt of the stick from the camera's "up" towards its viewing direction.
MOUNT_TILT_DEG = 30.0

# D415 URDF: ``camera_link`` (x forward, y left, z up) sits at (0, 0.02, 0.0115)
# from ``base_link``; its body is 0.02 deep x 0.099 wide x 0.023 tall.
_X_BASE_LINK = RigidTransform([0.0, 0.02, 0.0115])
_LINK_HALF_HEIGHT = 0.0115
_LINK_HALF_DEPTH = 0.010


@dataclasses.dataclass
class SelfieStick:
    """Handles to the stick in a plant; ``camera_frame`` is the optical frame C."""

    body: RigidBody
    camera_instance: ModelInstanceIndex
    camera_frame: FixedOffsetFrame
    X_SC: RigidTransform  # optical frame C in the stick body frame S


def X_StickCamera() -> RigidTransform:
    """Pose of the optical frame C in the stick frame S (z_S along the stick).

    In C the stick runs along (0, cos b, -sin b), b = ``MOUNT_TILT_DEG``: the
    hand is "up" in the image and b towards the scene, 90 - b degrees off the
    optical axis, well outside the field of view; tilting it towards the
    scene lets the arm reach the far side of the workspace.
    """
    b = np.radians(MOUNT_TILT_DEG)
    z_S = np.array([0.0, np.cos(b), -np.sin(b)])
    x_S = np.array([1.0, 0.0, 0.0])
    R_CS = np.stack([x_S, np.cross(z_S, x_S), z_S], axis=1)
    R_SC = RotationMatrix(R_CS.T)
    p_SC = [0.0, 0.0, STICK_LENGTH] + R_SC.multiply([0.0, _LINK_HALF_HEIGHT, _LINK_HALF_DEPTH])
    return RigidTransform(R_SC, p_SC)


def _X_SLink() -> RigidTransform:
    """Pose of the D415 ``camera_link`` in S (x_link = z_C, y_link = -x_C, z_link = -y_C)."""
    X_SC = X_StickCamera()
    # camera_link's origin is the body centre: half a depth behind the lens.
    R_CLink = RotationMatrix(np.array([[0.0, -1.0, 0.0],
                                       [0.0, 0.0, -1.0],
                                       [1.0, 0.0, 0.0]]))
    return X_SC @ RigidTransform([0.0, 0.0, -_LINK_HALF_DEPTH]) @ RigidTransform(R_CLink)


def add_selfie_stick(plant: MultibodyPlant, panda: ModelInstanceIndex, parser=None) -> SelfieStick:
    """Welds the stick and the D415 model to ``panda_hand`` (call before ``Finalize``)."""
    parser = parser or make_parser(plant)
    instance = plant.AddModelInstance("selfie_stick")
    inertia = SpatialInertia(STICK_MASS, [0, 0, STICK_LENGTH / 2],
                             UnitInertia.SolidCylinder(STICK_RADIUS, STICK_LENGTH, [0, 0, 1])
                             .ShiftFromCenterOfMass([0, 0, -STICK_LENGTH / 2]))
    body = plant.AddRigidBody("stick", instance, inertia)
    hand = plant.GetFrameByName("panda_hand", panda)
    plant.WeldFrames(hand, body.body_frame(), RigidTransform([0.0, 0.0, GRIP_Z]))
    # The rod runs from just below the finger pads to the camera.
    rod_bottom = -0.03
    X_SRod = RigidTransform([0.0, 0.0, 0.5 * (rod_bottom + STICK_LENGTH)])
    rod = Cylinder(STICK_RADIUS, STICK_LENGTH - rod_bottom)
    if plant.geometry_source_is_registered():  # not so in a control-only plant
        proximity = ProximityProperties()
        AddContactMaterial(friction=CoulombFriction(0.8, 0.6), properties=proximity)
        plant.RegisterCollisionGeometry(body, X_SRod, rod, "stick_collision", proximity)
        visual = GeometryInstance(X_SRod, rod, "stick_visual")
        visual.set_illustration_properties(MakePhongIllustrationProperties(np.array(STICK_RGBA)))
        perception = PerceptionProperties()
        perception.AddProperty("phong", "diffuse", Rgba(*STICK_RGBA))
        perception.AddProperty("label", "id", RenderLabel(ROBOT_LABEL))
        visual.set_perception_properties(perception)
        plant.RegisterVisualGeometry(body, visual)

    (camera_instance,) = parser.AddModels(url=D415_URL)
    plant.RenameModelInstance(camera_instance, "selfie_camera")
    base = plant.GetFrameByName("base_link", camera_instance)
    plant.WeldFrames(body.body_frame(), base, _X_SLink() @ _X_BASE_LINK.inverse())
    X_SC = X_StickCamera()
    camera_frame = plant.AddFrame(FixedOffsetFrame("selfie_camera_optical", body.body_frame(), X_SC))
    return SelfieStick(body, camera_instance, camera_frame, X_SC)


def robot_bodies(plant: MultibodyPlant, instances: list[ModelInstanceIndex]) -> list[RigidBody]:
    """All bodies of ``instances`` (arm, hand, stick, camera)."""
    return [plant.get_body(i) for m in instances for i in plant.GetBodyIndices(m)]


def finish_robot_geometry(plant: MultibodyPlant, scene_graph: SceneGraph, panda: ModelInstanceIndex,
                          stick: SelfieStick) -> None:
    """After ``Finalize``: robot render labels, and no collisions inside the hand.

    Relabels every perception geometry of the Panda, the stick and the camera
    with ``ROBOT_LABEL``, and filters collisions among the hand, fingers,
    stick and camera (the fingers hold the stick).
    """
    instances = [panda, stick.body.model_instance(), stick.camera_instance]
    for body in robot_bodies(plant, instances):
        set_render_label(plant, scene_graph, body, ROBOT_LABEL)
    gripper = [plant.GetBodyByName(n, panda) for n in
               ("panda_link7", "panda_link8", "panda_hand", "panda_leftfinger", "panda_rightfinger")]
    gripper += robot_bodies(plant, instances[1:])
    gripper_set = plant.CollectRegisteredGeometries(gripper)
    scene_graph.collision_filter_manager().Apply(
        CollisionFilterDeclaration().ExcludeWithin(gripper_set))


class _QuietGltfExtensions(logging.Filter):
    """Drops VTK's notice that the Panda's glTF textures use an unsupported extension."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "KHR_texture_basisu" not in record.getMessage()


def add_renderer(scene_graph: SceneGraph, look: WorldLook = WorldLook()) -> None:
    """Adds the headless VTK renderer the scan camera uses (once), lit as ``look`` says."""
    drake_log = logging.getLogger("drake")
    if not any(isinstance(f, _QuietGltfExtensions) for f in drake_log.filters):
        drake_log.addFilter(_QuietGltfExtensions())
    if not scene_graph.HasRenderer(RENDERER):
        scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(render_engine_params(look)))


def render_cameras(intrinsics: CameraIntrinsics) -> tuple[ColorRenderCamera, DepthRenderCamera]:
    """Drake colour + depth cameras for ``intrinsics``.

    The principal point passes through unchanged: RenderEngineVtk renders
    with pixel centres at integer + 0.5, as ours (and nerfstudio's) are
    (tests/test_scan.py checks it: the table back-projects onto z = 0).
    """
    info = CameraInfo(intrinsics.width, intrinsics.height, intrinsics.fx, intrinsics.fy,
                      intrinsics.cx, intrinsics.cy)
    near, far = DEPTH_RANGE
    core = RenderCameraCore(RENDERER, info, ClippingRange(0.5 * near, 2.0 * far), RigidTransform())
    return ColorRenderCamera(core, False), DepthRenderCamera(core, DepthRange(near, far))


def add_stick_camera(builder, plant: MultibodyPlant, scene_graph: SceneGraph, stick: SelfieStick,
                     intrinsics: CameraIntrinsics, look: WorldLook = WorldLook()) -> RgbdSensor:
    """An RgbdSensor whose optical frame is C on the stick tip (after ``Finalize``), its renderer lit as
    ``look`` says."""
    add_renderer(scene_graph, look)
    color, depth = render_cameras(intrinsics)
    sensor = builder.AddSystem(RgbdSensor(plant.GetBodyFrameIdOrThrow(stick.body.index()),
                                          stick.X_SC, color, depth))
    sensor.set_name("selfie_camera")
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    return sensor


#: Drake's reserved label values (empty, don't care, do not render, unspecified).
_RESERVED_LABELS = [int(RenderLabel.kEmpty), int(RenderLabel.kDontCare),
                    int(RenderLabel.kDoNotRender), int(RenderLabel.kUnspecified)]


def labels_to_ids(label_image: np.ndarray) -> np.ndarray:
    """(H, W) label ids from a Drake label image; reserved values become 0 (background)."""
    labels = np.asarray(label_image).reshape(label_image.shape[0], label_image.shape[1]).astype(np.int32)
    labels[np.isin(labels, _RESERVED_LABELS) | (labels < 0)] = 0
    return labels
