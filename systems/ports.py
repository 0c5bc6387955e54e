"""Abstract-valued ports that name and check the type they carry.

pydrake's ``Value[T]`` is templated on C++ types only; a Python object (a ``FeatureField``, a scan path, a
``GraspResult``) travels as ``Value[object]``. These helpers declare such ports with their expected Python
type and check it where the value is read or produced, so a miswired Diagram fails naming the port.
"""

from __future__ import annotations

from typing import Any, Callable

from pydrake.common.value import AbstractValue, Value
from pydrake.systems.framework import InputPort, LeafSystem, OutputPort

Kind = type | tuple[type, ...]


def _kind_name(kind: Kind) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    return " or ".join(k.__name__ for k in kinds)


def _checked(system: LeafSystem, direction: str, name: str, kind: Kind, value: Any) -> Any:
    if not isinstance(value, kind):
        raise TypeError(f"{type(system).__name__} {direction} port {name!r} carries {_kind_name(kind)}, "
                        f"got {type(value).__name__}")
    return value


def declare_input(system: LeafSystem, name: str, kind: Kind) -> InputPort:
    """An abstract input port ``name`` for values of ``kind``; read it with :func:`read`."""
    port = system.DeclareAbstractInputPort(name, Value[object]())
    system.__dict__.setdefault("_port_kinds", {})[name] = kind
    return port


def read(system: LeafSystem, port: InputPort, context) -> Any:
    """The value on ``port`` (declared with :func:`declare_input`), TypeError when it is not of its kind."""
    return _checked(system, "input", port.get_name(), system._port_kinds[port.get_name()], port.Eval(context))


def declare_output(system: LeafSystem, name: str, kind: Kind, compute: Callable[[Any], Any],
                   prerequisites: set | None = None) -> OutputPort:
    """An abstract output port ``name`` whose value is ``compute(context)``, checked to be of ``kind``."""
    def calc(context, output: AbstractValue) -> None:
        output.set_value(_checked(system, "output", name, kind, compute(context)))

    if prerequisites is None:
        return system.DeclareAbstractOutputPort(name, lambda: Value[object](), calc)
    return system.DeclareAbstractOutputPort(name, lambda: Value[object](), calc, prerequisites_of_calc=prerequisites)
