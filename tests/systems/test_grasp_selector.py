"""Drake wrappers of grasping: the GraspSelector system and the Meshcat demo editor (no browser)."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import Meshcat, MeshcatParams

from f3rm_drake.grasping import Demo, GraspResult, InferenceConfig, load_demos, make_task
from f3rm_drake.grasping.synthetic import mug_handle_grasp
from f3rm_drake.systems.demo_editor import SLIDERS, DemoEditor
from f3rm_drake.systems.grasp_selector import GraspSelector
from tests.grasping.mug_scene import DEMO_POSES, FAST, TEST_POSE, WS, mug_field


@pytest.fixture(scope="module")
def meshcat():
    return Meshcat(MeshcatParams(host="localhost", port=0))


def test_grasp_selector_outputs_ranked_grasps():
    demos = [Demo("mug_handle", "demo", X @ mug_handle_grasp()) for X in DEMO_POSES]
    task = make_task("mug_handle", demos, mug_field(*DEMO_POSES), workspace=WS)
    system = GraspSelector(InferenceConfig(**{**FAST, "steps": 5}))
    context = system.CreateDefaultContext()
    system.GetInputPort("field").FixValue(context, mug_field(TEST_POSE))
    system.GetInputPort("tasks").FixValue(context, [task])
    result = system.GetOutputPort("grasps").Eval(context)
    assert isinstance(result, GraspResult) and result.task == "mug_handle" and result.grasps
    system.GetInputPort("query").FixValue(context, "the mug handle")
    with pytest.raises(ValueError, match="text_encoder"):
        system.GetOutputPort("grasps").Eval(context)


def test_demo_editor_pose_and_save(meshcat, tmp_path):
    start = DEMO_POSES[0] @ mug_handle_grasp()
    editor = DemoEditor(meshcat, mug_field(*DEMO_POSES), "mug_handle", "runs/demoscene", tmp_path / "demos.json",
                        start=start, voxel=0.01)
    np.testing.assert_allclose(editor.current_pose(), start, atol=0.02)  # sliders round to their steps
    meshcat.SetSliderValue("z", 0.1)
    meshcat.SetSliderValue("yaw", 0.5)
    editor.save()
    assert editor.poll() is None  # no click, nothing saved
    (demo,) = load_demos(tmp_path / "demos.json")
    assert demo.task == "mug_handle" and demo.scene == "runs/demoscene"
    assert demo.X_WG[2, 3] == pytest.approx(0.1) and np.isclose(np.arctan2(demo.X_WG[1, 0], demo.X_WG[0, 0]), 0.5)
    assert len(SLIDERS) == 6
