"""The pipeline's settings as one typed tree: ``PipelineConfig`` holds the field, inference and execution
configs; it is read from and written to YAML (a scenario file) and overridden with dotted keys
(``language.steps=60``), every value checked against the type of its dataclass field.

Hand-written rather than ``pydrake.common.yaml.yaml_load_typed``: that one has no tuple fields (the
inference workspace, the planner's fallbacks) and would make reading a config import Drake.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any

import yaml

from f3rm_drake.fields.fusion import FusionConfig
from f3rm_drake.fields.nerf import NerfConfig
from f3rm_drake.grasping.config import InferenceConfig, preset
from f3rm_drake.io import atomic_write_bytes
from f3rm_drake.systems.config import ExecutionConfig

CONFIG_FORMAT = "f3rm-drake-pipeline-config"
CONFIG_VERSION = 1
FIELDS = ("fusion", "nerf")
#: The two inference modes: few-shot (from demos) and language (from a text query).
MODES = ("fewshot", "language")


@dataclasses.dataclass
class PipelineConfig:
    """Every stage's settings; the defaults are the demo's and the evaluation's, sized for a 2-core CPU."""

    teacher: str = "sim-oracle"
    #: The field kind: "fusion" (TSDF + distilled heads) or "nerf".
    field: str = "fusion"
    views: int = 30
    width: int = 640
    height: int = 360
    device: str = "cpu"
    progress: bool = False
    #: 1024 colour rays per view: the colour head's supervision on 640x360 scans.
    fusion: FusionConfig = dataclasses.field(default_factory=lambda: FusionConfig(color_rays_per_view=1024))
    #: None: ``fields.nerf.default_config(device)`` (the CPU setting on a CPU, the paper's on a GPU).
    nerf: NerfConfig | None = None
    fewshot: InferenceConfig = dataclasses.field(default_factory=lambda: preset("fewshot"))
    language: InferenceConfig = dataclasses.field(default_factory=lambda: preset("language"))
    execution: ExecutionConfig = dataclasses.field(default_factory=ExecutionConfig)

    def __post_init__(self) -> None:
        if self.field not in FIELDS:
            raise ValueError(f"field must be one of {FIELDS}, got {self.field!r}")
        for name in ("views", "width", "height"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for mode in MODES:  # one device for every stage: the pipeline's
            if getattr(self, mode).device is not None:
                raise ValueError(f"{mode}.device: the pipeline's device setting applies to inference too "
                                 f"(set device={getattr(self, mode).device}, not {mode}.device)")

    def resolved(self) -> "PipelineConfig":
        """The same settings with every default that depends on another setting filled in (the nerf's)."""
        if self.nerf is not None:
            return self
        from f3rm_drake.fields.nerf import default_config

        return dataclasses.replace(self, nerf=default_config(self.device))

    def field_config(self) -> FusionConfig | NerfConfig:
        """The config its fields train with."""
        return self.fusion if self.field == "fusion" else self.resolved().nerf

    def hash_backend(self) -> str:
        """The hash grid backend its fields train with on ``device``: tiny-cuda-nn on a GPU that has it."""
        from f3rm_drake.fields.components.encodings import resolve_hash_backend

        return resolve_hash_backend(self.field_config().hash_backend, self.device)

    def inference(self, mode: str) -> InferenceConfig:
        """The inference config of ``mode`` ("fewshot" or "language") on this config's device."""
        if mode not in MODES:
            raise ValueError(f"inference mode must be one of {MODES}, got {mode!r}")
        return dataclasses.replace(getattr(self, mode), device=self.device)


# -- typed conversion -----------------------------------------------------------------------
def to_dict(config: Any) -> dict:
    """``config`` (a dataclass) as plain YAML / JSON data: nested dicts, tuples as lists."""
    def plain(value):
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if hasattr(value, "item") and not isinstance(value, (str, bytes)):  # numpy scalars
            return value.item()
        return value
    return plain(dataclasses.asdict(config))


def from_dict(cls: type, data: Any, where: str = "", base: Any = None) -> Any:
    """An instance of the dataclass ``cls``: ``base`` (default ``cls()``) with the settings in ``data`` (a
    mapping) replaced, each value checked against its field's type; ValueError naming the dotted key
    otherwise. A nested mapping replaces settings of ``base``'s nested config, so a partial file or override
    keeps every other default (the language preset's, not ``InferenceConfig``'s)."""
    if not isinstance(data, dict):
        raise ValueError(f"{where or cls.__name__}: expected a mapping of {cls.__name__} settings, "
                         f"got {type(data).__name__}")
    base = cls() if base is None else base
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{_key(where, unknown[0])}: no such setting; {where or cls.__name__} has "
                         f"{', '.join(names)}")
    return dataclasses.replace(base, **{name: _typed(hints[name], data[name], _key(where, name), getattr(base, name))
                                        for name in names if name in data})


