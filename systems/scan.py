"""The selfie-stick scan: Diagram, IK along the helical path, and ``run_scan``.

The Diagram holds the plant (Panda + table + scene objects + selfie stick),
the stick's ``RgbdSensor``, an :class:`ImageRecorder` and, in ``dynamic``
mode, a :class:`ScanController` feeding Drake's ``InverseDynamicsController``;
``MeshcatVisualizer`` when a Meshcat is given.

- ``kinematic``: the plant's positions are set to each view's IK solution
  and the recorder captures; no dynamics (fast, for tests and quick runs).
- ``dynamic``: the arm tracks a trajectory through the IK solutions (stops
  and settles at each view) under the joint controller; the recorder
  captures at each view's capture time from the simulated state, so every
  recorded pose is where the camera actually is.

Output: a scan directory (``f3rm_drake.data.scan``) with ``ground_truth.json``
(the scene's ground truth plus ``cameras``) and a copy of the scene in ``scene/``.
"""

from __future__ import annotations

import dataclasses
import shutil
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    CollisionFilterDeclaration,
    GeometrySet,
    Meshcat,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Role,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.solvers import Solve
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem
from pydrake.systems.sensors import ImageDepth32F, ImageLabel16I, ImageRgba8U
from pydrake.trajectories import PiecewisePolynomial
from tqdm import tqdm

from f3rm_drake.data.scan import CameraIntrinsics, ScanWriter
from f3rm_drake.frames import WORKSPACE_MAX, WORKSPACE_MIN
from f3rm_drake.scan_path import (
    DEFAULT_HEIGHT,
    DEFAULT_VIEWS,
    DEFAULT_WIDTH,
    ScanPathConfig,
    d415_intrinsics,
    helical_scan_poses,
    pose_noise_transforms,
)
from f3rm_drake.scenes import SCENE_FILE
from f3rm_drake.scenes.labels import static_scene_mask
from f3rm_drake.systems.drake_models import make_parser
from f3rm_drake.systems.meshcat_view import (
    fuse_points,
    show_scan_in_meshcat,
    view_points,
    workspace_meshcat,
    write_page,
)
from f3rm_drake.systems.selfie_stick import (
    FINGER_GRIP_POSITION,
    SelfieStick,
    add_selfie_stick,
    add_stick_camera,
    finish_robot_geometry,
    labels_to_ids,
    robot_bodies,
)
from f3rm_drake.systems.world import (ARM_DOFS, Q_HOME, WorldLook, add_panda, add_scene, add_world,
                                     load_scene_ground_truth)

MODES = ("kinematic", "dynamic")
GROUND_TRUTH_FORMAT, GROUND_TRUTH_VERSION = "f3rm-drake-ground-truth", 1
#: Closest the robot (arm, stick, camera) may come to the scene, metres.
MIN_DISTANCE = 0.02
IK_RESTARTS = 12
#: Largest roll of the image about the optical axis away from upright (degrees).
MAX_ROLL_DEG = 90.0


class ScanUnreachableError(ValueError):
    """A view of the scan path has no collision-free arm configuration."""


@dataclasses.dataclass(frozen=True)
class ScanTiming:
    """Dynamic-mode timing: segment durations from joint speed, then a dwell."""

    time_step: float = 2e-3
    max_joint_speed: float = 0.8  # rad/s, peak of each cubic segment
    min_segment: float = 0.4  # s
    dwell: float = 0.3  # s at rest at each view before the capture
    kp: float = 200.0
    kd: float = 2 * np.sqrt(200.0)
    ki: float = 1.0


