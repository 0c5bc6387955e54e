"""Registration of a scan's depth views: camera poses refined by ICP and a pose graph (Open3D).

Each view's depth, cropped to a box (the field's bounds), becomes a point cloud
in its camera frame. Neighbouring views (consecutive ones, and each view's
``neighbours`` nearest camera centres) are aligned pairwise by point-to-plane
ICP with Tukey's robust loss from their written relative pose, coarse to fine
(an alignment that moves them implausibly far has diverged and is dropped); the pairwise motions are
the edges of an Open3D ``PoseGraph`` whose global optimisation (Levenberg-
Marquardt, loop closures prunable) makes them consistent. A pose graph has no
world frame of its own: the result is placed by the rigid motion that best maps
the scene points of all views, placed by the refined poses, onto the same points
placed by the written ones (least squares): the written poses fix where the scene
is on average, registration removes their per-view error.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from tqdm import tqdm

from f3rm_drake.data.scan import ScanDataset, backproject_depth
from f3rm_drake.frames import rotation_angle_deg

#: (deg, m): a pairwise alignment that moves two views further from their written relative pose
#: than this has diverged and is not an edge (registration corrects calibration error, not wrong poses).
MAX_EDGE_CORRECTION = (10.0, 0.1)


@dataclasses.dataclass
class RegistrationConfig:
    """Settings of :func:`register_views`."""

    voxel_size: float = 0.004  # each view's points are downsampled to this grid (m)
    neighbours: int = 3  # loop-closure edges per view, to the views with the nearest camera centres
    margin: float = 0.02  # points are kept inside the box grown by this (m)
    min_fitness: float = 0.3  # a pairwise alignment matching fewer of its points is not an edge
    max_iterations: int = 30  # ICP iterations per scale


def rigid_fit(p_src: np.ndarray, p_dst: np.ndarray) -> np.ndarray:
    """The 4x4 rigid motion that best maps points ``p_src`` (N, 3) onto ``p_dst`` (least squares, Kabsch)."""
    c_src, c_dst = p_src.mean(0), p_dst.mean(0)
    U, _, Vt = np.linalg.svd((p_src - c_src).T @ (p_dst - c_dst))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    T = np.eye(4)
    T[:3, :3] = Vt.T @ D @ U.T
    T[:3, 3] = c_dst - T[:3, :3] @ c_src
    return T


def _view_cloud(dataset: ScanDataset, i: int, box: np.ndarray, voxel: float):
    import open3d as o3d

    depth = dataset.load_masked_depth(i)
    p_C, _ = backproject_depth(depth, dataset.intrinsics, np.eye(4))
    X_WC = dataset.frames[i].X_WC
    p_W = p_C @ X_WC[:3, :3].T + X_WC[:3, 3]
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p_C[np.all((p_W >= box[0]) & (p_W <= box[1]), 1)]))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=30))
    cloud.orient_normals_towards_camera_location(np.zeros(3))
    return cloud


def _scene_gauge(points_C: list[np.ndarray], refined: np.ndarray, written: np.ndarray, linked: np.ndarray,
                 per_view: int = 256) -> np.ndarray:
    """The rigid motion that best maps the scene points of the linked views, placed by the refined
    poses, onto the same points placed by the written ones (least squares)."""
    src, dst = [], []
    for p, X_r, X_w, ok in zip(points_C, refined, written, linked):
        if ok and len(p):
            p = p[:: max(1, len(p) // per_view)]
            src.append(p @ X_r[:3, :3].T + X_r[:3, 3])
            dst.append(p @ X_w[:3, :3].T + X_w[:3, 3])
    return rigid_fit(np.concatenate(src), np.concatenate(dst))


def view_pairs(X_WC: np.ndarray, neighbours: int) -> list[tuple[int, int]]:
    """Edges of the pose graph over views (indices into ``X_WC``): consecutive views and each view's
    ``neighbours`` nearest camera centres, as sorted pairs."""
    centres = X_WC[:, :3, 3]
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    pairs = {(a, a + 1) for a in range(len(X_WC) - 1)}
    for a in range(len(X_WC)):
        pairs |= {(min(a, int(b)), max(a, int(b))) for b in np.argsort(dist[a])[1:neighbours + 1]}
    return sorted(pairs)


def register_views(dataset: ScanDataset, box: np.ndarray, config: RegistrationConfig | None = None,
                   progress: bool = False) -> dict[int, np.ndarray]:
    """Refined camera-to-world poses (frame index -> 4x4) of every view of a scan with depth (see module doc).

    ``box``: (2, 3) world box whose points are registered (the scene, not the far background).
    A view no accepted edge reaches keeps its written pose.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    cfg = config or RegistrationConfig()
    if not dataset.has_depth:
        raise ValueError(f"registering the views needs depth images; scan {dataset.root} has none for some frames")
    if len(dataset) < 2:
        raise ValueError(f"registering the views needs at least 2 frames, got {len(dataset)}")
    grown = np.asarray(box, dtype=float) + [[-cfg.margin], [cfg.margin]]
    written = dataset.poses
    clouds = [_view_cloud(dataset, i, grown, cfg.voxel_size)
              for i in tqdm(range(len(dataset)), desc="registration: views", disable=not progress, leave=False)]
    graph = reg.PoseGraph()
    for X in written:
        graph.nodes.append(reg.PoseGraphNode(X))
    linked = np.zeros(len(dataset), dtype=bool)
    v = cfg.voxel_size
    for a, b in tqdm(view_pairs(written, cfg.neighbours), desc="registration: pairs", disable=not progress,
                     leave=False):
        if len(clouds[a].points) < 3 or len(clouds[b].points) < 3:
            continue
        T_written = np.linalg.inv(written[b]) @ written[a]  # camera a -> camera b, as written
        T = T_written
        for corr in (8 * v, 4 * v, 2 * v):
            # Tukey's loss: without it a view pair dominated by the table plane can slide off by metres
            fit = reg.registration_icp(clouds[a], clouds[b], corr, T,
                                       reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=corr / 2)),
                                       reg.ICPConvergenceCriteria(max_iteration=cfg.max_iterations))
            T = fit.transformation
        moved = np.linalg.inv(T_written) @ T
        if fit.fitness < cfg.min_fitness or rotation_angle_deg(moved[:3, :3], np.eye(3)) > MAX_EDGE_CORRECTION[0] \
                or np.linalg.norm(moved[:3, 3]) > MAX_EDGE_CORRECTION[1]:  # too few matches, or ICP diverged
            continue
        info = reg.get_information_matrix_from_point_clouds(clouds[a], clouds[b], 2 * v, T)
        graph.edges.append(reg.PoseGraphEdge(a, b, T, info, uncertain=b != a + 1))
        linked[[a, b]] = True
    if not linked.any():
        raise RuntimeError(f"no two views of scan {dataset.root} could be aligned (ICP fitness below "
                           f"{cfg.min_fitness}, or a correction beyond {MAX_EDGE_CORRECTION[0]} deg / "
                           f"{MAX_EDGE_CORRECTION[1]} m); are the depth images and poses of one scene?")
    option = reg.GlobalOptimizationOption(max_correspondence_distance=2 * v, edge_prune_threshold=0.25,
                                          reference_node=int(np.flatnonzero(linked)[0]))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    refined = np.stack([np.asarray(node.pose) for node in graph.nodes])
    gauge = _scene_gauge([np.asarray(c.points) for c in clouds], refined, written, linked)
    refined = np.where(linked[:, None, None], gauge @ refined, written)
    return dict(enumerate(refined))