def _key(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _typed(hint: Any, value: Any, where: str, base: Any = None) -> Any:
    """``value`` as type ``hint`` (int, float, bool, str, tuples, unions with None, dataclasses; a nested
    config starts from ``base``)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _typed(arg, value, where, base)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if len(errors) == 1 else f"{where}: {value!r} is not a {_name(hint)}")
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, where, base if isinstance(base, hint) else None)
    if hint is tuple or origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list ({_name(hint)}), got {value!r}")
        if not args:  # a bare tuple: nested lists become tuples
            return tuple(tuple(v) if isinstance(v, list) else v for v in value)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_typed(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ValueError(f"{where}: expected {len(args)} values, got {value!r}")
        return tuple(_typed(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def _name(hint: Any) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


# -- files and overrides ----------------------------------------------------------------------
def save_config(config: PipelineConfig, path: str | Path) -> None:
    """Writes the resolved ``config`` as YAML (atomically), with its format and version."""
    text = yaml.safe_dump({"format": CONFIG_FORMAT, "version": CONFIG_VERSION, **to_dict(config.resolved())},
                          sort_keys=False)
    atomic_write_bytes(path, text.encode())


def load_config(path: str | Path) -> PipelineConfig:
    """A ``PipelineConfig`` from a YAML file (any subset of the settings; the rest keep their defaults)."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"no pipeline config at {path}") from None
    except yaml.YAMLError as e:
        raise ValueError(f"{path} is not YAML: {e}") from None
    data = dict(data or {})
    fmt, version = data.pop("format", CONFIG_FORMAT), data.pop("version", CONFIG_VERSION)
    if fmt != CONFIG_FORMAT or version != CONFIG_VERSION:
        raise ValueError(f"{path}: format {fmt!r} version {version}, expected {CONFIG_FORMAT!r} "
                         f"version {CONFIG_VERSION}")
    try:
        return from_dict(PipelineConfig, data, base=_base_for(data))
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def _base_for(data: dict) -> PipelineConfig:
    """The defaults ``data`` replaces: with nerf settings, the nerf default of ``data``'s device."""
    base = PipelineConfig()
    if isinstance(data.get("nerf"), dict):
        base = dataclasses.replace(base, device=data.get("device", base.device)).resolved()
    return base


def with_overrides(config: PipelineConfig, items: list[str]) -> PipelineConfig:
    """``config`` with ``KEY=VALUE`` items applied in order: KEY dotted (``fusion.steps``, ``language.relations``),
    VALUE read as YAML (``null``, ``true``, ``60``, ``[0.06]``), checked against the setting's type."""
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE, e.g. language.steps=60")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError:
            value = text
        parts = key.split(".")
        if parts[0] == "nerf" and len(parts) > 1:  # into the device's default nerf config
            config = config.resolved()
        data = to_dict(config)
        node = data
        for i, part in enumerate(parts[:-1]):
            if not isinstance(node.get(part), dict):
                raise ValueError(f"--set {item!r}: {'.'.join(parts[:i + 1])} is not a group of settings")
            node = node[part]
        if parts[-1] not in node:
            group = ".".join(parts[:-1]) or "the pipeline"
            raise ValueError(f"--set {item!r}: no setting {key!r}; {group} has {', '.join(node)}")
        node[parts[-1]] = value
        try:
            config = from_dict(PipelineConfig, data, base=config)
        except ValueError as e:
            raise ValueError(f"--set {item!r}: {e}") from None
    return config


def add_config_arguments(parser) -> None:
    """``--config FILE`` and repeatable ``--set KEY=VALUE`` on an argparse parser (see :func:`from_arguments`)."""
    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="a pipeline config (YAML, any subset of the settings; e.g. a saved config.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="override one setting, dotted (views=50, fusion.steps=500, language.steps=60, "
                             "fewshot.hand_floor=null, execution.planning.speed=0.3); repeatable, applied after "
                             "--config; each value is checked against the setting's type")


def from_arguments(args, **settings: Any) -> PipelineConfig:
    """The config of ``--config`` (else the defaults), then ``settings`` (the command's own flags, e.g.
    teacher), then the ``--set`` items."""
    config = load_config(args.config) if args.config else PipelineConfig()
    config = dataclasses.replace(config, **settings) if settings else config
    return with_overrides(config, args.overrides)
