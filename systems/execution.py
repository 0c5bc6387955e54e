"""Executes ranked grasp / place poses on the simulated Panda and judges them
from the physics (paper Sec. 4, App. E "Grasp Execution").

For each ranked X_WG in order: pre-grasp (``pregrasp_distance`` back along the
approach), grasp and lift configurations by IK with collision constraints, a
collision-free path (RRT-Connect), Toppra timing; the first pose with a full
plan is executed: approach, close, lift, hold. Success is read from the
simulation afterwards: the target rose and is still between the fingers, and
for part tasks the fingers touch the intended part. Place trials (cup on
rack) carry the held cup to the place pose, release it, and check that it
rests on the rack.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Sequence

import numpy as np
from pydrake.geometry import Meshcat, MeshcatParams, QueryObject
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.trajectories import PiecewisePolynomial

from f3rm_drake.frames import HAND_TO_GRIPPER_OFFSET
from f3rm_drake.io import atomic_write_bytes, read_json
from f3rm_drake.scenes.shapes import gripper_pose
from f3rm_drake.systems.controllers import (
    ARM_DOFS,
    Q_HOME,
    BIN_CENTER,
    BIN_SIZE,
    FINGER_BODIES,
    FINGER_OPEN,
    ObjectAdder,
    Station,
    body_key,
    build_station,
)
from f3rm_drake.systems.config import ExecutionConfig
from f3rm_drake.systems.planning import (
    ScenePlanner,
    gripper_offset,
    lifted,
)

#: Reasons a trial fails, in the order the pipeline can hit them.
FAILURE_REASONS = ("no candidate", "no plan", "missed", "slipped", "wrong part", "wrong object")
#: Part tasks: the part of the target the fingers must touch.
TASK_PARTS = {"mug_lip": "lip", "mug_handle": "handle", "caterpillar_ear": "ear",
              "screwdriver_handle": "handle"}
#: Parts that must not be touched: a lip grasp that holds the handle is the wrong part.
TASK_EXCLUDED_PARTS = {"mug_lip": ("handle",)}
PLACE_TASKS = ("cup_on_rack",)
#: Heights (m) over the drop pose tried in turn when dropping an object into the bin.
DROP_RAISES = (0.0, 0.05, 0.10)
#: Where over the bin the held objects' centre of mass is let go, in turn at each height: the bin's centre,
#: then the middles of its four quarters (what the bin already holds may pile up at the centre); (x, y)
#: offsets from BIN_CENTER (m).
DROP_OFFSETS = np.array([[0.0, 0.0], [1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]]) * 0.25 * BIN_SIZE[:2]
#: Finger command when closing: a little past closed, so the hand squeezes.
FINGER_SQUEEZE = -0.01


@dataclasses.dataclass
class TrialOutcome:
    """Result of one executed trial (JSON-able through ``to_json``)."""

    success: bool
    reason: str
    task: str
    target: str | None
    #: Index in the ranked list of the executed pose (None when none was feasible).
    executed_index: int | None = None
    X_WG: list | None = None
    #: Why each earlier candidate was skipped.
    skipped: list[dict] = dataclasses.field(default_factory=list)
    #: Height change of every object (m) at the end of the trial.
    rise: dict[str, float] = dataclasses.field(default_factory=dict)
    held_objects: list[str] = dataclasses.field(default_factory=list)
    touched_parts: list[str] = dataclasses.field(default_factory=list)
    timings: dict[str, float] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class TrialScene:
    """What a trial needs to know about a scene: how to add its objects and its ground truth."""

    add_objects: ObjectAdder
    ground_truth: dict

    @classmethod
    def from_directory(cls, path: str | Path) -> "TrialScene":
        """A scan directory (``ground_truth.json`` + ``scene/``) or a scene directory (``scene.json``)."""
        from f3rm_drake.systems.world import add_scene  # owner A

        path = Path(path)
        if (path / "ground_truth.json").is_file():
            ground_truth = read_json(path / "ground_truth.json", "scan ground truth")
            scene_dir = path / ground_truth.get("scene", {}).get("directory", "scene")
        elif (path / "scene.json").is_file():
            ground_truth, scene_dir = read_json(path / "scene.json", "scene description"), path
        else:
            raise FileNotFoundError(
                f"{path} is neither a scan (no ground_truth.json) nor a scene directory (no scene.json)")
        return cls(lambda plant, parser: add_scene(plant, parser, scene_dir), ground_truth)

    def task_poses(self, task: str) -> list:
        """The ground-truth X_WG (4x4 lists) of ``task`` in this scene: the target's
        poses for a grasp task, the rack's place poses for ``cup_on_rack``."""
        if task in PLACE_TASKS:
            holder = next((o for o in self.ground_truth["objects"] if task in o.get("task_poses", {})), None)
        else:
            holder = self.object(self.target(task)) if self.target(task) else None
        if holder is None or task not in holder.get("task_poses", {}):
            raise ValueError(f"the scene has no ground-truth {task!r} poses")
        return holder["task_poses"][task]

    def object(self, name: str) -> dict:
        for obj in self.ground_truth["objects"]:
            if obj["name"] == name:
                return obj
        raise ValueError(f"no object named {name!r} in the scene (have "
                         f"{[o['name'] for o in self.ground_truth['objects']]})")

    def target(self, task: str | None = None) -> str | None:
        """The scene's target object for ``task``: the first with role "target" and
        ground-truth poses for the task (else the first target), if any."""
        targets = [o for o in self.ground_truth["objects"] if o.get("role") == "target"]
        with_task = [o for o in targets if task in o.get("task_poses", {})]
        return (with_task or targets or [{"name": None}])[0]["name"]


