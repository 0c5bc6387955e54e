"""``FeatureFieldLearner``: a scan in, its trained feature field out.

A thin LeafSystem around ``f3rm_drake.fields.train_field`` (no Drake in the
algorithm). Input port ``scan`` (abstract): a scan directory (str / Path).
Output port ``field`` (abstract): the trained ``FeatureField``. Drake's cache
recomputes the output only when the input value changes, and fields are also
kept per scan path, so re-evaluating with the same scan never retrains.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from f3rm_drake.fields import FeatureField, train_field


class FeatureFieldLearner(LeafSystem):
    """Trains a ``field`` ("fusion" | "nerf") on the scan at its input with ``teacher``'s features.

    ``teacher``: a teacher name, a baseline name, or ``FeatureMaps``; ``out``: optional
    scene directory to write; remaining keywords go to ``train_field``.
    """

    def __init__(self, teacher: Any, field: str = "fusion", device: str = "cpu", out: str | Path | None = None,
                 **train_kwargs: Any) -> None:
        super().__init__()
        self._teacher, self._field, self._device, self._out = teacher, field, device, out
        self._kwargs = dict(progress=False) | train_kwargs
        self._fields: dict[str, FeatureField] = {}
        self.num_trainings = 0
        port = self.DeclareAbstractInputPort("scan", AbstractValue.Make(object()))
        self.DeclareAbstractOutputPort("field", lambda: AbstractValue.Make(object()), self._calc,
                                       prerequisites_of_calc={port.ticket()})

    def _calc(self, context, output: AbstractValue) -> None:
        scan = self.get_input_port(0).Eval(context)
        if not isinstance(scan, (str, Path)):
            raise TypeError(f"FeatureFieldLearner input 'scan' must be a scan directory, got {type(scan).__name__}")
        key = str(Path(scan).resolve())
        if key not in self._fields:
            self._fields[key] = train_field(key, self._teacher, self._field, device=self._device, out=self._out,
                                            **self._kwargs)
            self.num_trainings += 1
        output.set_value(self._fields[key])
