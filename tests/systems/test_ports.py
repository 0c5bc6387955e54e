"""Abstract ports name and check the Python type they carry."""

from __future__ import annotations

import pytest
from pydrake.common.value import Value
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource

from f3rm_drake.grasping import preset
from f3rm_drake.systems.grasp_selector import GraspSelector


def test_a_miswired_port_fails_naming_the_port_and_its_type():
    builder = DiagramBuilder()
    selector = builder.AddSystem(GraspSelector(preset("fewshot")))
    not_a_field = builder.AddSystem(ConstantValueSource(Value[object]("runs/scene3")))
    tasks = builder.AddSystem(ConstantValueSource(Value[object]([])))
    builder.Connect(not_a_field.get_output_port(0), selector.GetInputPort("field"))
    builder.Connect(tasks.get_output_port(0), selector.GetInputPort("tasks"))
    builder.ExportOutput(selector.GetOutputPort("grasps"), "grasps")
    diagram = builder.Build()
    with pytest.raises(TypeError, match="GraspSelector input port 'field' carries FeatureField, got str"):
        diagram.GetOutputPort("grasps").Eval(diagram.CreateDefaultContext())
