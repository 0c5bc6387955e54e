"""Scan datasets in nerfstudio format, with F3RM-Drake extensions.

Layout of a scan directory (format version 1)::

    transforms.json        nerfstudio camera file (see below)
    images/frame_00000.png RGB, 8-bit
    depth/frame_00000.png  depth, 16-bit unsigned, millimetres, 0 = no return
    labels/frame_00000.png render labels, 16-bit unsigned (ids in ground_truth.json)
    masks/frame_00000.png  8-bit, 0 = not of the static scene (ignored in training), 255 = use
    ground_truth.json      simulation ground truth (optional for real scans)
    features/              teacher feature caches (written by ``f3rm-drake features``)

``transforms.json`` holds shared pinhole intrinsics (``fl_x, fl_y, cx, cy,
w, h``, ``camera_model: OPENCV``) and ``frames``, each with ``file_path``,
``transform_matrix`` (camera-to-world, OpenGL convention, as nerfstudio) and
optionally ``depth_file_path``, ``label_file_path`` and ``mask_path`` (nerfstudio's
key: pixels where the mask is 0 supervise nothing; simulated scans mask the robot and
the background beyond the table). Scans of real cameras may also give the intrinsics per
frame and a lens (``camera_model`` ``OPENCV`` with ``k1, k2, k3, p1, p2``, or ``OPENCV_FISHEYE``
with ``k1..k4``): such frames are resampled onto one pinhole camera when read (``data.lens``),
and depth may be ``.npy`` arrays (as nerfstudio reads them). Extra keys:
``depth_unit_scale_factor`` (metres per depth unit, 0.001), ``ply_file_path`` (nerfstudio's key: a
point cloud in the poses' frame, e.g. COLMAP's sparse points, ``sparse_pc.ply``), ``f3rm_drake_version``
and ``world_from_nerf`` (4x4, rigid or with a uniform scale, e.g. for COLMAP's units: maps the
nerfstudio world of the poses to the robot base frame W, in metres; identity for simulated
scans, supply it for real scans).

Downscaled copies (nerfstudio's ``images_N/``, ``depths_N/`` and ``masks_N/``, as ``ns-process-data`` writes
them for N = 2, 4, 8): ``ScanDataset.load(root, downscale=N)`` reads a scan at 1/N of its resolution (the
intrinsics scaled by 1/N, the size truncated, as nerfstudio does), each file from its ``_N`` folder where it
is there and else resized from the full-size one. By default, as nerfstudio, the factor is the smallest one
of the existing ``images_N`` folders that brings the long side under 1600 px (1 without such folders).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from f3rm_drake.data.camera import CameraIntrinsics
from f3rm_drake.data.decoded import DecodedFiles, read_only
from f3rm_drake.data.lens import (DEFAULT_MODEL, DISTORTION_KEYS, INTRINSIC_KEYS, Lens, resample,
                                  resampling_maps)
from f3rm_drake.frames import is_rigid_transform, opencv_to_opengl, opengl_to_opencv, similarity_scale
from f3rm_drake.io import atomic_directory, atomic_write_json, read_json

FORMAT_VERSION = 1
TRANSFORMS = "transforms.json"
GROUND_TRUTH = "ground_truth.json"
FEATURES_DIR = "features"  # teacher feature caches (``teachers.cache``)
DEPTH_SCALE = 0.001  # metres per unit in 16-bit depth PNGs
#: Environment variable: MB of decoded files each ``ScanDataset`` keeps (``DecodedFiles``); 0 keeps none.
CACHE_MB_ENV = "F3RM_DRAKE_SCAN_CACHE_MB"
DEFAULT_CACHE_MB = 2048
#: nerfstudio's folders of downscaled files, by the transforms.json key of the full-size one
DOWNSCALED_FOLDERS = {"file_path": "images_", "depth_file_path": "depths_", "mask_path": "masks_"}
MAX_AUTO_RESOLUTION = 1600  # nerfstudio's automatic downscale keeps the long side under this


def backproject_depth(depth_m: np.ndarray, intrinsics: CameraIntrinsics, X_WC: np.ndarray,
                      stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World points of the valid depth pixels of one view (z-depth, metres).

    Returns ``(points (M, 3) in W, pixels (M, 2) integer (u, v))``, every
    ``stride``-th pixel; depth 0, nan or inf counts as no return.
    """
    d = np.asarray(depth_m, dtype=np.float64)[::stride, ::stride]
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[v, u]
    u, v = u * stride, v * stride
    p_C = np.stack([(u + 0.5 - intrinsics.cx) / intrinsics.fx * z,
                    (v + 0.5 - intrinsics.cy) / intrinsics.fy * z, z], axis=1)
    X_WC = np.asarray(X_WC, dtype=np.float64)
    return p_C @ X_WC[:3, :3].T + X_WC[:3, 3], np.stack([u, v], axis=1)


