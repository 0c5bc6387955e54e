"""The project's Meshcat pages: a Meshcat framed on the workspace, its static page, point clouds and scans.

Every page (scan ``--html``, ``f3rm-drake view``, grasp pages, execution recordings, the demo editor) opens
with its camera on the workspace (``frames.WORKSPACE_MIN/MAX``), seen from in front of the table with the
robot behind it: :func:`workspace_meshcat` makes such a Meshcat, :func:`frame_workspace` frames a given one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, MeshcatParams, Rgba
from pydrake.perception import BaseField, Fields, PointCloud

from f3rm_drake.data.scan import CameraIntrinsics, backproject_depth
from f3rm_drake.frames import WORKSPACE_MAX, WORKSPACE_MIN
from f3rm_drake.io import atomic_write_bytes

#: Vertical field of view of Meshcat's default perspective camera (degrees).
MESHCAT_FOV_DEG = 75.0
#: Share of the field of view the framed box's enclosing sphere spans.
FRAME_FILL = 0.8
#: Direction from the workspace centre to the camera in W: in front of the table (+x), to its right (-y),
#: above it, so the robot stands behind the objects.
CAMERA_DIRECTION = np.array([1.0, -0.6, 0.9])


def workspace_camera_pose(lo: np.ndarray = WORKSPACE_MIN,
                          hi: np.ndarray = WORKSPACE_MAX) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, target) in W framing the box ``lo``..``hi``: the camera looks at the box's centre
    along ``-CAMERA_DIRECTION`` from the distance at which the box's enclosing sphere spans ``FRAME_FILL`` of
    Meshcat's vertical field of view (Meshcat's ``SetCameraPose`` takes both in Drake's z-up W)."""
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    target = (lo + hi) / 2
    distance = np.linalg.norm(hi - lo) / 2 / np.sin(np.radians(FRAME_FILL * MESHCAT_FOV_DEG) / 2)
    return target + distance * CAMERA_DIRECTION / np.linalg.norm(CAMERA_DIRECTION), target


def frame_workspace(meshcat: Meshcat) -> None:
    """Points ``meshcat``'s camera at the workspace (:func:`workspace_camera_pose`)."""
    camera, target = workspace_camera_pose()
    meshcat.SetCameraPose(camera, target)


def workspace_meshcat() -> Meshcat:
    """A Meshcat on a free localhost port, its camera framed on the workspace."""
    meshcat = Meshcat(MeshcatParams(host="localhost", port=0))
    frame_workspace(meshcat)
    return meshcat


def write_page(meshcat: Meshcat, path: str | Path) -> None:
    """Writes ``meshcat``'s self-contained page (``StaticHtml()``) to ``path``, atomically."""
    atomic_write_bytes(path, meshcat.StaticHtml().encode())


def set_point_cloud(meshcat: Meshcat, path: str, xyz: np.ndarray, rgb: np.ndarray, point_size: float) -> None:
    """Draws points ``xyz`` (N, 3) at ``path``, coloured ``rgb`` (N, 3): uint8, or floats in [0, 1]."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        rgb = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    cloud = PointCloud(len(xyz), Fields(BaseField.kXYZs | BaseField.kRGBs))
    cloud.mutable_xyzs()[:] = xyz.T
    cloud.mutable_rgbs()[:] = rgb.T
    meshcat.SetObject(path, cloud, point_size=point_size)


def view_points(rgb: np.ndarray, depth: np.ndarray, X_WC: np.ndarray, intrinsics: CameraIntrinsics,
                max_points: int = 20000, crop: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """About ``max_points`` coloured world points (xyz (M, 3), rgb (M, 3) uint8) from one view's image
    ``rgb`` and ``depth`` (metres) seen from ``X_WC``, cropped to the workspace +- 10 cm (unless not ``crop``)."""
    stride = max(1, int(np.ceil(np.sqrt(intrinsics.width * intrinsics.height / max_points))))
    pts, uv = backproject_depth(depth, intrinsics, X_WC, stride)
    keep = np.all((pts >= WORKSPACE_MIN - 0.1) & (pts <= WORKSPACE_MAX + 0.1), axis=1) if crop else \
        np.ones(len(pts), dtype=bool)
    return pts[keep], rgb[uv[keep, 1], uv[keep, 0]]


def fuse_points(xyz: list[np.ndarray], rgb: list[np.ndarray], voxel: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """One point cloud from per-view points, voxel-downsampled with open3d."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(xyz)))
    cloud.colors = o3d.utility.Vector3dVector(np.concatenate(rgb) / 255.0)
    cloud = cloud.voxel_down_sample(voxel)
    return np.asarray(cloud.points), np.round(np.asarray(cloud.colors) * 255).astype(np.uint8)


def show_scan_in_meshcat(meshcat: Meshcat, X_WC: np.ndarray, intrinsics: CameraIntrinsics,
                         xyz: np.ndarray, rgb: np.ndarray, box: np.ndarray, frustum_depth: float = 0.06) -> None:
    """Draws the camera frustums (``scan/cameras``), the fused point cloud (``scan/point_cloud``) and the
    (2, 3) ``box`` (``scan/box``: the workspace or the field's box, where the scene should be)."""
    lo, hi = np.asarray(box, dtype=float)
    corners = np.array([[(hi if c >> k & 1 else lo)[k] for k in range(3)] for c in range(8)])
    edges = [(a, b) for a in range(8) for b in range(8) if a < b and bin(a ^ b).count("1") == 1]
    meshcat.SetLineSegments("scan/box", corners[[a for a, _ in edges]].T, corners[[b for _, b in edges]].T, 2.0,
                            Rgba(0.1, 0.4, 0.9, 1))
    w, h = intrinsics.width, intrinsics.height
    corners_px = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=float)
    corners_C = np.stack([(corners_px[:, 0] - intrinsics.cx) / intrinsics.fx,
                          (corners_px[:, 1] - intrinsics.cy) / intrinsics.fy, np.ones(4)], axis=1) * frustum_depth
    starts, ends = [], []
    for X in X_WC:
        corners = corners_C @ X[:3, :3].T + X[:3, 3]
        for k in range(4):
            starts += [X[:3, 3], corners[k]]
            ends += [corners[k], corners[(k + 1) % 4]]
    meshcat.SetLineSegments("scan/cameras", np.array(starts).T, np.array(ends).T, 2.0, Rgba(0.9, 0.2, 0.1, 1))
    set_point_cloud(meshcat, "scan/point_cloud", xyz, rgb, 0.004)
