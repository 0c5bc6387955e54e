"""The place task is judged from the physics: a ground-truth place hangs the cup on a
peg (and the hand lets go of it); the same place 5 cm off the peg is a miss."""

from __future__ import annotations

import numpy as np
import pytest

from f3rm_drake.systems.config import ExecutionConfig
from f3rm_drake.systems.execution import TrialScene, execute_grasp

#: Short holds keep the test fast; the release protocol and the judgement are the same.
FAST = ExecutionConfig(hold_time=0.5, settle_time=0.2, release_time=1.0)
#: A test scene whose level cup grasp and a place on its first peg are reachable.
SEED = 101


@pytest.fixture(scope="module")
def rack_scene(tmp_path_factory):
    from f3rm_drake.systems.scene_settle import generate_settled_scene

    return TrialScene.from_directory(generate_settled_scene(
        "cup_on_rack", seed=SEED, out_dir=tmp_path_factory.mktemp("s") / "rack"))


@pytest.fixture(scope="module")
def ground_truth_place(rack_scene):
    return execute_grasp(rack_scene, rack_scene.task_poses("cup_on_rack"), "cup_on_rack", config=FAST)


@pytest.mark.slow
def test_ground_truth_place_hangs_the_cup_on_a_peg(ground_truth_place):
    outcome = ground_truth_place
    assert outcome.success, outcome
    assert outcome.reason == "success"
    # Resting on the rack alone: the hand backed off and the cup is not on the table.
    assert outcome.held_objects == ["drying_rack_0"], outcome.held_objects


@pytest.mark.slow
def test_place_5cm_off_the_peg_is_a_miss(rack_scene, ground_truth_place):
    X = np.array(rack_scene.task_poses("cup_on_rack")[ground_truth_place.executed_index])
    toward_robot = -X[:2, 3] / np.linalg.norm(X[:2, 3])
    X[:2, 3] += 0.05 * toward_robot  # the cup comes down on the edge of the rack's base, beside the peg
    outcome = execute_grasp(rack_scene, [X], "cup_on_rack", config=FAST)
    assert not outcome.success
    assert outcome.reason == "missed", outcome
    assert "robot" not in outcome.held_objects
