"""``FeatureFieldLearner``: a scan in, its feature field out.

A thin LeafSystem around ``f3rm_drake.fields.ensure_field`` (no Drake in the
algorithm): the scan's field is loaded from its scene directory
``<scan>/fields/<teacher>_<kind>`` when that was trained with the same settings,
else trained and written there. Input port ``scan``: a scan directory (str or
Path). Output port ``field``: the ``FeatureField``. Both travel as
``Value[object]`` and are checked (``systems.ports``). Drake's cache recomputes
the output only when the input value changes, and fields are also kept per scan
path, so re-evaluating with the same scan neither loads nor trains again.
"""

from __future__ import annotations

from pathlib import Path

from pydrake.systems.framework import LeafSystem

from f3rm_drake.fields import FeatureField, ensure_field
from f3rm_drake.fields.fusion import FusionConfig
from f3rm_drake.fields.nerf import NerfConfig
from f3rm_drake.systems.ports import declare_input, declare_output, read


class FeatureFieldLearner(LeafSystem):
    """The field of ``teacher`` (a teacher or baseline name) trained with ``config`` (a ``FusionConfig``
    or ``NerfConfig``, steps included) on the scan at its input, on ``device``."""

    def __init__(self, teacher: str, config: FusionConfig | NerfConfig, device: str = "cpu",
                 progress: bool = False, evaluate: bool = False) -> None:
        super().__init__()
        self._teacher, self._config, self._device = teacher, config, device
        self._progress, self._evaluate = progress, evaluate
        self._fields: dict[str, FeatureField] = {}
        self._scan = declare_input(self, "scan", (str, Path))
        declare_output(self, "field", FeatureField, self._field, {self._scan.ticket()})

    def _field(self, context) -> FeatureField:
        key = str(Path(read(self, self._scan, context)).resolve())
        if key not in self._fields:
            self._fields[key] = ensure_field(key, self._teacher, self._config, self._device,
                                             progress=self._progress, evaluate=self._evaluate)
        return self._fields[key]
