"""Scene directories: a trained field on disk (format "f3rm-drake-field", version 1).

Layout::

    config.json    format, version, kind (fusion | nerf), teacher, feature_dim,
                   bounds, world_frame, scan (path of the scan it was trained on),
                   field (constructor arguments), weights {file, bytes, sha256}
    weights.pt     torch state dict, floating-point tensors in fp16
    metrics.json   held-out quality and the settings it was trained with (see ``fields.training``)

The directory is written through ``atomic_directory``: it appears only complete. A scan keeps the
fields trained on it in ``<scan>/fields/<teacher>_<kind>`` (``field_dir``).
"""

from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path
from typing import Any

import torch

from f3rm_drake.fields.bounded import BoundedField
from f3rm_drake.fields.components.encodings import TcnnHashEncoding
from f3rm_drake.fields.fusion import FusionField
from f3rm_drake.fields.nerf import NerfField
from f3rm_drake.io import atomic_directory, atomic_write_json, read_json

FORMAT = "f3rm-drake-field"
VERSION = 1
CONFIG = "config.json"
WEIGHTS = "weights.pt"
METRICS = "metrics.json"
#: Name of the world frame W (see ``f3rm_drake.frames``).
WORLD_FRAME = "panda_link0"
#: The field classes by their ``kind`` (config.json's).
FIELD_CLASSES: dict[str, type[BoundedField]] = {FusionField.kind: FusionField, NerfField.kind: NerfField}


def field_dir(scan_dir: str | os.PathLike, teacher: str, kind: str) -> Path:
    """Where a scan keeps its field of ``teacher`` and ``kind``: ``<scan>/fields/<teacher>_<kind>``."""
    return Path(scan_dir) / "fields" / f"{teacher}_{kind}"


def stored_in_fp16(t: torch.Tensor) -> bool:
    """Scene directories store floating-point tensors of more than 64 values (weights, grids) in fp16."""
    return t.is_floating_point() and t.numel() > 64


def stored_state(field: BoundedField) -> dict[str, torch.Tensor]:
    """The field's state dict as saved: large floating-point tensors in fp16, small ones (bounds) as is."""
    return {k: (v.detach().half() if stored_in_fp16(v) else v.detach()).cpu().contiguous()
            for k, v in field.state_dict().items()}


def quantize(field: BoundedField) -> BoundedField:
    """Rounds the tensors saved in fp16 in place, so that the field reloads from its scene identically."""
    with torch.no_grad():
        for v in field.state_dict().values():
            if stored_in_fp16(v):
                v.copy_(v.half().to(v.dtype))
    return field


def save_field(field: BoundedField, scene_dir: str | os.PathLike, metrics: dict | None = None) -> Path:
    """Writes ``field`` (and ``metrics``) to ``scene_dir``, replacing it atomically."""
    buf = io.BytesIO()
    torch.save(stored_state(field), buf)
    data = buf.getvalue()
    config = {
        "format": FORMAT, "version": VERSION, "kind": field.kind,
        "teacher": field.teacher, "feature_dim": field.feature_dim,
        "bounds": field.bounds.cpu().tolist(), "world_frame": WORLD_FRAME,
        "scan": str(Path(field.scan_path).resolve()) if field.scan_path else None,
        "field": field.config_dict(),
        "weights": {"file": WEIGHTS, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()},
    }
    scene_dir = Path(scene_dir)
    with atomic_directory(scene_dir, overwrite=True) as tmp:
        with open(tmp / WEIGHTS, "wb") as f:
            f.write(data)
        if metrics is not None:
            atomic_write_json(tmp / METRICS, metrics)
        atomic_write_json(tmp / CONFIG, config)
    return scene_dir


def read_scene_config(scene_dir: str | os.PathLike) -> dict[str, Any]:
    """``config.json`` of a scene directory, checked for format and version."""
    scene_dir = Path(scene_dir)
    if not scene_dir.is_dir():
        raise FileNotFoundError(f"scene directory not found: {scene_dir} (train one with `f3rm-drake train`)")
    cfg = read_json(scene_dir / CONFIG, "scene config")
    if not isinstance(cfg, dict) or cfg.get("format") != FORMAT:
        raise ValueError(f"{scene_dir / CONFIG} is not an {FORMAT!r} scene config "
                         f"(format {cfg.get('format') if isinstance(cfg, dict) else None!r})")
    if cfg.get("version") != VERSION:
        raise ValueError(f"{scene_dir}: scene format version {cfg.get('version')} is not supported "
                         f"(this code reads version {VERSION}); retrain the field")
    return cfg


def load_field(scene_dir: str | os.PathLike, device: str | torch.device = "cpu") -> BoundedField:
    """Loads a trained field from a scene directory onto ``device`` (fp32 in memory)."""
    scene_dir = Path(scene_dir)
    cfg = read_scene_config(scene_dir)
    if cfg.get("kind") not in FIELD_CLASSES:
        raise ValueError(f"{scene_dir}: unknown field kind {cfg.get('kind')!r}; "
                         f"expected one of {sorted(FIELD_CLASSES)}")
    wpath = scene_dir / cfg["weights"]["file"]
    if not wpath.is_file():
        raise FileNotFoundError(f"{scene_dir}: weights file {wpath.name} is missing")
    data = wpath.read_bytes()
    if len(data) != cfg["weights"]["bytes"] or hashlib.sha256(data).hexdigest() != cfg["weights"]["sha256"]:
        raise ValueError(f"{wpath} does not match {CONFIG} (size {len(data)} bytes, expected "
                         f"{cfg['weights']['bytes']}): the scene directory is truncated or mixed up; retrain it")
    field = FIELD_CLASSES[cfg["kind"]].from_config(cfg["field"])
    if torch.device(device).type != "cuda" and any(isinstance(m, TcnnHashEncoding) for m in field.modules()):
        raise ValueError(f"{scene_dir}: the field's hash grids were trained with tiny-cuda-nn, which runs on CUDA "
                         f"only; load it with device='cuda' (or retrain with hash_backend='torch' to use it on "
                         f"{device})")
    if field.teacher != cfg["teacher"] or field.feature_dim != cfg["feature_dim"]:
        raise ValueError(f"{scene_dir}: field arguments disagree with teacher {cfg['teacher']!r} / "
                         f"feature_dim {cfg['feature_dim']}")
    state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    try:
        field.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    except RuntimeError as e:
        raise ValueError(f"{wpath} does not fit the field described in {CONFIG}: {e}") from e
    field.scan_path = cfg.get("scan")
    return field.to(device).eval()


def load_metrics(scene_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The scene's ``metrics.json`` or None."""
    path = Path(scene_dir) / METRICS
    return read_json(path, "scene metrics") if path.is_file() else None