@dataclasses.dataclass
class Contact:
    """One contact between a finger and a scene body."""

    finger: str
    object: str
    geometry: str
    p_W: np.ndarray


class Trial:
    """Runs grasp / place / bin-drop trials in a row on one scene.

    Each grasp or place starts a fresh station in the current state (object
    poses and arm configuration carried over from the last one), with the
    objects near the executed pose free and the rest welded where they lie.
    """

    def __init__(self, scene: TrialScene, config: ExecutionConfig | None = None,
                 meshcat: Meshcat | None = None) -> None:
        self.scene = scene
        self.config = config or ExecutionConfig()
        self.meshcat = meshcat
        #: Object body poses by ``body_key`` (empty: the scene's settled poses).
        self.poses: dict[str, RigidTransform] = {}
        self.q_arm = Q_HOME.copy()
        self.station: Station | None = None
        #: Self-contained Meshcat HTML of each finished station (with a meshcat).
        self.recordings: list[str] = []

    def start_station(self, planner: ScenePlanner, points_W: Sequence[np.ndarray]) -> None:
        """Builds the station for the next motion: objects within ``free_radius`` of
        ``points_W`` are free, the rest welded; records to Meshcat when given."""
        self.finish_station()
        free = set()
        for p in points_W:
            free.update(self.objects_near(planner, p, self.config.free_radius))
        weld = set(planner.objects) - free
        if self.meshcat is not None:
            self.meshcat.Delete()
        self.station = build_station(self.scene.add_objects, self.config.station, self.meshcat,
                                     q_start=self.q_arm, poses=self.poses, weld=weld)
        plant = self.station.plant
        self._object_of_body = {b: name for name, inst in self.station.objects.items()
                                for b in plant.GetBodyIndices(inst)}
        self._finger_bodies = {plant.GetBodyByName(n, self.station.world.panda).index(): n
                               for n in FINGER_BODIES}
        if self.station.visualizer is not None:
            self.station.visualizer.StartRecording()
        self.station.advance_to(self.config.settle_time)

    def finish_station(self) -> None:
        """Keeps the state the station ended in and its recording."""
        if self.station is None:
            return
        self.poses = self._body_poses()
        self.q_arm = self.station.panda_positions()[:ARM_DOFS]
        if self.station.visualizer is not None:
            self.station.visualizer.StopRecording()
            self.station.visualizer.PublishRecording()
            self.recordings.append(self.meshcat.StaticHtml())
        self.station = None

    # -- state of the simulation ----------------------------------------------
    def object_poses(self) -> dict[str, RigidTransform]:
        """Current pose of every object's first body, keyed by object name."""
        plant, ctx = self.station.plant, self.station.plant_context
        return {name: plant.EvalBodyPoseInWorld(ctx, plant.get_body(plant.GetBodyIndices(inst)[0]))
                for name, inst in self.station.objects.items()}

    def _body_poses(self) -> dict[str, RigidTransform]:
        plant, ctx = self.station.plant, self.station.plant_context
        return {body_key(plant, plant.get_body(b)): plant.EvalBodyPoseInWorld(ctx, plant.get_body(b))
                for inst in self.station.objects.values() for b in plant.GetBodyIndices(inst)}

    def finger_contacts(self) -> list[Contact]:
        """Contacts between the fingers and scene objects right now."""
        station = self.station
        results = station.diagram.GetOutputPort("contact_results").Eval(station.context)
        inspector = station.scene_graph.model_inspector()
        plant = station.plant
        pairs = []
        for i in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(i)
            pp = info.point_pair()
            pairs.append((pp.id_A, pp.id_B, info.contact_point()))
        for i in range(results.num_hydroelastic_contacts()):
            surface = results.hydroelastic_contact_info(i).contact_surface()
            pairs.append((surface.id_M(), surface.id_N(), surface.centroid()))
        out = []
        for a, b, p in pairs:
            for f_id, o_id in ((a, b), (b, a)):
                f_body = plant.GetBodyFromFrameId(inspector.GetFrameId(f_id)).index()
                o_body = plant.GetBodyFromFrameId(inspector.GetFrameId(o_id)).index()
                if f_body in self._finger_bodies and o_body in self._object_of_body:
                    out.append(Contact(self._finger_bodies[f_body], self._object_of_body[o_body],
                                       inspector.GetName(o_id), np.asarray(p)))
        return out

    def contacts_between(self, name_a: str, exclude_fingers: bool = True) -> set[str]:
        """Names of what object ``name_a`` touches ("table", other objects, "robot")."""
        station = self.station
        results = station.diagram.GetOutputPort("contact_results").Eval(station.context)
        inspector = station.scene_graph.model_inspector()
        plant = station.plant
        ids = [(results.point_pair_contact_info(i).point_pair().id_A,
                results.point_pair_contact_info(i).point_pair().id_B)
               for i in range(results.num_point_pair_contacts())]
        ids += [(results.hydroelastic_contact_info(i).contact_surface().id_M(),
                 results.hydroelastic_contact_info(i).contact_surface().id_N())
                for i in range(results.num_hydroelastic_contacts())]
        touched = set()
        for a, b in ids:
            bodies = [plant.GetBodyFromFrameId(inspector.GetFrameId(g)) for g in (a, b)]
            names = [self._object_of_body.get(body.index()) or
                     ("robot" if body.model_instance() == station.world.panda else
                      plant.GetModelInstanceName(body.model_instance())) for body in bodies]
            if name_a in names:
                other = names[1] if names[0] == name_a else names[0]
                if not (exclude_fingers and other == "robot"):
                    touched.add(other)
        return touched

    # -- planning ---------------------------------------------------------------
    def planner(self, held: Sequence[str] = ()) -> ScenePlanner:
        """A planner on the scene as it is now: objects welded where they lie, the ``held`` ones
        (carried in the hand) welded to the hand where they are in it."""
        poses = self._body_poses() if self.station is not None else self.poses
        in_hand = {}
        if held:
            plant, X_HW = self.station.plant, self.current_hand_pose().inverse()
            for name in held:
                for b in plant.GetBodyIndices(self.station.objects[name]):
                    key = body_key(plant, plant.get_body(b))
                    in_hand[key] = X_HW @ poses[key]
        return ScenePlanner(self.scene.add_objects, poses, self.config.planning, in_hand)

    def objects_near(self, planner: ScenePlanner, p_W: np.ndarray, radius: float) -> list[str]:
        """Objects with collision geometry within ``radius`` of ``p_W``."""
        sg = planner.diagram.scene_graph()
        sg_context = sg.GetMyContextFromRoot(planner._context)
        query: QueryObject = sg.get_query_output_port().Eval(sg_context)
        inspector = query.inspector()
        near = set()
        for d in query.ComputeSignedDistanceToPoint(np.asarray(p_W, float), radius):
            body = planner.plant.GetBodyFromFrameId(inspector.GetFrameId(d.id_G))
            for name, instance in planner.objects.items():
                if body.model_instance() == instance:
                    near.add(name)
        return sorted(near)

    def plan_grasp(self, planner: ScenePlanner, X_WG: RigidTransform, q_start: np.ndarray
                   ) -> tuple[dict | None, str]:
        """Grasp, lift and pre-grasp configurations and the path there; (None, why) if
        infeasible. The grasp (the most constrained) is solved first; the lift and the
        pre-grasp are solved near it, so approach and lift are short joint moves."""
        cfg = self.config.planning
        contact = self.objects_near(planner, X_WG.translation(), self.config.grasp_contact_radius)
        with planner.allowing_contact(contact):
            q_grasp = planner.solve_ik(X_WG, q_start)
            if q_grasp is None:
                return None, "no IK for the grasp"
            q_lift = planner.solve_ik(lifted(X_WG, cfg.lift_height), q_grasp, cfg.ik_max_step)
            if q_lift is None:
                return None, "no IK for the lift"
        for distance in (cfg.pregrasp_distance, *cfg.pregrasp_fallbacks):
            q_pre = planner.solve_ik(gripper_offset(X_WG, -distance), q_grasp, cfg.ik_max_step)
            if q_pre is not None:
                break
        else:
            return None, "no IK for the pre-grasp"
        with planner.allowing_contact(contact):
            if not planner.is_edge_free(q_pre, q_grasp):
                return None, "approach in collision"
            approach = planner.time_path([q_pre, q_grasp], cfg.approach_speed)
            lift = planner.time_path([q_grasp, q_lift], cfg.approach_speed)
        path = planner.plan_path(q_start, q_pre)
        if path is None:
            return None, "no collision-free path to the pre-grasp"
        return {"to_pregrasp": planner.time_path(path, cfg.speed), "approach": approach,
                "lift": lift, "contact": contact, "q_lift": q_lift}, "ok"

    # -- execution ----------------------------------------------------------------
    def _play(self, segments: Sequence[PiecewisePolynomial], finger_events: Sequence[tuple[float, float]]
              ) -> float:
        """Plays arm segments back to back from now (each shifted in time), with the
        finger command ramping between ``(duration after start, position)`` events;
        returns the end time of the arm motion."""
        t = self.station.time()
        arm = None
        for seg in segments:
            seg = seg.Clone()
            seg.shiftRight(t - seg.start_time())
            if arm is None:
                arm = seg
            else:
                arm.ConcatenateInTime(seg)
            t = seg.end_time()
        f_now = float(self.station.commander.finger.value(self.station.time())[0, 0])
        times = [self.station.time()] + [self.station.time() + dt for dt, _ in finger_events]
        values = [f_now] + [v for _, v in finger_events]
        finger = PiecewisePolynomial.FirstOrderHold(times, np.array([values])) if len(times) > 1 else None
        self.station.commander.set_plan(arm, finger)
        return t

    def _rise(self, start: dict[str, RigidTransform]) -> dict[str, float]:
        now = self.object_poses()
        return {n: float(now[n].translation()[2] - start[n].translation()[2]) for n in start}

    def grasp(self, grasps: Sequence, task: str, target: str | None,
              free_points: Sequence[np.ndarray] = ()) -> TrialOutcome:
        """Plans and executes the first feasible of the ranked ``grasps`` (4x4 X_WG
        each) and judges it for ``task`` on object ``target``; the hand keeps
        holding whatever it lifted (the station stays live for ``carry``).
        Objects near ``free_points`` are simulated free as well."""
        cfg = self.config
        outcome = TrialOutcome(False, "no candidate", task, target)
        if len(grasps) == 0:
            return outcome
        t0 = time.perf_counter()
        self.finish_station()
        planner = self.planner()
        q_now = self.q_arm
        plan = None
        for i, X in enumerate(list(grasps)[:cfg.max_candidates]):
            plan, why = self.plan_grasp(planner, RigidTransform(np.asarray(X, float)), q_now)
            if plan is not None:
                outcome.executed_index, outcome.X_WG = i, np.asarray(X, float).tolist()
                break
            outcome.skipped.append({"index": i, "reason": why})
        outcome.timings["planning"] = time.perf_counter() - t0
        if plan is None:
            outcome.reason = "no plan"
            return outcome
        t0 = time.perf_counter()
        X_WG = RigidTransform(np.asarray(outcome.X_WG))
        self.start_station(planner, [X_WG.translation(), *free_points])
        start = self.object_poses()
        to_pre, approach = plan["to_pregrasp"], plan["approach"]
        close_start = (to_pre.end_time() - to_pre.start_time()) + (approach.end_time() - approach.start_time())
        self._play([to_pre, approach], [(close_start, FINGER_OPEN),
                                        (close_start + cfg.close_time, FINGER_SQUEEZE)])
        self.station.advance_to(self.station.time() + close_start + cfg.close_time + cfg.settle_time)
        lift = plan["lift"]
        t_lifted = self._play([lift], [])
        self.station.advance_to(t_lifted)
        rise_lifted = self._rise(start)
        self.station.advance_to(t_lifted + cfg.hold_time)
        outcome.timings["execution"] = time.perf_counter() - t0
        self._judge_grasp(outcome, start, rise_lifted)
        return outcome

    def _judge_grasp(self, outcome: TrialOutcome, start: dict, rise_lifted: dict) -> None:
        cfg = self.config
        need = cfg.lift_fraction * cfg.planning.lift_height
        outcome.rise = self._rise(start)
        contacts = self.finger_contacts()
        touching = {c.object for c in contacts}
        outcome.held_objects = sorted(n for n in touching if outcome.rise[n] >= need)
        target = outcome.target
        if target is None:
            outcome.reason = "wrong object" if outcome.held_objects else "missed"
            return
        parts = self.touched_parts(target, [c for c in contacts if c.object == target])
        outcome.touched_parts = sorted(parts)
        if target in outcome.held_objects:
            part = TASK_PARTS.get(outcome.task)
            excluded = set(TASK_EXCLUDED_PARTS.get(outcome.task, ())) & parts
            if (part is None or part in parts) and not excluded:
                outcome.success, outcome.reason = True, "success"
            else:
                outcome.reason = "wrong part"
        elif outcome.held_objects:
            outcome.reason = "wrong object"
        elif rise_lifted.get(target, 0.0) >= need:
            outcome.reason = "slipped"
        else:
            outcome.reason = "missed"

    def touched_parts(self, name: str, contacts: Sequence[Contact]) -> set[str]:
        """Parts of object ``name`` the contacts lie on: the part named in the collision
        piece's name (``<part>_collision_<i>``); objects without a "lip" part get
        "lip" for non-handle contacts within ``lip_depth`` below their rim frame."""
        obj = self.scene.object(name)
        part_names = sorted((p["name"] for p in obj.get("parts", [])), key=len, reverse=True)
        rim = None if "lip" in part_names else self._frame_now(name, "rim_center")
        parts = set()
        for c in contacts:
            geometry = c.geometry.split("::")[-1].lower()
            part = next((p for p in part_names if p.lower() in geometry), None)
            if part is not None:
                parts.add(part)
            if rim is not None and part != "handle":
                depth = (rim.inverse() @ c.p_W)[2]  # along the rim frame's axis (mug axis)
                if -self.config.lip_depth <= depth <= 0.01:
                    parts.add("lip")
            for p in part_names:  # "ear_left" etc. count as "ear"
                if p in parts and "_" in p:
                    parts.add(p.split("_")[0])
        return parts

    def _frame_now(self, name: str, frame: str) -> RigidTransform | None:
        """A ground-truth frame of object ``name`` moved with the object since the scene was made."""
        obj = self.scene.object(name)
        if frame not in obj.get("frames", {}):
            return None
        X_WO0 = RigidTransform(np.asarray(obj["X_WO"], float))
        X_WF0 = RigidTransform(np.asarray(obj["frames"][frame], float))
        return self.object_poses()[name] @ X_WO0.inverse() @ X_WF0

    def carry(self, X_WG: RigidTransform, held: Sequence[str], release: bool = True,
              above: float | None = None, q_hint: np.ndarray | None = None) -> str:
        """Moves the held objects to ``X_WG`` (lowered from a pre-pose ``above`` it,
        default ``pregrasp_distance``), opens the hand, waits ``settle_time`` and
        retreats ``retreat_distance`` back along the approach (so the open fingers
        slide off the released object instead of dragging it); "ok" or why not.
        ``q_hint``: a configuration at ``X_WG`` found before (seeds the IK)."""
        cfg = self.config.planning
        above = cfg.pregrasp_distance if above is None else above
        planner = self.planner(held)  # the held objects move with the hand and keep the clearance too
        q_now = self.station.panda_positions()[:ARM_DOFS]
        with planner.allowing_contact(self.objects_near(planner, X_WG.translation(),
                                                        self.config.grasp_contact_radius)):
            q_place = planner.solve_ik(X_WG, q_now if q_hint is None else q_hint)
            if q_place is None:
                return "no IK for the place"
            q_pre = self._pre_place(planner, X_WG, q_place, above)
            if q_pre is None:
                return "no IK for the pre-place"
            down = planner.time_path([q_pre, q_place], cfg.approach_speed)
            if release:
                back = planner.time_path([q_place, self._retreat(planner, X_WG, q_place, q_pre)],
                                         cfg.approach_speed)
        path = planner.plan_path(q_now, q_pre)
        if path is None:
            return "no collision-free path to the pre-place"
        to_pre = planner.time_path(path, cfg.carry_speed)
        t_open = (to_pre.end_time() - to_pre.start_time()) + (down.end_time() - down.start_time())
        arm = [to_pre, down]
        if release:
            arm += [self._hold_segment(q_place, self.config.close_time + self.config.settle_time), back]
        self._play(arm, [(t_open, FINGER_SQUEEZE), (t_open + self.config.close_time, FINGER_OPEN)]
                   if release else [])
        end = self.station.commander.arm.end_time()
        self.station.advance_to(end)
        return "ok"

    @staticmethod
    def _hold_segment(q_arm: np.ndarray, duration: float) -> PiecewisePolynomial:
        q = ScenePlanner.full(q_arm).reshape(-1, 1)
        return PiecewisePolynomial.ZeroOrderHold([0.0, duration], np.hstack([q, q]))

    def place(self, place_poses: Sequence, grasp_poses: Sequence, task: str, cup: str, rack: str | None
              ) -> TrialOutcome:
        """Grasps ``cup`` (given, not evaluated), carries it to the first feasible of
        the ranked ``place_poses`` and releases it; success when the cup rests on
        the rack (touching it, not the table, not the hand) ``release_time`` after
        the hand let go and backed off.

        The place poses hold the cup as ``grasp_poses[0]`` does. The cup is round,
        so any of ``grasp_poses`` and each of them turned about the cup's axis
        (``cup_grasp_yaws``) holds it the same way up to a turn; the first of these
        grasps with a plan and with IK for one of the place poses (moved by the
        grasp's offset from the first, so the cup goes to the same place) is executed."""
        cfg = self.config
        places = [RigidTransform(np.asarray(X, float)) for X in list(place_poses)[:cfg.max_candidates]]
        outcome = TrialOutcome(False, "no candidate", task, cup)
        if not places:
            return outcome
        X_WG0 = RigidTransform(np.asarray(grasp_poses, float).reshape(-1, 4, 4)[0])
        self.finish_station()
        planner = self.planner()
        for X_WG in self.cup_grasps(grasp_poses, cup):
            X_G0G = X_WG0.inverse() @ X_WG
            moved = [X @ X_G0G for X in places]
            if self._reachable(planner, X_WG) is None:
                outcome.skipped.append({"index": None, "reason": "no IK for the cup grasp"})
                continue
            hints = []  # quick IK of the places in order, up to the first reachable one
            for X in moved:
                if not hints or hints[-1] is None:
                    hints.append(self._reachable(planner, X, cfg.planning.pregrasp_distance))
            if hints[-1] is None:
                outcome.skipped.append({"index": None, "reason": "no IK for any place with this grasp"})
                continue
            hints += [None] * (len(moved) - len(hints))
            held = self.grasp([X_WG.GetAsMatrix4()], "cup_grasp", cup, free_points=[X.translation() for X in moved])
            outcome.timings.update(held.timings)
            if held.reason != "no plan":
                break
            outcome.skipped += held.skipped
        else:
            outcome.reason = "no plan"
            return outcome
        outcome.rise, outcome.touched_parts = held.rise, held.touched_parts
        if not held.success:
            outcome.reason = "missed"
            return outcome
        t0 = time.perf_counter()
        why = "no plan"
        for i, (X, q_hint) in enumerate(zip(moved, hints)):
            why = self.carry(X, [cup], q_hint=q_hint)
            if why == "ok":
                outcome.executed_index, outcome.X_WG = i, X.GetAsMatrix4().tolist()
                break
            outcome.skipped.append({"index": i, "reason": why})
        outcome.timings["place"] = time.perf_counter() - t0
        if why != "ok":
            outcome.reason = "no plan"
            return outcome
        self.station.advance_to(self.station.time() + cfg.release_time)
        touching = self.contacts_between(cup, exclude_fingers=False)
        outcome.held_objects = sorted(touching)
        if "robot" in touching:
            outcome.reason = "slipped"  # still in (or dragged by) the hand
        elif rack in touching and "table" not in touching and self.peg_inside(cup, rack):
            outcome.success, outcome.reason = True, "success"
        else:
            outcome.reason = "missed"
        return outcome

    def peg_inside(self, cup: str, rack: str) -> str | None:
        """The frame name of a peg tip of ``rack`` inside the cup as it is now (within its
        radius of the cup's axis, between its bottom and rim): the cup hangs on that peg."""
        X_CW = self.object_poses()[cup].inverse()
        dims = self.scene.object(cup).get("dimensions", {})
        radius, height = dims.get("radius", 0.03), dims.get("height", 0.1)
        for frame in sorted(self.scene.object(rack).get("frames", {})):
            X_WTip = self._frame_now(rack, frame) if frame.endswith("_tip") else None
            if X_WTip is not None:
                p = X_CW @ X_WTip.translation()
                if np.hypot(p[0], p[1]) < radius and 0.0 < p[2] < height:
                    return frame
        return None

    def cup_grasps(self, grasp_poses: Sequence, cup: str) -> list[RigidTransform]:
        """``grasp_poses``, then each turned about the (upright) cup's axis by ``cup_grasp_yaws``."""
        given = [RigidTransform(X) for X in np.asarray(grasp_poses, float).reshape(-1, 4, 4)]
        X_WC = RigidTransform(np.asarray(self.scene.object(cup)["X_WO"], float))
        turns = [X_WC @ RigidTransform(RotationMatrix.MakeZRotation(np.radians(yaw))) @ X_WC.inverse()
                 for yaw in self.config.cup_grasp_yaws]
        return given + [turn @ X for turn in turns for X in given]

    def _retreat(self, planner: ScenePlanner, X_WG: RigidTransform, q_place: np.ndarray,
                 q_pre: np.ndarray) -> np.ndarray:
        """Where the open hand backs off to after a release at ``X_WG``: ``retreat_distance``
        (or a fallback) back along the approach's horizontal part (a hung cup stays
        put while the fingers slide off sideways), straight up for a downward approach;
        ``q_pre`` when neither is reachable."""
        back = -X_WG.rotation().matrix()[:, 2]
        back[2] = 0.0
        direction = back / np.linalg.norm(back) if np.linalg.norm(back) > 0.3 else np.array([0.0, 0.0, 1.0])
        for distance in (self.config.retreat_distance, *self.config.planning.pregrasp_fallbacks):
            X_back = RigidTransform(X_WG.rotation(), X_WG.translation() + distance * direction)
            q_back = planner.solve_ik(X_back, q_place, self.config.planning.ik_max_step)
            if q_back is not None:
                return q_back
        return q_pre

    def _pre_place(self, planner: ScenePlanner, X_WG: RigidTransform, q_place: np.ndarray, above: float,
                   collision_attempts: int | None = None) -> np.ndarray | None:
        """A collision-free configuration ``above`` (or a fallback distance) over ``X_WG`` near ``q_place``."""
        if not above:
            return q_place
        cfg = self.config.planning
        for distance in (above, *(d for d in cfg.pregrasp_fallbacks if d < above)):
            q_pre = planner.solve_ik(lifted(X_WG, distance), q_place, cfg.ik_max_step, collision_attempts)
            if q_pre is not None and planner.is_free(q_pre):
                return q_pre
        return None

    def _reachable(self, planner: ScenePlanner, X_WG: RigidTransform, above: float = 0.0
                   ) -> np.ndarray | None:
        """A configuration at ``X_WG`` (and one ``above`` it) by quick IK, contact allowed
        with what is near it; the one at ``X_WG`` or None."""
        with planner.allowing_contact(self.objects_near(planner, X_WG.translation(),
                                                        self.config.grasp_contact_radius)):
            q = planner.solve_ik(X_WG, self.q_arm, collision_attempts=0)
            if q is None or self._pre_place(planner, X_WG, q, above, collision_attempts=0) is None:
                return None
            return q

    def current_hand_pose(self) -> RigidTransform:
        """X_WH of the simulated ``panda_hand`` now."""
        plant = self.station.plant
        return plant.EvalBodyPoseInWorld(self.station.plant_context,
                                         plant.GetBodyByName("panda_hand", self.station.world.panda))

    def current_gripper_pose(self) -> RigidTransform:
        """X_WG of the simulated hand now (``panda_hand`` moved ``HAND_TO_GRIPPER_OFFSET`` along z)."""
        return gripper_offset(self.current_hand_pose(), HAND_TO_GRIPPER_OFFSET)

    def drop_poses(self, held: Sequence[str]) -> tuple[list[RigidTransform], np.ndarray]:
        """Where the hand may let go of ``held`` over the bin, in order, and an arm configuration to
        seed their IK (the current one with the first joint turned toward the bin). Each puts the
        objects' centre of mass over one of ``DROP_OFFSETS`` (the bin's centre first) at the height it
        is at now (lifted, above the walls): first the hand as it is now turned about the robot's base
        (the first joint's axis), so the arm just swings round; then pointing straight down."""
        plant = self.station.plant
        p_WCm = plant.CalcCenterOfMassPositionInWorld(self.station.plant_context,
                                                      [self.station.objects[n] for n in held])
        X_WG = self.current_gripper_pose()
        p_GCm = X_WG.inverse() @ p_WCm  # the held objects move with the hand
        yaw = float(np.arctan2(BIN_CENTER[1], BIN_CENTER[0]) - np.arctan2(p_WCm[1], p_WCm[0]))
        yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
        R_turned = RotationMatrix.MakeZRotation(yaw) @ X_WG.rotation()
        opening = R_turned.col(1) if abs(R_turned.col(1)[2]) < 0.9 else R_turned.col(0)
        R_down = RotationMatrix(gripper_pose([0, 0, -1], opening, np.zeros(3))[:3, :3])
        q_seed = self.station.panda_positions()[:ARM_DOFS].copy()
        q_seed[0] += yaw
        targets = [np.array([*(BIN_CENTER[:2] + offset), p_WCm[2]]) for offset in DROP_OFFSETS]
        return [RigidTransform(R, target - R @ p_GCm) for target in targets for R in (R_turned, R_down)], q_seed

    def drop_in_bin(self, held: Sequence[str]) -> str:
        """Carries the held objects over the bin and lets go (language protocol): at the lowest of
        ``DROP_RAISES`` over the first of ``drop_poses`` with a plan (what the bin already holds may
        be in the way; a lower drop bounces less); "ok" or why not."""
        poses, q_seed = self.drop_poses(held)
        for raise_by in DROP_RAISES:
            for X_WG in poses:
                reason = self.carry(lifted(X_WG, raise_by), held, above=0.0, q_hint=q_seed)
                if reason == "ok":
                    return reason
        return reason

    def recording_html(self) -> str | None:
        """Self-contained Meshcat HTML of the last station (None without a meshcat)."""
        self.finish_station()
        return self.recordings[-1] if self.recordings else None