class ScanController(LeafSystem):
    """Desired Panda state (q, v) along a trajectory that stops at each view.

    ``set_views(q_views)`` builds a cubic trajectory with zero velocity at
    every view and a dwell there; ``capture_times`` are the ends of the dwells.
    """

    def __init__(self, num_positions: int, timing: ScanTiming = ScanTiming()) -> None:
        super().__init__()
        self._n = num_positions
        self.timing = timing
        self._traj: PiecewisePolynomial | None = None
        self._dtraj: PiecewisePolynomial | None = None
        self.capture_times: np.ndarray = np.zeros(0)
        self.DeclareVectorOutputPort("panda_state_desired", BasicVector(2 * num_positions), self._calc)

    def set_views(self, q_views: np.ndarray) -> None:
        q_views = np.asarray(q_views, dtype=float)
        if q_views.ndim != 2 or q_views.shape[1] != self._n:
            raise ValueError(f"q_views must be (N, {self._n}), got {q_views.shape}")
        t = self.timing
        times, knots, captures = [0.0], [q_views[0]], []
        for i, q in enumerate(q_views):
            if i > 0:
                step = np.max(np.abs(q - knots[-1]))
                times.append(times[-1] + max(t.min_segment, 1.5 * step / t.max_joint_speed))
                knots.append(q)
            times.append(times[-1] + t.dwell)
            knots.append(q)
            captures.append(times[-1])
        self._traj = PiecewisePolynomial.CubicHermite(
            np.array(times), np.array(knots).T, np.zeros((self._n, len(times))))
        self._dtraj = self._traj.derivative(1)
        self.capture_times = np.array(captures)

    def desired_positions(self, t: float) -> np.ndarray:
        """Panda positions the trajectory asks for at time ``t``."""
        assert self._traj is not None, "call ScanController.set_views first"
        return self._traj.value(min(t, self._traj.end_time())).ravel()

    def _calc(self, context, output) -> None:
        assert self._traj is not None, "call ScanController.set_views before simulating"
        tt = min(context.get_time(), self._traj.end_time())
        output.SetFromVector(np.concatenate([self._traj.value(tt).ravel(), self._dtraj.value(tt).ravel()]))


