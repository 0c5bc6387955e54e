"""Teacher features cached beside the scan, fp16, checked before use.

Layout: ``<scan>/features/<teacher>/`` (one cache per teacher, replaced
atomically when its key changes) holding

- ``features.npy``: (N, Hf, Wf, D) float16, scan frame order (numpy format,
  read back as a read-only memmap, so a scan's features never all sit in RAM);
- ``meta.json``: format "f3rm-drake-features", version 1, ``teacher``,
  ``feature_dim``, ``image_size`` [W, H], ``grid_size`` [Wf, Hf],
  ``cell_to_pixel``, ``key`` (teacher, arch, weights identity, preprocessing,
  code version, hash of the scan content the teacher reads), ``nbytes`` and
  ``sha256`` of ``features.npy``, and how it was computed (device, dtype,
  batch size, seconds).

A second ``extract_features`` with the same key reuses the cache; any key
change (weights, preprocessing, images, label images) recomputes it. A cache
whose size or checksum does not match its ``meta.json`` is reported and
rebuilt, never used.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from f3rm_drake.data.scan import FEATURES_DIR, ScanDataset
from f3rm_drake.io import atomic_directory, atomic_write_json, read_json
from f3rm_drake.teachers.base import FeatureMaps
from f3rm_drake.teachers.factory import get_teacher
from f3rm_drake.teachers.oracle import label_descriptions
from f3rm_drake.teachers.registry import TeacherSpec, get_spec
from f3rm_drake.teachers.teacher import cache_key
from f3rm_drake.teachers.weights import resolve_weights

FORMAT = "f3rm-drake-features"
VERSION = 1
FEATURES_FILE = "features.npy"
META_FILE = "meta.json"


class CorruptCacheError(ValueError):
    """A feature cache on disk does not match its own metadata."""


def cache_dir(scan_dir: str | Path, teacher_name: str) -> Path:
    """``<scan>/features/<teacher>``."""
    return Path(scan_dir) / FEATURES_DIR / teacher_name


def content_digest(scan: ScanDataset, spec: TeacherSpec) -> str:
    """Hash of what ``spec`` reads from ``scan``: the RGB files, or for the
    oracle the label images and their descriptions, and any frame's lens."""
    intr = scan.intrinsics
    h = hashlib.sha256(f"{intr.width}x{intr.height}:{len(scan)}".encode())
    if spec.kind == "oracle":
        h.update(repr(sorted(label_descriptions(scan.ground_truth, str(scan.root)).items())).encode())
        paths = [f.label_path for f in scan.frames]
        if any(p is None for p in paths):
            raise ValueError(f"teacher {spec.name!r} needs label images; scan {scan.root} has none")
    else:
        paths = [f.image_path for f in scan.frames]
    for p in paths:
        h.update(p.read_bytes())
    if any(f.lens is not None for f in scan.frames):  # the frames' resampling onto the scan's camera
        h.update(repr([(f.lens, scan.intrinsics) for f in scan.frames]).encode())
    return h.hexdigest()


def _file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _read_cache(directory: Path, check: bool = True) -> tuple[dict, np.ndarray]:
    """(meta, memmap) of a cache; CorruptCacheError when it is not intact."""
    meta = read_json(directory / META_FILE, "feature cache metadata")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise CorruptCacheError(f"{directory / META_FILE} is not a {FORMAT} v{VERSION} file")
    path = directory / FEATURES_FILE
    if not path.is_file():
        raise CorruptCacheError(f"{path} is missing")
    if path.stat().st_size != meta["nbytes"]:
        raise CorruptCacheError(f"{path} is {path.stat().st_size} bytes, meta.json says {meta['nbytes']} "
                                "(truncated?)")
    if check and _file_sha256(path) != meta["sha256"]:
        raise CorruptCacheError(f"{path} does not match its checksum in meta.json (corrupt)")
    try:
        arr = np.load(path, mmap_mode="r")
    except ValueError as e:
        raise CorruptCacheError(f"{path} is not a valid .npy file: {e}") from e
    if list(arr.shape) != meta["shape"] or arr.dtype != np.float16:
        raise CorruptCacheError(f"{path} holds {arr.dtype}{list(arr.shape)}, meta.json says "
                                f"float16{meta['shape']}")
    return meta, arr


def _feature_maps(meta: dict, arr: np.ndarray) -> FeatureMaps:
    return FeatureMaps(arr, np.asarray(meta["cell_to_pixel"], dtype=float), meta["teacher"],
                       int(meta["feature_dim"]), tuple(meta["image_size"]))


