"""``GraspSelector``: a LeafSystem that turns a feature field and a task or text query into ranked grasps.

Pure logic lives in ``f3rm_drake.grasping`` (no Drake); this system only wires
it to abstract-valued ports, in the style of RussTedrake/manipulation.
"""

from __future__ import annotations

from typing import Callable

from pydrake.common.value import Value
from pydrake.systems.framework import LeafSystem

from f3rm_drake.fields import FeatureField
from f3rm_drake.grasping import GraspResult, InferenceConfig, infer_language, infer_poses
from f3rm_drake.systems.ports import declare_input, declare_output, read


class GraspSelector(LeafSystem):
    """Input ports: ``field`` (FeatureField), ``tasks`` (list[Task]), ``query`` (str; "" = use the first task's
    demos). Output port: ``grasps`` (GraspResult), computed on demand and cached until an input changes.

    ``text_encoder`` (texts -> (n, D) embeddings) is needed only for non-empty queries.
    """

    def __init__(self, config: InferenceConfig | None = None,
                 text_encoder: Callable | None = None) -> None:
        super().__init__()
        self._config, self._text_encoder = config, text_encoder
        self._field = declare_input(self, "field", FeatureField)
        self._tasks = declare_input(self, "tasks", (list, tuple))
        self._query = self.DeclareAbstractInputPort("query", Value[str](""))
        declare_output(self, "grasps", GraspResult, self._grasps)

    def _grasps(self, context) -> GraspResult:
        field, tasks = read(self, self._field, context), list(read(self, self._tasks, context))
        query = self._query.Eval(context) if self._query.HasValue(context) else ""
        if query.strip():
            if self._text_encoder is None:
                raise ValueError("GraspSelector got a text query but was built without a text_encoder")
            return infer_language(field, tasks, query, self._text_encoder, self._config)
        if not tasks:
            raise ValueError("GraspSelector needs at least one task on its 'tasks' port")
        return infer_poses(field, tasks[0], self._config)
