"""A world frame for a real scan whose poses are in a frame of their own (a phone's, COLMAP's).

Fields, grasps and their workspace live in the robot base frame W: z up, the table top at
z = 0, the workspace x 0.1..0.8, y -0.4..0.4 m. ``table_frame`` puts a scan there from its
points: all views' depth points, or for a scan without depth its point cloud (nerfstudio's
``ply_file_path``, e.g. COLMAP's sparse points). Their dominant plane (Open3D RANSAC) is the table, its normal
towards the cameras is z; the objects (points 1-35 cm above it, near their median) have their
centroid placed at the workspace's centre; x points from them towards the mean camera, along
the table (the Drake scans look back at the robot from the far side, +x), or along the scan's
own x where the cameras are centred above the objects. ``write_world_from_nerf`` records the
result in ``transforms.json`` (``world_from_nerf``), composed with what is there.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from f3rm_drake.data.scan import TRANSFORMS, ScanDataset, backproject_depth
from f3rm_drake.frames import WORKSPACE_MAX, WORKSPACE_MIN, similarity_scale
from f3rm_drake.io import atomic_write_json, read_json

#: (m) points this far above the table plane, and no further, can be objects
OBJECT_HEIGHTS = (0.01, 0.35)
#: (m) objects lie within this horizontal distance of their median
OBJECT_RADIUS = 0.5


@dataclasses.dataclass
class TableFrame:
    """``world_from_scan``: the 4x4 similarity from the scan's current world to W (``scale`` metres per
    unit of its poses); how well the table plane fits; where the objects and cameras are in W."""

    world_from_scan: np.ndarray
    scale: float
    plane_inlier_fraction: float
    plane_rms_m: float
    object_points: int
    camera_heights_m: tuple[float, float]  # min, max above the table

    def summary(self) -> str:
        return (f"table plane: {100 * self.plane_inlier_fraction:.0f} % of the points within 1 cm "
                f"(RMS {1000 * self.plane_rms_m:.1f} mm); {self.object_points} object points; cameras "
                f"{self.camera_heights_m[0]:.2f}-{self.camera_heights_m[1]:.2f} m above the table")


def table_frame(dataset: ScanDataset, scale: float = 1.0, stride: int = 4, voxel: float = 0.005,
                seed: int = 0) -> TableFrame:
    """The frame W of ``dataset`` from its depth points, or without depth from its point cloud (see the
    module docstring); ``scale``: metres per unit of its poses (and of its point cloud; depth is metric
    through ``depth_unit_scale_factor``)."""
    import open3d as o3d

    if not scale > 0:
        raise ValueError(f"scale must be positive (metres per unit of the poses), got {scale}")
    centres = np.stack([f.X_WC[:3, 3] for f in dataset.frames]) * scale
    points = o3d.utility.Vector3dVector(scene_points(dataset, scale, stride))
    cloud = o3d.geometry.PointCloud(points).voxel_down_sample(voxel)
    pts = np.asarray(cloud.points)
    if len(pts) < 100:
        raise ValueError(f"scan {dataset.root} has only {len(pts)} points (after masks, {1000 * voxel:g} mm apart): "
                         "too few for a table")
    o3d.utility.random.seed(seed)
    plane, inliers = cloud.segment_plane(0.01, 3, 1000)
    n, d = np.asarray(plane[:3], dtype=float), float(plane[3])
    norm = np.linalg.norm(n)
    n, d = n / norm, d / norm
    if np.median(centres @ n + d) < 0:  # the normal towards the cameras
        n, d = -n, -d
    height = pts @ n + d
    above = pts[(height > OBJECT_HEIGHTS[0]) & (height < OBJECT_HEIGHTS[1])]
    if len(above) > 0:
        offsets = above - np.median(above, 0)
        above = above[np.linalg.norm(offsets - np.outer(offsets @ n, n), axis=1) < OBJECT_RADIUS]  # horizontally
    if len(above) < 20:
        raise ValueError(f"no objects stand on the table plane found in scan {dataset.root} ({len(above)} points "
                         f"{100 * OBJECT_HEIGHTS[0]:.0f}-{100 * OBJECT_HEIGHTS[1]:.0f} cm above it)")
    centre = above.mean(0)
    centre -= (centre @ n + d) * n  # on the table
    x = np.mean(centres, 0) - centre
    x -= (x @ n) * n
    if np.linalg.norm(x) < 0.05:  # cameras centred above the objects: the scan's own x (or y) along the table
        x = next(a - (a @ n) * n for a in np.eye(3) if np.linalg.norm(a - (a @ n) * n) > 0.5)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(n, x), n])  # rows: W's axes in the scan's (metric) frame
    workspace_centre = np.r_[(WORKSPACE_MIN[:2] + WORKSPACE_MAX[:2]) / 2, 0.0]
    T = np.eye(4)
    T[:3, :3] = scale * R
    T[:3, 3] = workspace_centre - R @ centre
    heights = centres @ n + d
    return TableFrame(T, scale, len(inliers) / len(pts), float(np.sqrt(np.mean(height[inliers] ** 2))), len(above),
                      (float(heights.min()), float(heights.max())))


def scene_points(dataset: ScanDataset, scale: float = 1.0, stride: int = 4) -> np.ndarray:
    """(N, 3) points of the scene in W, in metres at ``scale`` metres per unit of the poses: every
    ``stride``-th unmasked depth pixel of every view, or for a scan without depth its point cloud."""
    if dataset.has_depth:
        pts = []
        for i, frame in enumerate(dataset.frames):
            X_WC = frame.X_WC.copy()
            X_WC[:3, 3] *= scale
            pts.append(backproject_depth(dataset.load_masked_depth(i), dataset.intrinsics, X_WC, stride)[0])
        return np.concatenate(pts)
    if dataset.point_cloud is None:
        raise ValueError(f"scan {dataset.root} has neither depth for every frame nor a point cloud (nerfstudio's "
                         "ply_file_path, e.g. COLMAP's sparse_pc.ply): no points to find the table in")
    return dataset.point_cloud.load()[0] * scale


def pose_scale(dataset: ScanDataset, stride: int = 8, pairs: int = 12) -> float:
    """Metres per unit of the scan's poses, from its (metric) depth: the scale at which each view's depth
    points, moved into its nearest camera's view, land where that view's depth says (the median depth
    disagreement, minimised over a log-spaced search, then refined by golden sections)."""
    if not dataset.has_depth:
        raise ValueError(f"scan {dataset.root} has no depth for some frames: the pose scale is found from depth")
    intr, poses = dataset.intrinsics, dataset.poses
    centres = poses[:, :3, 3]
    order = np.argsort(np.linalg.norm(centres[:, None] - centres[None], axis=-1), axis=1)  # scale-free
    views = np.linspace(0, len(dataset) - 1, min(pairs, len(dataset))).round().astype(int)
    depth = {i: dataset.load_masked_depth(i) for i in set(views) | set(order[views, 1])}
    clouds = {i: backproject_depth(depth[i], intr, np.eye(4), stride)[0] for i in views}

    def disagreement(scale: float) -> float:
        errors = []
        for i in views:
            j = order[i, 1]
            X_ji = np.linalg.inv(poses[j]) @ poses[i]
            p = clouds[i] @ X_ji[:3, :3].T + scale * X_ji[:3, 3]
            z = np.maximum(p[:, 2], 1e-9)
            u, v = intr.fx * p[:, 0] / z + intr.cx, intr.fy * p[:, 1] / z + intr.cy
            seen = (p[:, 2] > 0) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
            rows, cols = intr.pixel_index(u[seen], v[seen])
            d = depth[j][rows, cols]
            if seen.sum() < 0.3 * len(p):  # mostly out of view: no evidence for this scale
                return np.inf
            errors.append(np.abs(d - p[seen, 2])[d > 0])
        return float(np.median(np.concatenate(errors))) if errors else np.inf

    logs = np.linspace(-3, 3, 61)  # 1 mm .. 1 km per unit
    costs = [disagreement(10 ** x) for x in logs]
    finite = [c for c in costs if np.isfinite(c)]
    if not finite:
        raise ValueError(f"no pose scale makes the views of scan {dataset.root} agree with their depth")
    if max(finite) - min(finite) < 1e-6:
        raise ValueError(f"the views of scan {dataset.root} are too close together to tell the scale of its poses")
    lo, hi = logs[max(np.argmin(costs) - 1, 0)], logs[min(np.argmin(costs) + 1, len(logs) - 1)]
    golden = (np.sqrt(5) - 1) / 2
    a, b = hi - golden * (hi - lo), lo + golden * (hi - lo)
    cost_a, cost_b = disagreement(10 ** a), disagreement(10 ** b)
    for _ in range(30):  # one new point a step: the kept inner point is the next interval's other one
        if cost_a <= cost_b:
            hi, b, cost_b = b, a, cost_a
            a = hi - golden * (hi - lo)
            cost_a = disagreement(10 ** a)
        else:
            lo, a, cost_a = a, b, cost_b
            b = lo + golden * (hi - lo)
            cost_b = disagreement(10 ** b)
    return float(10 ** ((lo + hi) / 2))


def write_world_from_nerf(scan_dir: str | Path, world_from_scan: np.ndarray) -> np.ndarray:
    """Composes ``world_from_scan`` onto the scan's ``world_from_nerf`` in ``transforms.json`` (rewritten
    atomically, every other key kept); returns the new ``world_from_nerf``."""
    path = Path(scan_dir) / TRANSFORMS
    meta = read_json(path, "scan transforms file")
    new = np.asarray(world_from_scan, dtype=float) @ np.asarray(meta.get("world_from_nerf", np.eye(4)), dtype=float)
    if similarity_scale(new) is None:
        raise ValueError(f"world_from_scan is not a similarity transform: {world_from_scan}")
    meta["world_from_nerf"] = new.tolist()
    atomic_write_json(path, meta)
    return new