def load_features(scan_dir: str | Path | ScanDataset, teacher_name: str, check: bool = True) -> FeatureMaps:
    """The cached features of ``teacher_name`` for the scan (a directory, or a ``ScanDataset`` as loaded,
    e.g. downscaled) as a read-only memmap.

    FileNotFoundError when there is no cache (with the command that makes
    one); CorruptCacheError when it is damaged (``check`` verifies the
    checksum) or when the scan's content changed since it was computed
    (or it was computed at another ``downscale``).
    """
    get_spec(teacher_name)
    scan = scan_dir if isinstance(scan_dir, ScanDataset) else ScanDataset.load(scan_dir, cache_mb=0)
    directory = cache_dir(scan.root, teacher_name)
    rerun = f"`f3rm-drake features --data {scan.root} --teacher {teacher_name}{_downscale_flag(scan)}`"
    if not (directory / META_FILE).is_file():
        raise FileNotFoundError(f"no cached {teacher_name!r} features in {directory}; run {rerun}")
    meta, arr = _read_cache(directory, check=check)
    if meta["key"].get("content") != content_digest(scan, get_spec(teacher_name)):
        raise CorruptCacheError(f"{directory} was computed from different scan content (images or labels "
                                f"changed, or another --downscale); rerun {rerun}")
    return _feature_maps(meta, arr)


def _downscale_flag(scan: ScanDataset) -> str:
    return f" --downscale {scan.downscale}" if scan.downscale > 1 else ""


def extract_features(scan_dir: str | Path, teacher, batch_size: int | None = None,
                     progress: bool = True, **teacher_kwargs) -> FeatureMaps:
    """Computes (or reuses) the fp16 feature cache of ``teacher`` for a scan.

    ``teacher``: a ``Teacher`` or a registry name (then built with
    ``get_teacher(name, **teacher_kwargs)``, which fails before any work when
    weights are missing). Returns the cached ``FeatureMaps``.
    """
    scan = scan_dir if isinstance(scan_dir, ScanDataset) else ScanDataset.load(scan_dir, cache_mb=0)  # one pass
    if isinstance(teacher, str):
        spec = get_spec(teacher)
        if spec.kind == "field":
            raise ValueError(f"teacher {teacher!r} is a field baseline: its features are computed by the "
                             "field (`f3rm-drake train`), there is nothing to extract")
        weights = resolve_weights(spec, checkpoint=teacher_kwargs.get("checkpoint"),
                                  random_init=teacher_kwargs.get("random_init", False))
    elif teacher_kwargs:
        raise TypeError(f"teacher options {sorted(teacher_kwargs)} apply only when teacher is a name")
    else:
        spec, weights = teacher.spec, teacher.weights
    # Through JSON, so tuples compare equal to the lists read back from meta.json.
    key = json.loads(json.dumps({**cache_key(spec, weights), "content": content_digest(scan, spec)}))
    directory = cache_dir(scan.root, spec.name)
    if (directory / META_FILE).is_file():
        try:
            meta, arr = _read_cache(directory)
            if meta["key"] == key:
                return _feature_maps(meta, arr)
            reason = "its key changed (weights, preprocessing or scan content)"
        except (CorruptCacheError, ValueError, KeyError) as e:
            reason = f"it is unusable: {e}"
        if progress:
            print(f"rebuilding {directory}: {reason}", flush=True)
    if isinstance(teacher, str):
        teacher = get_teacher(teacher, **teacher_kwargs)  # the model is built only on a cache miss
    width, height = scan.intrinsics.width, scan.intrinsics.height
    wf, hf = teacher.grid_size(width, height)

    if batch_size is None:
        batch_size = 8 if teacher.device.type == "cuda" else 2
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    n = len(scan)
    shape = (n, hf, wf, teacher.feature_dim)
    t0 = time.perf_counter()
    with atomic_directory(directory, overwrite=True) as tmp:
        path = tmp / FEATURES_FILE
        out = np.lib.format.open_memmap(path, mode="w+", dtype=np.float16, shape=shape)
        with tqdm(total=n, desc=f"features {teacher.name}", unit="img", disable=not progress) as bar:
            for start in range(0, n, batch_size):
                idx = list(range(start, min(n, start + batch_size)))
                feats = teacher.encode_frames(scan, idx)
                if tuple(feats.shape[1:]) != shape[1:]:
                    raise RuntimeError(f"teacher {teacher.name} gave {tuple(feats.shape[1:])} grids, "
                                       f"its preprocessing says {shape[1:]}")
                feats = feats.to("cpu", torch.float16)
                if not torch.isfinite(feats).all():
                    raise RuntimeError(f"teacher {teacher.name} produced non-finite features for frames "
                                       f"{idx} (fp16 overflow? try --dtype fp32)")
                out[idx[0]: idx[-1] + 1] = feats.numpy()
                bar.update(len(idx))
        out.flush()
        del out
        with open(path, "rb+") as f:
            os.fsync(f.fileno())
        atomic_write_json(tmp / META_FILE, {
            "format": FORMAT, "version": VERSION, "teacher": teacher.name,
            "feature_dim": teacher.feature_dim, "image_size": [width, height], "grid_size": [wf, hf],
            "shape": list(shape), "cell_to_pixel": teacher.cell_to_pixel(width, height),
            "key": key, "nbytes": path.stat().st_size, "sha256": _file_sha256(path),
            "privileged": teacher.spec.privileged,
            "computed": {"device": str(teacher.device), "dtype": str(teacher.dtype).replace("torch.", ""),
                         "batch_size": batch_size, "seconds": round(time.perf_counter() - t0, 3)},
        })
    meta, arr = _read_cache(directory, check=False)
    return _feature_maps(meta, arr)
