"""The simulated Panda station: plant + SceneGraph + joint-level controllers.

The arm runs under Drake's ``InverseDynamicsController`` (gravity and
inertia compensated joint PD + I); the two fingers under their own force-
limited position (PD) control, like the real Franka hand. A
:class:`PlanCommander` plays a joint trajectory for the arm and a width
trajectory for the hand; new plans are handed to it between simulation
segments (``set_plan``), so one simulator can run several trials in a row.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
from pydrake.geometry import (
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    CollisionFilterDeclaration,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    ProximityProperties,
    Role,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    CoulombFriction,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import Demultiplexer, Multiplexer
from pydrake.trajectories import PiecewisePolynomial, Trajectory

from f3rm_drake.systems.config import StationConfig
from f3rm_drake.systems.drake_models import make_parser
from f3rm_drake.systems.world import World, add_panda, add_world

#: ``add_objects(plant, parser) -> {object name: model instance}`` adds scene objects.
ObjectAdder = Callable[[MultibodyPlant, Parser], dict[str, ModelInstanceIndex]]

#: Panda arm joints (7) then the two finger joints.
ARM_DOFS = 7
#: Ready configuration above the table (the "home" pose).
Q_HOME = np.array([0.0, -0.6, 0.0, -2.3, 0.0, 1.7, np.pi / 4])
#: Finger joint position (each finger, metres) when the hand is open / closed.
FINGER_OPEN = 0.04
FINGER_CLOSED = 0.0
FINGER_BODIES = ("panda_leftfinger", "panda_rightfinger")
HAND_BODIES = ("panda_hand",) + FINGER_BODIES
#: Flat rubber-like pads on the fingertips (the URDF has only two spheres per
#: finger, which let a grasped object spin): (centre in finger frame, size).
PAD_CENTER_Y = 0.006
PAD_SIZE = (0.02, 0.022, 0.024)
PAD_CENTER_Z = 0.046
PAD_FRICTION = CoulombFriction(1.0, 0.9)
#: The bin grasped objects are dropped in (language protocol), beside the workspace.
BIN_CENTER = np.array([0.35, -0.6, 0.0])
BIN_SIZE = np.array([0.24, 0.18, 0.08])
BIN_WALL = 0.01


def add_finger_pads(plant: MultibodyPlant, panda: ModelInstanceIndex) -> None:
    """Adds a flat collision pad inside each fingertip (call before ``Finalize``)."""
    for name, sign in zip(FINGER_BODIES, (1.0, -1.0)):
        body = plant.GetBodyByName(name, panda)
        props = ProximityProperties()
        AddContactMaterial(friction=PAD_FRICTION, properties=props)
        AddRigidHydroelasticProperties(resolution_hint=0.01, properties=props)
        X_FP = RigidTransform([0.0, sign * PAD_CENTER_Y, PAD_CENTER_Z])
        plant.RegisterCollisionGeometry(body, X_FP, Box(*PAD_SIZE), f"{name}_pad", props)


def exclude_hand_self_collisions(plant: MultibodyPlant, scene_graph, panda: ModelInstanceIndex,
                                 context=None) -> None:
    """Filters contacts among the hand and its fingers (they touch when closed on nothing)."""
    bodies = [plant.GetBodyByName(n, panda) for n in HAND_BODIES]
    declaration = CollisionFilterDeclaration().ExcludeWithin(
        plant.CollectRegisteredGeometries(bodies))
    if context is None:
        scene_graph.collision_filter_manager().Apply(declaration)
    else:
        scene_graph.collision_filter_manager(context).Apply(declaration)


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


class PlanCommander(LeafSystem):
    """Plays the current plan: desired arm state (the arm trajectory's first 7 rows,
    padded to 9 q + 9 v with the finger command for the controller) and the
    desired finger position. Times are absolute sim times."""

    def __init__(self, q_start: np.ndarray, finger_start: float = FINGER_OPEN) -> None:
        super().__init__()
        self._arm: Trajectory = PiecewisePolynomial(np.asarray(q_start, float).reshape(-1, 1))
        self._finger: Trajectory = PiecewisePolynomial(np.array([[finger_start]]))
        self.DeclareVectorOutputPort("desired_state", 2 * (ARM_DOFS + 2), self._calc_state)
        self.DeclareVectorOutputPort("finger_position", 1, self._calc_finger)

    def set_plan(self, arm: Trajectory | None = None, finger: Trajectory | None = None) -> None:
        """Replaces the arm and/or finger trajectory (call between simulation segments)."""
        if arm is not None:
            self._arm = arm
        if finger is not None:
            self._finger = finger

    @property
    def arm(self) -> Trajectory:
        return self._arm

    @property
    def finger(self) -> Trajectory:
        return self._finger

    @staticmethod
    def _clamped(traj: Trajectory, t: float) -> tuple[np.ndarray, np.ndarray]:
        tc = min(max(t, traj.start_time()), traj.end_time())
        q = traj.value(tc).ravel()
        inside = traj.start_time() < t < traj.end_time()
        v = traj.EvalDerivative(tc, 1).ravel() if inside else np.zeros_like(q)
        return q, v

    def _calc_state(self, context, output: BasicVector) -> None:
        q, v = self._clamped(self._arm, context.get_time())
        q, v = q[:ARM_DOFS], v[:ARM_DOFS]
        f, fv = self._clamped(self._finger, context.get_time())
        output.SetFromVector(np.concatenate([q, [f[0], f[0]], v, [fv[0], fv[0]]]))

    def _calc_finger(self, context, output: BasicVector) -> None:
        output.SetFromVector(self._clamped(self._finger, context.get_time())[0])


class FingerController(LeafSystem):
    """Force-limited PD on the two finger joints toward one desired position."""

    def __init__(self, kp: float, kd: float, force_limit: float) -> None:
        super().__init__()
        self._kp, self._kd, self._limit = kp, kd, force_limit
        self.DeclareVectorInputPort("panda_state", 2 * (ARM_DOFS + 2))
        self.DeclareVectorInputPort("finger_position", 1)
        self.DeclareVectorOutputPort("finger_force", 2, self._calc)

    def _calc(self, context, output: BasicVector) -> None:
        x = self.get_input_port(0).Eval(context)
        target = self.get_input_port(1).Eval(context)[0]
        q = x[ARM_DOFS:ARM_DOFS + 2]
        v = x[2 * ARM_DOFS + 2:]
        force = self._kp * (target - q) - self._kd * v
        output.SetFromVector(np.clip(force, -self._limit, self._limit))


def make_controller_plant() -> MultibodyPlant:
    """The Panda alone (the model the inverse-dynamics controller uses)."""
    plant = MultibodyPlant(0.0)
    add_panda(plant)
    plant.Finalize()
    return plant


@dataclasses.dataclass
class Station:
    """A built station: the diagram, its parts and a simulator on it."""

    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: object
    world: World
    objects: dict[str, ModelInstanceIndex]
    commander: PlanCommander
    simulator: Simulator
    visualizer: MeshcatVisualizer | None

    @property
    def context(self):
        return self.simulator.get_context()

    @property
    def plant_context(self):
        return self.plant.GetMyContextFromRoot(self.context)

    def time(self) -> float:
        return self.context.get_time()

    def panda_positions(self) -> np.ndarray:
        return self.plant.GetPositions(self.plant_context, self.world.panda)

    def advance_to(self, t: float) -> None:
        self.simulator.AdvanceTo(t)


def build_station(add_objects: ObjectAdder | None, config: StationConfig | None = None,
                  meshcat: Meshcat | None = None, q_start: np.ndarray = Q_HOME,
                  poses: dict[str, RigidTransform] | None = None, weld: set[str] = frozenset(),
                  ) -> Station:
    """Builds the Panda station diagram with ``add_objects``' scene and a simulator.

    Objects start at ``poses`` (by ``body_key``; default: the scene's settled
    poses); those named in ``weld`` are welded there (objects far from the
    hand, so the simulation skips their resting contacts); the arm starts at
    ``q_start`` with the hand open.
    """
    config = config or StationConfig()
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=config.time_step, contact_model=config.contact_model,
                             discrete_contact_approximation=config.discrete_contact_approximation),
        builder)
    world, objects = build_world_plant(plant, scene_graph, add_objects)
    place_objects(plant, objects, poses, set(weld))
    plant.Finalize()
    exclude_hand_self_collisions(plant, scene_graph, world.panda)
    plant.set_name("plant")

    n = ARM_DOFS + 2
    controller = builder.AddNamedSystem("arm_controller", InverseDynamicsController(
        make_controller_plant(), kp=np.full(n, config.arm_kp), ki=np.full(n, config.arm_ki),
        kd=np.full(n, config.arm_kd), has_reference_acceleration=False))
    commander = builder.AddNamedSystem("plan_commander", PlanCommander(q_start))
    fingers = builder.AddNamedSystem("finger_controller", FingerController(
        config.finger_kp, config.finger_kd, config.finger_force_limit))
    split = builder.AddSystem(Demultiplexer([ARM_DOFS, 2]))
    join = builder.AddSystem(Multiplexer([ARM_DOFS, 2]))
    state = plant.get_state_output_port(world.panda)
    builder.Connect(state, controller.get_input_port_estimated_state())
    builder.Connect(commander.get_output_port(0), controller.get_input_port_desired_state())
    builder.Connect(controller.get_output_port_control(), split.get_input_port(0))
    builder.Connect(split.get_output_port(0), join.get_input_port(0))
    builder.Connect(state, fingers.get_input_port(0))
    builder.Connect(commander.get_output_port(1), fingers.get_input_port(1))
    builder.Connect(fingers.get_output_port(0), join.get_input_port(1))
    builder.Connect(join.get_output_port(0), plant.get_actuation_input_port(world.panda))
    builder.ExportOutput(plant.get_contact_results_output_port(), "contact_results")

    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration))
    diagram = builder.Build()
    diagram.set_name("panda_station")
    simulator = Simulator(diagram)
    plant_context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    plant.SetPositions(plant_context, world.panda,
                       np.concatenate([q_start, [FINGER_OPEN, FINGER_OPEN]]))
    simulator.Initialize()
    return Station(diagram, plant, scene_graph, world, objects, commander, simulator, visualizer)
