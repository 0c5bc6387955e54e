"""``GraspSelector``: a LeafSystem that turns a feature field and a task or text query into ranked grasps.

Pure logic lives in ``f3rm_drake.grasping`` (no Drake); this system only wires
it to abstract-valued ports, in the style of RussTedrake/manipulation.
"""

from __future__ import annotations

from typing import Callable

from pydrake.common.value import Value
from pydrake.systems.framework import LeafSystem

from f3rm_drake.grasping import GraspResult, InferenceConfig, infer_language, infer_poses


class GraspSelector(LeafSystem):
    """Input ports: ``field`` (FeatureField), ``tasks`` (list[Task]), ``query`` (str; "" = use the first task's
    demos). Output port: ``grasps`` (GraspResult), computed on demand and cached until an input changes.

    ``text_encoder`` (texts -> (n, D) embeddings) is needed only for non-empty queries.
    """

    def __init__(self, config: InferenceConfig | None = None,
                 text_encoder: Callable | None = None) -> None:
        super().__init__()
        self._config, self._text_encoder = config, text_encoder
        self._field = self.DeclareAbstractInputPort("field", Value[object]())
        self._tasks = self.DeclareAbstractInputPort("tasks", Value[object]())
        self._query = self.DeclareAbstractInputPort("query", Value[str](""))
        self.DeclareAbstractOutputPort("grasps", lambda: Value[object](), self._calc_grasps)

    def _calc_grasps(self, context, output) -> None:
        field, tasks = self._field.Eval(context), list(self._tasks.Eval(context))
        query = self._query.Eval(context) if self._query.HasValue(context) else ""
        if query.strip():
            if self._text_encoder is None:
                raise ValueError("GraspSelector got a text query but was built without a text_encoder")
            result: GraspResult = infer_language(field, tasks, query, self._text_encoder, self._config)
        else:
            if not tasks:
                raise ValueError("GraspSelector needs at least one task on its 'tasks' port")
            result = infer_poses(field, tasks[0], self._config)
        output.set_value(result)