def decoded_files(cache_mb: float | None = None) -> DecodedFiles:
    """A ``DecodedFiles`` of ``cache_mb`` MB, by default ``$F3RM_DRAKE_SCAN_CACHE_MB`` MB (else ``DEFAULT_CACHE_MB``)."""
    if cache_mb is not None:
        return DecodedFiles(int(cache_mb * 2**20))
    value = os.environ.get(CACHE_MB_ENV, "").strip() or str(DEFAULT_CACHE_MB)
    try:
        mb = float(value)
    except ValueError:
        mb = -1.0
    if not mb >= 0:
        raise ValueError(f"${CACHE_MB_ENV} must be a number of MB >= 0 (0 keeps no decoded files), "
                         f"not {value!r}")
    return DecodedFiles(int(mb * 2**20))


@dataclasses.dataclass(frozen=True)
class PointCloudFile:
    """The scan's point cloud file (``ply_file_path``) and ``world_from_nerf``, the map of its frame to W."""

    path: Path
    world_from_nerf: np.ndarray

    def load(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(N, 3) points in W (in the poses' units) and their (N, 3) uint8 RGB, or None without colours."""
        import open3d as o3d

        cloud = o3d.io.read_point_cloud(str(self.path))
        points = np.asarray(cloud.points, dtype=np.float64)
        if len(points) == 0:
            raise ValueError(f"point cloud {self.path} holds no points (or is not a file Open3D reads: "
                             ".ply, .pcd, .xyz)")
        M = self.world_from_nerf
        colors = (np.asarray(cloud.colors) * 255).round().astype(np.uint8) if cloud.has_colors() else None
        return points @ M[:3, :3].T + M[:3, 3], colors


@dataclasses.dataclass
class Frame:
    """One posed view. ``X_WC``: camera-to-world, OpenCV convention, W = robot base; ``lens``: the
    frame's own camera where it is not the scan's pinhole (its files are resampled when read)."""

    image_path: Path
    X_WC: np.ndarray
    depth_path: Path | None = None
    label_path: Path | None = None
    mask_path: Path | None = None
    lens: Lens | None = None


class ScanDataset:
    """A posed image set read from a scan directory (``ScanDataset.load``)."""

    def __init__(
        self,
        root: Path,
        intrinsics: CameraIntrinsics,
        frames: list[Frame],
        depth_scale: float = DEPTH_SCALE,
        ground_truth: dict[str, Any] | None = None,
        decoded: DecodedFiles | None = None,
        point_cloud: PointCloudFile | None = None,
        downscale: int = 1,
    ) -> None:
        self.root = Path(root)
        self.intrinsics = intrinsics
        self.frames = frames
        self.depth_scale = depth_scale
        self.ground_truth = ground_truth
        #: decoded files, shared by ``with_poses`` views; ``decoded_files()`` by default
        self.decoded = decoded_files() if decoded is None else decoded
        self.point_cloud = point_cloud  # nerfstudio's ply_file_path, if given
        self.downscale = downscale  # the scan's files are read at 1/downscale of the size transforms.json gives

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def has_depth(self) -> bool:
        return bool(self.frames) and all(f.depth_path is not None for f in self.frames)

    @property
    def has_labels(self) -> bool:
        return bool(self.frames) and all(f.label_path is not None for f in self.frames)

    @property
    def has_masks(self) -> bool:
        return any(f.mask_path is not None for f in self.frames)

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world poses, OpenCV convention."""
        return np.stack([f.X_WC for f in self.frames])

    def with_poses(self, poses: dict[int, np.ndarray]) -> "ScanDataset":
        """A view of the same scan whose frames ``poses`` names (index -> 4x4 X_WC) have those poses."""
        frames = [dataclasses.replace(f, X_WC=np.asarray(poses[i], dtype=float)) if i in poses else f
                  for i, f in enumerate(self.frames)]
        return ScanDataset(self.root, self.intrinsics, frames, self.depth_scale, self.ground_truth, self.decoded,
                           self.point_cloud, self.downscale)

    @classmethod
    def load(cls, root: str | Path, cache_mb: float | None = None, downscale: int | None = None) -> "ScanDataset":
        """Reads and checks ``root/transforms.json``; raises ValueError on bad content.

        ``cache_mb``: MB of decoded files to keep (``DecodedFiles``; default ``$F3RM_DRAKE_SCAN_CACHE_MB``
        or 2048; 0 for a single pass over the files). ``downscale``: read the scan at 1/N of its size
        (module docstring; default: nerfstudio's choice among the existing ``images_N`` folders)."""
        root = Path(root)
        meta = read_json(root / TRANSFORMS, "scan transforms file")
        where = str(root / TRANSFORMS)
        world_from_nerf = np.asarray(meta.get("world_from_nerf", np.eye(4)), dtype=float)
        nerf_scale = similarity_scale(world_from_nerf)  # metres per unit of the poses' world
        if nerf_scale is None:
            raise ValueError(f"{where}: world_from_nerf is not a 4x4 rigid or similarity transform "
                             "(a positive scale times a rotation, plus a translation)")
        raw_frames = meta.get("frames") or []
        if not raw_frames:
            raise ValueError(f"{where}: no frames")
        model = str(meta.get("camera_model", DEFAULT_MODEL))
        camera_keys = ("w", "h") + INTRINSIC_KEYS + DISTORTION_KEYS
        shared = {k: meta[k] for k in camera_keys if k in meta}
        cameras = [{**shared, **{k: fr[k] for k in camera_keys if k in fr}} for fr in raw_frames]
        factor = _downscale_factor(root, raw_frames[0], cameras[0], downscale)
        if factor > 1:
            shared, cameras = _downscaled(shared, factor), [_downscaled(c, factor) for c in cameras]
        lenses = [Lens.from_json(model, c, f"{where} frame {i}") for i, c in enumerate(cameras)]
        intr = _scan_intrinsics(shared, cameras, lenses, where)
        frames = []
        for i, fr in enumerate(raw_frames):
            if (int(cameras[i]["w"]), int(cameras[i]["h"])) != (intr.width, intr.height):
                raise ValueError(f"frame {i}: per-frame image size differs from the dataset's; "
                                 "all images of a scan must have one size")
            X_nerf = np.asarray(fr.get("transform_matrix"), dtype=float)
            if X_nerf.shape == (3, 4):
                X_nerf = np.vstack([X_nerf, [0, 0, 0, 1]])
            if not is_rigid_transform(X_nerf, tol=1e-3):
                raise ValueError(f"frame {i} ({fr.get('file_path')}): transform_matrix is not a "
                                 "finite rigid 4x4 transform")
            X_W = world_from_nerf @ X_nerf
            X_W[:3, :3] /= nerf_scale  # the camera's position is scaled, its axes stay unit
            X_WC = opengl_to_opencv(X_W)
            paths = {}
            for key in ("file_path", "depth_file_path", "label_file_path", "mask_path"):
                if fr.get(key) is None:
                    paths[key] = None
                    continue
                p = root / fr[key]
                if factor > 1 and key in DOWNSCALED_FOLDERS:  # nerfstudio's copy, else the full-size file resized
                    small = root / f"{DOWNSCALED_FOLDERS[key]}{factor}" / p.name
                    p = small if small.is_file() else p
                if not p.is_file():
                    raise FileNotFoundError(f"frame {i}: {key} {p} does not exist")
                paths[key] = p
            if paths["file_path"] is None:
                raise ValueError(f"frame {i}: no file_path")
            frames.append(Frame(paths["file_path"], X_WC, paths["depth_file_path"], paths["label_file_path"],
                                paths["mask_path"], None if lenses[i].is_pinhole(intr) else lenses[i]))
        point_cloud = None
        if meta.get("ply_file_path") is not None:
            ply = root / meta["ply_file_path"]
            if not ply.is_file():
                raise FileNotFoundError(f"{where}: ply_file_path {ply} does not exist")
            point_cloud = PointCloudFile(ply, world_from_nerf)
        gt_path = root / GROUND_TRUTH
        gt = read_json(gt_path, "scan ground truth") if gt_path.is_file() else None
        decoded = decoded_files(cache_mb)
        return cls(root, intr, frames, float(meta.get("depth_unit_scale_factor", DEPTH_SCALE)), gt, decoded,
                   point_cloud, factor)

    def load_image(self, i: int) -> np.ndarray:
        """RGB image ``i`` as (H, W, 3) uint8 (read-only, as every ``load_*`` array: copy it to edit)."""
        return self.decoded.get("image", i, lambda: cv2.cvtColor(
            self._read(i, self.frames[i].image_path, cv2.IMREAD_COLOR, "image", cv2.INTER_LINEAR, cv2.INTER_AREA),
            cv2.COLOR_BGR2RGB))

    def load_depth(self, i: int) -> np.ndarray:
        """Depth image ``i`` as (H, W) float32 metres; 0 where there is no return.

        16-bit PNGs or (as nerfstudio reads them too) ``.npy`` arrays, times ``depth_scale``; a smaller
        map of the image's aspect ratio (a phone's LiDAR) is resized to it at the nearest pixel."""
        if self.frames[i].depth_path is None:
            raise ValueError(f"scan {self.root} has no depth for frame {i}")
        return self.decoded.get("depth", i, lambda: self._read_depth(i))

    def _read_depth(self, i: int) -> np.ndarray:
        depth = self._read(i, self.frames[i].depth_path, cv2.IMREAD_UNCHANGED, "depth",
                           any_size=True).astype(np.float32)
        return np.nan_to_num(depth * self.depth_scale, nan=0.0, posinf=0.0, neginf=0.0)

    def load_masked_depth(self, i: int) -> np.ndarray:
        """``load_depth(i)`` with 0 (no return) where ``load_mask(i)`` is False: the depth training may use."""
        return read_only(np.where(self.load_mask(i), self.load_depth(i), np.float32(0.0)))

    def load_labels(self, i: int) -> np.ndarray:
        """Label image ``i`` as (H, W) int32 ids (see ``ground_truth['labels']``)."""
        if self.frames[i].label_path is None:
            raise ValueError(f"scan {self.root} has no label images")
        return self.decoded.get("labels", i, lambda: self._read(i, self.frames[i].label_path, cv2.IMREAD_UNCHANGED,
                                                                "labels").astype(np.int32))

    def load_mask(self, i: int) -> np.ndarray:
        """(H, W) bool: True where pixel ``i`` supervises training (all True without a mask and a lens);
        False where a resampled frame's (``Frame.lens``) rays leave its own image."""
        if self.frames[i].mask_path is None and self.frames[i].lens is None:  # nothing to read, nothing kept
            return read_only(np.ones((self.intrinsics.height, self.intrinsics.width), dtype=bool))
        return self.decoded.get("mask", i, lambda: self._read_mask(i))

    def _read_mask(self, i: int) -> np.ndarray:
        frame = self.frames[i]
        if frame.mask_path is None:
            mask = np.ones((self.intrinsics.height, self.intrinsics.width), dtype=bool)
        else:
            mask = self._read(i, frame.mask_path, cv2.IMREAD_GRAYSCALE, "mask") > 0
        if frame.lens is not None:
            mask &= resampling_maps(frame.lens, self.intrinsics)[2]
        return mask

    def _read(self, i: int, path: Path, flags: int, what: str, interpolation: int = cv2.INTER_NEAREST,
              shrink: int = cv2.INTER_NEAREST, any_size: bool = False) -> np.ndarray:
        """Reads one file of frame ``i``, checks it decodes and has the scan's size (``_check_size``: resized
        with ``shrink``), and resamples it onto the scan's pinhole camera (``interpolation``) if the frame has
        its own lens."""
        if path.suffix == ".npy":
            try:
                img = np.load(path, allow_pickle=False)
                img = img.astype(np.float32) if np.issubdtype(img.dtype, np.floating) else img
            except (OSError, ValueError) as e:
                raise ValueError(f"cannot read {what} {path}: {e}") from e
            if img.ndim != 2:
                raise ValueError(f"{what} {path} holds an array of shape {img.shape}, not an (H, W) image")
        else:
            img = cv2.imread(str(path), flags | cv2.IMREAD_IGNORE_ORIENTATION)  # as stored, as nerfstudio reads it
            if img is None:
                raise ValueError(f"cannot read {what} {path}")
        img = self._check_size(img, path, shrink, any_size)
        lens = self.frames[i].lens
        return img if lens is None else resample(img, lens, self.intrinsics, interpolation)

    def validate_images(self, progress: bool = False, threads: int | None = None) -> None:
        """Reads every image, depth map and mask once (``threads`` frames at a time, default one per CPU
        up to 8; OpenCV decodes without the GIL) and fails with a clear message on a size mismatch."""
        def read_frame(i: int) -> None:
            self.load_image(i)
            if self.frames[i].depth_path is not None:
                self.load_depth(i)
            if self.frames[i].mask_path is not None:
                self.load_mask(i)

        pool = concurrent.futures.ThreadPoolExecutor(threads or min(8, os.cpu_count() or 1))
        try:  # results come in frame order: the first bad frame raises, and the frames not begun are dropped
            for _ in tqdm(pool.map(read_frame, range(len(self))), total=len(self), desc="checking scan",
                          disable=not progress, leave=False):
                pass
        finally:
            pool.shutdown(cancel_futures=True)

    def _check_size(self, img: np.ndarray, path: Path, shrink: int = cv2.INTER_NEAREST,
                    any_size: bool = False) -> np.ndarray:
        """``img`` if it has the scan's size; else resized to it (``shrink``; depth at the nearest pixel)
        when it is the full-size file of a downscaled scan, or, ``any_size`` (depth: phones' LiDAR maps are
        smaller than their photos), of the same aspect ratio, as nerfstudio does."""
        h, w = img.shape[:2]
        W, H = self.intrinsics.width, self.intrinsics.height
        if (w, h) == (W, H):
            return img
        full_size = self.downscale > 1 and (w // self.downscale, h // self.downscale) == (W, H)
        if full_size or (any_size and abs(w / h - W / H) <= 0.01 * W / H):
            return cv2.resize(img, (W, H), interpolation=shrink)
        scale = f" (1/{self.downscale} of the size transforms.json gives)" if self.downscale > 1 else ""
        raise ValueError(f"{path} is {w}x{h} but the scan's intrinsics say {W}x{H}{scale}"
                         + (" (depth may be smaller, with the same aspect ratio)" if any_size else ""))


def _downscale_factor(root: Path, first_frame: dict[str, Any], first_camera: dict[str, Any],
                      downscale: int | None) -> int:
    """``downscale`` checked, or by default nerfstudio's: halved while the long side is at least 1600 px
    and the next ``images_N`` folder holds the first frame's image."""
    if downscale is not None:
        if isinstance(downscale, bool) or not isinstance(downscale, (int, np.integer)) or downscale < 1:
            raise ValueError(f"downscale must be a whole number >= 1, not {downscale!r}")
        return int(downscale)
    if "w" not in first_camera or "h" not in first_camera or first_frame.get("file_path") is None:
        return 1  # the checks after say what is missing
    long_side, factor = max(int(first_camera["w"]), int(first_camera["h"])), 1
    name = Path(first_frame["file_path"]).name
    while long_side / factor >= MAX_AUTO_RESOLUTION and (
            root / f"{DOWNSCALED_FOLDERS['file_path']}{2 * factor}" / name).is_file():
        factor *= 2
    return factor


def _downscaled(camera: dict[str, Any], factor: int) -> dict[str, Any]:
    """nerfstudio keys of a camera read at 1/``factor`` of its size: size truncated, intrinsics scaled."""
    out = dict(camera)
    for key in ("w", "h"):
        if key in out:
            out[key] = int(out[key]) // factor
    for key in INTRINSIC_KEYS:
        if key in out:
            out[key] = float(out[key]) / factor
    return out


def _scan_intrinsics(shared: dict[str, Any], cameras: list[dict[str, Any]], lenses: list[Lens],
                     where: str) -> CameraIntrinsics:
    """The scan's one pinhole camera: the file's intrinsics, or (given only per frame) their median."""
    for i, camera in enumerate(cameras):
        if "w" not in camera or "h" not in camera:
            raise ValueError(f"{where} frame {i}: missing image size keys w, h (neither the frame nor the file "
                             "gives them)")
    if all(k in shared for k in INTRINSIC_KEYS):
        fx, fy, cx, cy = (float(shared[k]) for k in INTRINSIC_KEYS)
    else:
        fx, fy, cx, cy = np.median([[lens.fx, lens.fy, lens.cx, lens.cy] for lens in lenses], axis=0)
    return CameraIntrinsics(int(cameras[0]["w"]), int(cameras[0]["h"]), float(fx), float(fy), float(cx),
                            float(cy))


class ScanWriter:
    """Streams frames into a scan directory that appears only when complete.

    Use as a context manager; on an exception nothing is left at ``out``::

        with ScanWriter(out, intrinsics) as w:
            w.add_frame(rgb, X_WC, depth_m=depth, labels=labels)
            w.ground_truth = {...}
    """

    def __init__(self, out: str | Path, intrinsics: CameraIntrinsics, overwrite: bool = False) -> None:
        self.out = Path(out)
        self.intrinsics = intrinsics
        self.overwrite = overwrite
        self.ground_truth: dict[str, Any] | None = None
        self._frames: list[dict[str, Any]] = []
        self._ctx = None
        self._tmp: Path | None = None

    def __enter__(self) -> "ScanWriter":
        self._ctx = atomic_directory(self.out, overwrite=self.overwrite)
        self._tmp = self._ctx.__enter__()
        for sub in ("images", "depth", "labels", "masks"):
            (self._tmp / sub).mkdir()
        return self

    @property
    def staging_dir(self) -> Path:
        """The temporary directory being filled (renamed to ``out`` on success)."""
        assert self._tmp is not None, "use ScanWriter as a context manager"
        return self._tmp

    def add_frame(self, rgb: np.ndarray, X_WC: np.ndarray, depth_m: np.ndarray | None = None,
                  labels: np.ndarray | None = None, mask: np.ndarray | None = None) -> None:
        """Writes one view. ``rgb`` (H, W, 3) uint8, ``X_WC`` OpenCV camera-to-world,
        ``mask`` (H, W) bool, False where pixels are not of the static scene."""
        assert self._tmp is not None, "use ScanWriter as a context manager"
        h, w = rgb.shape[:2]
        if (w, h) != (self.intrinsics.width, self.intrinsics.height):
            raise ValueError(f"frame is {w}x{h}, intrinsics say {self.intrinsics.width}x{self.intrinsics.height}")
        if not is_rigid_transform(X_WC, tol=1e-3):
            raise ValueError("X_WC is not a finite rigid transform")
        name = f"frame_{len(self._frames):05d}.png"
        entry: dict[str, Any] = {"file_path": f"images/{name}",
                                 "transform_matrix": opencv_to_opengl(X_WC).tolist()}
        cv2.imwrite(str(self._tmp / "images" / name),
                    cv2.cvtColor(np.ascontiguousarray(rgb[..., :3]), cv2.COLOR_RGB2BGR))
        if depth_m is not None:
            d = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
            d_mm = np.clip(np.round(d / DEPTH_SCALE), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(self._tmp / "depth" / name), d_mm)
            entry["depth_file_path"] = f"depth/{name}"
        if labels is not None:
            cv2.imwrite(str(self._tmp / "labels" / name), np.asarray(labels).astype(np.uint16))
            entry["label_file_path"] = f"labels/{name}"
        if mask is not None:
            if np.shape(mask) != (h, w):
                raise ValueError(f"mask is {np.shape(mask)}, the frame is {(h, w)}")
            mask_png = np.where(np.asarray(mask, dtype=bool), 255, 0).astype(np.uint8)
            cv2.imwrite(str(self._tmp / "masks" / name), mask_png)
            entry["mask_path"] = f"masks/{name}"
        self._frames.append(entry)

    def __exit__(self, exc_type, exc, tb) -> bool:
        assert self._ctx is not None and self._tmp is not None
        if exc_type is None:
            try:
                if not self._frames:
                    raise ValueError("a scan needs at least one frame")
                intr = self.intrinsics
                atomic_write_json(self._tmp / TRANSFORMS, {
                    "f3rm_drake_version": FORMAT_VERSION,
                    "camera_model": "OPENCV",
                    "w": intr.width, "h": intr.height,
                    "fl_x": intr.fx, "fl_y": intr.fy, "cx": intr.cx, "cy": intr.cy,
                    "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
                    "depth_unit_scale_factor": DEPTH_SCALE,
                    "world_from_nerf": np.eye(4).tolist(),
                    "frames": self._frames,
                })
                if self.ground_truth is not None:
                    atomic_write_json(self._tmp / GROUND_TRUTH, self.ground_truth)
            except BaseException as e:
                self._ctx.__exit__(type(e), e, e.__traceback__)
                raise
        return bool(self._ctx.__exit__(exc_type, exc, tb))