@dataclasses.dataclass
class Capture:
    """One recorded view: images and the camera's actual pose X_WC (OpenCV)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, inf / 0 where no return
    labels: np.ndarray  # (H, W) int32 label ids
    X_WC: np.ndarray  # (4, 4)
    time: float


class ImageRecorder(LeafSystem):
    """Records colour, depth, labels and the camera pose on each forced publish.

    Each :class:`Capture` goes to ``sink`` (``run_scan`` writes it straight to
    disk, so full-size images never pile up in memory); the default sink
    keeps it in ``captures``.
    """

    def __init__(self) -> None:
        super().__init__()
        self.DeclareAbstractInputPort("color_image", AbstractValue.Make(ImageRgba8U()))
        self.DeclareAbstractInputPort("depth_image_32f", AbstractValue.Make(ImageDepth32F()))
        self.DeclareAbstractInputPort("label_image", AbstractValue.Make(ImageLabel16I()))
        self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        self.DeclareForcedPublishEvent(self._record)
        self.captures: list[Capture] = []
        self.sink: Callable[[Capture], None] = self.captures.append

    def _record(self, context) -> None:
        rgb = self.get_input_port(0).Eval(context).data[..., :3].copy()
        depth = self.get_input_port(1).Eval(context).data[..., 0].copy()
        labels = labels_to_ids(self.get_input_port(2).Eval(context).data)
        X_WC = self.get_input_port(3).Eval(context).GetAsMatrix4()
        self.sink(Capture(rgb, depth, labels, X_WC, context.get_time()))


@dataclasses.dataclass
class ScanStation:
    """The scan Diagram and handles to its parts."""

    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph
    panda: ModelInstanceIndex
    stick: SelfieStick
    recorder: ImageRecorder
    controller: ScanController | None
    visualizer: MeshcatVisualizer | None


def make_control_plant() -> MultibodyPlant:
    """Panda + stick alone (no scene): the model the inverse-dynamics controller uses."""
    plant = MultibodyPlant(0.0)
    parser = make_parser(plant)
    panda = add_panda(plant, parser)
    add_selfie_stick(plant, panda, parser)
    plant.Finalize()
    return plant


def build_scan_station(scene_dir: str | Path | None, intrinsics: CameraIntrinsics, mode: str = "kinematic",
                       meshcat: Meshcat | None = None, timing: ScanTiming = ScanTiming(),
                       look: WorldLook = WorldLook()) -> ScanStation:
    """Builds the scan Diagram for a scene directory (None: table only), the world rendered as ``look``."""
    if mode not in MODES:
        raise ValueError(f"unknown scan mode {mode!r}; choose one of {', '.join(MODES)}")
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=timing.time_step, discrete_contact_approximation="lagged"), builder)
    parser = make_parser(plant)
    world = add_world(plant, parser, look)
    if scene_dir is not None:
        add_scene(plant, parser, Path(scene_dir))
    stick = add_selfie_stick(plant, world.panda, parser)
    plant.Finalize()
    finish_robot_geometry(plant, scene_graph, world.panda, stick)

    sensor = add_stick_camera(builder, plant, scene_graph, stick, intrinsics, look)
    recorder = builder.AddSystem(ImageRecorder())
    builder.Connect(sensor.color_image_output_port(), recorder.get_input_port(0))
    builder.Connect(sensor.depth_image_32F_output_port(), recorder.get_input_port(1))
    builder.Connect(sensor.label_image_output_port(), recorder.get_input_port(2))
    builder.Connect(sensor.body_pose_in_world_output_port(), recorder.get_input_port(3))

    controller = None
    if mode == "dynamic":
        n = plant.num_positions(world.panda)
        control_plant = make_control_plant()
        pid = builder.AddSystem(InverseDynamicsController(
            control_plant, np.full(n, timing.kp), np.full(n, timing.ki), np.full(n, timing.kd), False))
        pid.set_name("panda_controller")
        controller = builder.AddSystem(ScanController(n, timing))
        controller.set_name("scan_controller")
        builder.Connect(plant.get_state_output_port(world.panda), pid.get_input_port_estimated_state())
        builder.Connect(controller.get_output_port(), pid.get_input_port_desired_state())
        builder.Connect(pid.get_output_port_control(), plant.get_actuation_input_port(world.panda))

    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration, prefix="scene"))
    diagram = builder.Build()
    diagram.set_name("selfie_stick_scan")
    return ScanStation(diagram, plant, scene_graph, world.panda, stick, recorder, controller, visualizer)


def solve_view_configurations(station: ScanStation, context, X_WC_desired: np.ndarray,
                              look_at: np.ndarray, progress: bool = True) -> np.ndarray:
    """(N, n_panda) Panda positions putting the camera at each desired pose.

    Per view: camera position within 1 cm, gaze at ``look_at`` within 1 deg,
    image roll within ``MAX_ROLL_DEG`` of upright, joint limits, and at least
    ``MIN_DISTANCE`` between the robot and the scene. Each view is seeded
    with the previous solution (smooth motion), then restarts around
    ``Q_HOME``. Raises :class:`ScanUnreachableError` naming the view.
    ``context`` (a root context) is used as scratch and left unchanged.
    """
    plant, panda, camera = station.plant, station.panda, station.stick.camera_frame
    ik_context = context.Clone()
    _robot_only_collisions(station, ik_context)
    plant_context = plant.GetMyContextFromRoot(ik_context)
    q_all = plant.GetPositions(plant_context)
    arm = _position_indices(plant, panda)
    others = np.setdiff1d(np.arange(plant.num_positions()), arm)
    q_ready = np.concatenate([Q_HOME, np.full(len(arm) - ARM_DOFS, FINGER_GRIP_POSITION)])
    q_prev = q_ready
    rng = np.random.default_rng(0)
    solutions = []
    for i, X in enumerate(tqdm(X_WC_desired, desc="scan IK", unit="view", disable=not progress)):
        ik = InverseKinematics(plant, plant_context)
        q = ik.q()
        p = X[:3, 3]
        ik.AddPositionConstraint(camera, np.zeros(3), plant.world_frame(), p - 0.01, p + 0.01)
        ik.AddGazeTargetConstraint(camera, np.zeros(3), [0.0, 0.0, 1.0], plant.world_frame(),
                                   np.asarray(look_at, dtype=float), np.radians(1.0))
        ik.AddOrientationConstraint(plant.world_frame(), RotationMatrix(X[:3, :3]), camera,
                                    RotationMatrix(), np.radians(MAX_ROLL_DEG))
        ik.AddMinimumDistanceLowerBoundConstraint(MIN_DISTANCE, 2.5 * MIN_DISTANCE)
        prog = ik.prog()
        fingers = arm[ARM_DOFS:]
        prog.AddBoundingBoxConstraint(FINGER_GRIP_POSITION, FINGER_GRIP_POSITION, q[fingers])
        if len(others):
            prog.AddBoundingBoxConstraint(q_all[others], q_all[others], q[others])
        prog.AddQuadraticErrorCost(np.eye(len(arm)), q_prev, q[arm])
        best = None
        for k, seed in enumerate(_ik_seeds(q_prev, q_ready, p, rng)):
            guess = q_all.copy()
            guess[arm] = seed
            result = Solve(prog, guess)
            if result.is_success():
                q_sol = result.GetSolution(q)[arm]
                if best is None or np.linalg.norm(q_sol - q_prev) < np.linalg.norm(best - q_prev):
                    best = q_sol
                if k == 0 or k >= 2:  # the previous view's branch, or enough tries
                    break
        if best is None:
            raise ScanUnreachableError(
                f"scan view {i} (camera at {np.round(p, 3).tolist()} m, looking at "
                f"{np.round(look_at, 3).tolist()}) is unreachable for the Panda with the selfie stick "
                f"without coming closer than {MIN_DISTANCE} m to the scene; bring the scan path "
                "(ScanPathConfig radii/heights) closer to the robot")
        q_prev = best
        solutions.append(q_prev)
    return np.array(solutions)


def _ik_seeds(q_prev: np.ndarray, q_ready: np.ndarray, p_WC: np.ndarray, rng: np.random.Generator):
    """Initial guesses: the previous view, the ready pose turned towards the
    camera, then random perturbations of it (``IK_RESTARTS`` in all)."""
    yield q_prev
    q_turned = q_ready.copy()
    q_turned[0] = np.arctan2(p_WC[1], p_WC[0])
    yield q_turned
    for _ in range(IK_RESTARTS - 2):
        q = q_turned.copy()
        q[:ARM_DOFS] += rng.uniform(-1.0, 1.0, ARM_DOFS)
        yield q


def _position_indices(plant: MultibodyPlant, instance) -> np.ndarray:
    """Indices of ``instance``'s positions in the plant's full position vector."""
    marker = np.zeros(plant.num_positions())
    sel = np.arange(plant.num_positions(instance), dtype=float) + 1.0
    plant.SetPositionsInArray(instance, sel, marker)
    return np.array([int(np.where(marker == k)[0][0]) for k in sel])


def _robot_only_collisions(station: ScanStation, context) -> None:
    """In ``context`` only, ignores collisions among scene geometry (objects rest on the
    table), so the distance constraint is about the robot alone."""
    plant = station.plant
    robot = {g for b in robot_bodies(plant, [station.panda, station.stick.body.model_instance(),
                                             station.stick.camera_instance])
             for g in plant.GetCollisionGeometriesForBody(b)}
    sg_context = station.scene_graph.GetMyContextFromRoot(context)
    inspector = station.scene_graph.model_inspector()
    scene_ids = [g for g in inspector.GetAllGeometryIds(Role.kProximity) if g not in robot]
    station.scene_graph.collision_filter_manager(sg_context).Apply(
        CollisionFilterDeclaration().ExcludeWithin(GeometrySet(scene_ids)))


def _hold_scene_still(station: ScanStation, context) -> None:
    """Locks the scene's free bodies (they are at rest, and the arm keeps clear
    of them) and drops scene-scene contact, so simulating costs only the arm."""
    plant = station.plant
    plant_context = plant.GetMyContextFromRoot(context)
    for i in plant.GetFloatingBaseBodies():
        plant.get_body(i).Lock(plant_context)
    _robot_only_collisions(station, context)


def _warn_if_path_touches_scene(station: ScanStation, context, dt: float = 0.05) -> None:
    """Samples the controller's trajectory and warns where the robot would touch
    the scene between views (IK keeps clear only at the views). The scan still
    records where the camera really is; ``context`` is left at the start."""
    plant, controller = station.plant, station.controller
    plant_context = plant.GetMyContextFromRoot(context)
    q_start = plant.GetPositions(plant_context, station.panda)
    query = plant.get_geometry_query_input_port()
    touching = []
    for t in np.arange(0.0, controller.capture_times[-1], dt):
        plant.SetPositions(plant_context, station.panda, controller.desired_positions(t))
        if query.Eval(plant_context).ComputeSignedDistancePairwiseClosestPoints(0.0):
            touching.append(t)
    plant.SetPositions(plant_context, station.panda, q_start)
    if touching:
        views = sorted({int(np.searchsorted(controller.capture_times, t)) for t in touching})
        warnings.warn(f"the arm's path touches the scene (or itself) on the way to view(s) {views}; "
                      "the simulated arm is pushed off its path there (images stay correctly posed)")


def capture_views(station: ScanStation, context, q_views: np.ndarray, mode: str,
                  sink: Callable[[Capture], None] | None = None, progress: bool = True) -> list[Capture]:
    """Moves through ``q_views`` (kinematically, or simulated) and records each view.

    Captures go to ``sink`` in view order; without one they are returned.
    """
    plant, recorder = station.plant, station.recorder
    plant_context = plant.GetMyContextFromRoot(context)
    recorder_context = recorder.GetMyContextFromRoot(context)
    recorder.captures.clear()
    recorder.sink = sink or recorder.captures.append
    viz = station.visualizer
    if viz is not None:
        viz.StartRecording(False)
    bar = tqdm(total=len(q_views), desc=f"scan ({mode})", unit="view", disable=not progress)
    if mode == "kinematic":
        for i, q in enumerate(q_views):
            context.SetTime(0.5 * i)
            plant.SetPositions(plant_context, station.panda, q)
            recorder.ForcedPublish(recorder_context)
            if viz is not None:
                viz.ForcedPublish(viz.GetMyContextFromRoot(context))
            bar.update()
    else:
        controller = station.controller
        controller.set_views(q_views)
        _hold_scene_still(station, context)
        _warn_if_path_touches_scene(station, context)
        plant.SetPositions(plant_context, station.panda, q_views[0])
        plant.SetVelocities(plant_context, station.panda, np.zeros(len(q_views[0])))
        simulator = Simulator(station.diagram, context)
        simulator.Initialize()
        for t in controller.capture_times:
            simulator.AdvanceTo(t)
            recorder.ForcedPublish(recorder_context)
            bar.update()
    bar.close()
    if viz is not None:
        viz.StopRecording()
        viz.PublishRecording()
    return list(recorder.captures)


def run_scan(scene_dir: str | Path, out: str | Path, views: int = DEFAULT_VIEWS, width: int = DEFAULT_WIDTH,
             height: int = DEFAULT_HEIGHT, mode: str = "kinematic", pose_noise: tuple[float, float] = (0.0, 0.0),
             seed: int = 0, html: str | Path | None = None, path: ScanPathConfig = ScanPathConfig(),
             overwrite: bool = False, progress: bool = True, look: WorldLook = WorldLook()) -> Path:
    """Scans the scene in ``scene_dir`` into the scan directory ``out`` (see module doc).

    ``pose_noise = (rotation_deg, translation_m)`` perturbs the written camera
    poses (seeded by ``seed``); the true poses go to ``ground_truth.json``
    under ``cameras.true_X_WC``. ``html``: also write Meshcat's
    self-contained page (scene, frustums, fused point cloud). ``look``: lights, table and background
    (``world.random_look`` varies them for teacher training data). Nothing is left at ``out`` when
    anything fails.
    """
    scene_dir, out = Path(scene_dir), Path(out)
    if int(views) < 1:
        raise ValueError(f"a scan needs at least one view, got --views {views}")
    intrinsics = d415_intrinsics(width, height)
    if mode not in MODES:
        raise ValueError(f"unknown scan mode {mode!r}; choose one of {', '.join(MODES)}")
    rot_deg, trans_m = (float(x) for x in pose_noise)
    if rot_deg < 0 or trans_m < 0:
        raise ValueError(f"pose noise must be non-negative, got {pose_noise}")
    if not (scene_dir / SCENE_FILE).is_file():
        raise FileNotFoundError(f"{scene_dir} is not a scene directory (no {SCENE_FILE}); "
                                "make one with f3rm_drake.scenes.generate_scene")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists; choose another --out or remove it")
    ground_truth = load_scene_ground_truth(scene_dir)

    meshcat = workspace_meshcat() if html is not None else None
    station = build_scan_station(scene_dir, intrinsics, mode, meshcat, look=look)
    context = station.diagram.CreateDefaultContext()
    X_desired = helical_scan_poses(views, path)
    q_views = solve_view_configurations(station, context, X_desired, np.asarray(path.center), progress)
    X_CN = pose_noise_transforms(views, rot_deg, trans_m, seed)
    X_true, points = [], []
    with ScanWriter(out, intrinsics, overwrite=overwrite) as writer:
        def write(capture: Capture) -> None:
            writer.add_frame(capture.rgb, capture.X_WC @ X_CN[len(X_true)], depth_m=capture.depth,
                             labels=capture.labels, mask=static_scene_mask(capture.labels))
            X_true.append(capture.X_WC)
            if meshcat is not None:
                points.append(view_points(capture.rgb, capture.depth, capture.X_WC, intrinsics))

        capture_views(station, context, q_views, mode, write, progress)
        shutil.copytree(scene_dir, writer.staging_dir / "scene")
        ground_truth.update(format=GROUND_TRUTH_FORMAT, version=GROUND_TRUTH_VERSION)
        ground_truth["scene"] = {**ground_truth.get("scene", {}), "directory": "scene"}
        ground_truth["cameras"] = {
            "noise": {"rotation_deg": rot_deg, "translation_m": trans_m, "seed": int(seed)},
            "mode": mode,
            "true_X_WC": np.stack(X_true),
            "q_panda": q_views,
        }
        writer.ground_truth = ground_truth
    if meshcat is not None:
        xyz, rgb = fuse_points([p[0] for p in points], [p[1] for p in points])
        show_scan_in_meshcat(meshcat, np.stack(X_true) @ X_CN, intrinsics, xyz, rgb,
                             np.stack([WORKSPACE_MIN, WORKSPACE_MAX]))
        write_page(meshcat, html)
    return out
