"""Resolves Drake's ``drake_models`` package, offline when asked.

Set ``F3RM_DRAKE_MODELS`` to a local copy of drake_models (a folder with
``package.xml`` and ``franka_description/``) to use it instead of Drake's
download-on-first-use.
"""

from __future__ import annotations

import os
from pathlib import Path

from pydrake.multibody.parsing import PackageMap, Parser

ENV_VAR = "F3RM_DRAKE_MODELS"
PANDA_URL = "package://drake_models/franka_description/urdf/panda_arm_hand.urdf"


def local_drake_models() -> Path | None:
    """The local drake_models copy named by ``F3RM_DRAKE_MODELS``, checked; None if unset."""
    value = os.environ.get(ENV_VAR, "").strip()
    if not value:
        return None
    path = Path(value).expanduser().resolve()
    if not (path / "franka_description").is_dir():
        raise FileNotFoundError(
            f"{ENV_VAR}={value} does not point at a drake_models copy "
            f"(expected {path / 'franka_description'} to exist)")
    return path


def configure_package_map(package_map: PackageMap) -> None:
    """Points ``drake_models`` at ``F3RM_DRAKE_MODELS`` when it is set."""
    path = local_drake_models()
    if path is None:
        return
    if package_map.Contains("drake_models"):
        package_map.Remove("drake_models")
    package_map.Add("drake_models", str(path))


def make_parser(plant, scene_graph=None) -> Parser:
    """A Parser for ``plant`` with ``drake_models`` resolved (see module doc)."""
    parser = Parser(plant, scene_graph) if scene_graph is not None else Parser(plant)
    configure_package_map(parser.package_map())
    return parser


def resolve_url(url: str) -> Path:
    """Filesystem path of a ``package://`` URL, with a clear error when offline."""
    package_map = PackageMap()
    configure_package_map(package_map)
    try:
        return Path(package_map.ResolveUrl(url))
    except Exception as e:  # Drake raises RuntimeError on a failed download
        raise RuntimeError(
            f"cannot resolve {url}: Drake's drake_models package is missing and could not be "
            f"downloaded ({e}). Set {ENV_VAR} to a local drake_models copy.") from e
