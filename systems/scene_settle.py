"""Settles a scene's free objects on the table with a short Drake simulation.

``generate_settled_scene`` is ``f3rm_drake.scenes.generate_scene`` with this
settling step, so the written poses are at rest; ``SceneSim`` also gives the
checks the tests use (object speeds, penetration).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from f3rm_drake.scenes import generate_scene
from f3rm_drake.systems.drake_models import make_parser
from f3rm_drake.systems.world import add_scene, add_table

#: Simulation used to settle a scene (discrete SAP plant).
SETTLE_TIME_STEP = 1e-3
SETTLE_DURATION = 0.6
SETTLE_MAX_DURATION = 3.0
#: (linear m/s, angular rad/s) under which an object counts as at rest.
REST_SPEED = (2e-3, 2e-2)


class SceneSim:
    """Table + scene objects (no robot) in a simulated Diagram, for settling and checks."""

    def __init__(self, scene_dir, time_step: float = SETTLE_TIME_STEP, truth: dict | None = None):
        builder = DiagramBuilder()
        self.plant, self.scene_graph = AddMultibodyPlantSceneGraph(builder, time_step)
        parser = make_parser(self.plant)
        add_table(self.plant)
        self.instances = add_scene(self.plant, parser, Path(scene_dir), truth=truth)
        self.plant.Finalize()
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self.plant_context = self.plant.GetMyContextFromRoot(self.context)
        self.free = {name: inst for name, inst in self.instances.items()
                     if any(self.plant.get_body(b).is_floating_base_body()
                            for b in self.plant.GetBodyIndices(inst))}

    def advance(self, duration: float) -> None:
        self.simulator.AdvanceTo(self.context.get_time() + duration)

    def poses(self) -> dict[str, np.ndarray]:
        """X_WO (4x4) of every object's body."""
        return {name: self.plant.EvalBodyPoseInWorld(
            self.plant_context, self.plant.GetBodyByName("body_link", inst)).GetAsMatrix4()
            for name, inst in self.instances.items()}

    def speeds(self) -> dict[str, tuple[float, float]]:
        """(linear m/s, angular rad/s) speed of every free object."""
        out = {}
        for name, inst in self.free.items():
            V = self.plant.EvalBodySpatialVelocityInWorld(
                self.plant_context, self.plant.GetBodyByName("body_link", inst))
            out[name] = (float(np.linalg.norm(V.translational())), float(np.linalg.norm(V.rotational())))
        return out

    def at_rest(self) -> bool:
        """True when every free object is slower than ``REST_SPEED``."""
        return all(v < REST_SPEED[0] and w < REST_SPEED[1] for v, w in self.speeds().values())

    def min_signed_distances(self) -> dict[str, float]:
        """Per object, the most negative signed distance to any other geometry (table, objects)."""
        query = self.scene_graph.get_query_output_port().Eval(
            self.scene_graph.GetMyContextFromRoot(self.context))
        inspector = query.inspector()
        owner = {}
        for name, inst in self.instances.items():
            for b in self.plant.GetBodyIndices(inst):
                for g in self.plant.GetCollisionGeometriesForBody(self.plant.get_body(b)):
                    owner[g] = name
        out = {name: np.inf for name in self.instances}
        for pair in query.ComputeSignedDistancePairwiseClosestPoints(max_distance=0.005):
            for g in (pair.id_A, pair.id_B):
                if g in owner:
                    out[owner[g]] = min(out[owner[g]], float(pair.distance))
        del inspector
        return out


def settle_scene(scene_dir, duration: float = SETTLE_DURATION, max_duration: float = SETTLE_MAX_DURATION,
                 ) -> dict[str, np.ndarray]:
    """Lets the scene's objects fall onto the table and come to rest; returns X_WO per object.

    Simulates ``duration`` s, then more in steps of 0.2 s (up to ``max_duration``)
    until every free object is slower than ``REST_SPEED``.
    """
    sim = SceneSim(scene_dir)
    sim.advance(duration)
    while sim.context.get_time() < max_duration and not sim.at_rest():
        sim.advance(0.2)
    return sim.poses()


def generate_settled_scene(task_family: str, seed: int, num_distractors: int = 3, out_dir=None,
                           role: str = "test", overwrite: bool = True) -> Path:
    """``f3rm_drake.scenes.generate_scene`` with the objects settled by ``settle_scene``."""
    return generate_scene(task_family, seed, num_distractors, out_dir, role, overwrite, settle=settle_scene)
