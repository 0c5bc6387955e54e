"""Simulated scans made to look like a real camera's: the real-scan path, tried without one.

``as_real_scan`` copies a scan as a camera with a lens would have taken it (``camera_model`` and
the nerfstudio keys of ``lens_values``, for every frame or the whole file), its poses in a world
of their own (``nerf_from_world``, a rigid or similarity transform: a phone's or COLMAP's frame)
with no ``world_from_nerf``; optionally without depth and with a point cloud instead (``ply_file_path``,
as COLMAP's sparse points reach nerfstudio). Reading it back (``ScanDataset.load``) resamples the frames
onto the original pinhole camera, and ``alignment.table_frame`` finds its table again. The simulation's
ground truth is kept (the ``sim-oracle`` teacher reads its labels; its ``true_X_WC`` stay in W).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

from f3rm_drake.data.camera import CameraIntrinsics
from f3rm_drake.data.lens import Lens, opencv_matrix
from f3rm_drake.data.scan import FEATURES_DIR, TRANSFORMS, ScanDataset, backproject_depth
from f3rm_drake.frames import opencv_to_opengl, similarity_scale
from f3rm_drake.io import atomic_directory, atomic_write_json

#: (transforms.json key, interpolation) of the files a lens resamples
_FILES = (("file_path", cv2.INTER_LINEAR), ("depth_file_path", cv2.INTER_NEAREST),
          ("label_file_path", cv2.INTER_NEAREST), ("mask_path", cv2.INTER_NEAREST))
#: the point cloud's file name, as ``ns-process-data`` names COLMAP's sparse points
POINT_CLOUD_FILE = "sparse_pc.ply"


def lens_source_maps(lens: Lens, intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of ``lens``'s image: where its ray meets the pinhole camera ``intrinsics``'s
    image (float32 (H, W) maps for ``cv2.remap``, OpenCV pixel centres): the inverse of
    ``lens.resampling_maps``, by OpenCV's iterative ``undistortPoints``."""
    v, u = np.mgrid[0:intrinsics.height, 0:intrinsics.width].astype(np.float64)
    pixels = np.stack([u, v], -1).reshape(-1, 1, 2)
    K_lens, K_pin = opencv_matrix(lens.matrix()), opencv_matrix(intrinsics.K)
    k1, k2, k3, k4, p1, p2 = lens.distortion
    if lens.fisheye:
        src = cv2.fisheye.undistortPoints(pixels, K_lens, np.array([k1, k2, k3, k4]), P=K_pin)
    else:
        src = cv2.undistortPoints(pixels, K_lens, np.array([k1, k2, p1, p2, k3]), P=K_pin)
    src = src.reshape(intrinsics.height, intrinsics.width, 2).astype(np.float32)
    return src[..., 0], src[..., 1]


def as_real_scan(scan_dir: str | Path, out: str | Path, model: str = "OPENCV",
                 lens_values: Mapping[str, float] | None = None, per_frame: bool = True,
                 nerf_from_world: np.ndarray | None = None, depth: bool = True, point_cloud: int = 0,
                 seed: int = 0, overwrite: bool = False) -> Path:
    """A copy of the pinhole scan ``scan_dir`` at ``out`` (written atomically; teacher caches left out)
    taken through the lens of ``model`` and ``lens_values`` (nerfstudio keys ``fl_x``... ``p2``;
    None: the scan's own camera, no lens) given per frame (``per_frame``, the pinhole kept for the file)
    or for the file, its poses moved into the world ``nerf_from_world`` (None: left in W). ``depth``:
    keep the depth files; ``point_cloud``: write that many of the depth's points (drawn with ``seed``,
    coloured) as ``sparse_pc.ply`` in the poses' world, named by ``ply_file_path``."""
    scan_dir, out = Path(scan_dir), Path(out)
    dataset = ScanDataset.load(scan_dir)
    if any(f.lens is not None for f in dataset.frames):
        raise ValueError(f"scan {scan_dir} already has frames with their own lens; start from a pinhole scan")
    meta: dict[str, Any] = json.loads((scan_dir / TRANSFORMS).read_text())
    S = np.eye(4) if nerf_from_world is None else np.asarray(nerf_from_world, dtype=float)
    scale = similarity_scale(S)
    if scale is None:
        raise ValueError("nerf_from_world must be a 4x4 rigid or similarity transform")
    with atomic_directory(out, overwrite=overwrite) as tmp:
        shutil.copytree(scan_dir, tmp, dirs_exist_ok=True, ignore=shutil.ignore_patterns(FEATURES_DIR))
        if lens_values is not None:
            lens = Lens.from_json(model, lens_values, "lens_values")
            maps = lens_source_maps(lens, dataset.intrinsics)
            for fr in meta["frames"]:
                for key, interpolation in _FILES:
                    if fr.get(key):
                        img = cv2.imread(str(scan_dir / fr[key]), cv2.IMREAD_UNCHANGED)
                        if img is None:
                            raise ValueError(f"as_real_scan reads image files; cannot read {scan_dir / fr[key]}")
                        cv2.imwrite(str(tmp / fr[key]), cv2.remap(img, *maps, interpolation,
                                                                  borderMode=cv2.BORDER_CONSTANT))
                if per_frame:
                    fr.update(lens_values)
            meta["camera_model"] = model
            if not per_frame:
                meta.update(lens_values)
        for fr, frame in zip(meta["frames"], dataset.frames):  # from the poses in W
            M = S @ opencv_to_opengl(frame.X_WC)
            M[:3, :3] /= scale  # a rigid camera pose, its position in the new world's units
            fr["transform_matrix"] = M.tolist()
        meta.pop("world_from_nerf", None)
        if point_cloud > 0:
            _write_point_cloud(dataset, tmp / POINT_CLOUD_FILE, S, point_cloud, seed)
            meta["ply_file_path"] = POINT_CLOUD_FILE
        if not depth:
            for fr in meta["frames"]:
                if fr.get("depth_file_path"):
                    (tmp / fr.pop("depth_file_path")).unlink()
        atomic_write_json(tmp / TRANSFORMS, meta)
    return out


def _write_point_cloud(dataset: ScanDataset, path: Path, nerf_from_world: np.ndarray, n: int, seed: int) -> None:
    """``n`` random unmasked depth points of ``dataset`` (in W) with their colours, written in the world
    ``nerf_from_world`` (Open3D's PLY)."""
    import open3d as o3d

    points, colors = [], []
    for i, frame in enumerate(dataset.frames):
        p, uv = backproject_depth(dataset.load_masked_depth(i), dataset.intrinsics, frame.X_WC)
        points.append(p)
        colors.append(dataset.load_image(i)[uv[:, 1], uv[:, 0]])
    points, colors = np.concatenate(points), np.concatenate(colors)
    pick = np.random.default_rng(seed).choice(len(points), size=min(n, len(points)), replace=False)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        points[pick] @ nerf_from_world[:3, :3].T + nerf_from_world[:3, 3]))
    cloud.colors = o3d.utility.Vector3dVector(colors[pick] / 255.0)
    if not o3d.io.write_point_cloud(str(path), cloud):
        raise OSError(f"could not write the point cloud {path}")