def execute_grasp(scene: str | Path | TrialScene, grasps: Sequence, task: str,
                  target: str | None = None, config: ExecutionConfig | None = None,
                  meshcat: Meshcat | None = None, place_grasp=None,
                  html: str | Path | None = None) -> TrialOutcome:
    """Runs one trial: ranked ``grasps`` (4x4 X_WG each) for ``task`` in a scan or
    scene directory. The target defaults to the scene's "target" object; for
    ``cup_on_rack`` the grasps are place poses, the cup (the object with a
    ``cup_grasp``) is first picked with the first feasible of ``place_grasp``
    (one 4x4 or a ranked list; default: its ground-truth ``cup_grasp`` poses, the
    first being the one the place poses assume) and must end up on the rack. ``html``: write the
    Meshcat recording of the trial there (a self-contained page)."""
    if html is not None and meshcat is None:
        meshcat = Meshcat(MeshcatParams(host="localhost", port=0))
    scene = scene if isinstance(scene, TrialScene) else TrialScene.from_directory(scene)
    target = target or scene.target(task)
    trial = Trial(scene, config, meshcat)
    if task in PLACE_TASKS:
        objects = scene.ground_truth["objects"]
        cup = next(o for o in objects if "cup_grasp" in o.get("task_poses", {}))
        grasp_poses = place_grasp if place_grasp is not None else cup["task_poses"]["cup_grasp"]
        rack = next((o["name"] for o in objects if "rack" in o["category"]), None)
        outcome = trial.place(grasps, grasp_poses, task, cup["name"], rack)
    else:
        outcome = trial.grasp(grasps, task, target)
    trial.finish_station()
    if html is not None and trial.recordings:
        atomic_write_bytes(html, trial.recordings[-1].encode())
    return outcome
