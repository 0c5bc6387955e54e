"""``f3rm-drake view``: a Meshcat page of a trained field (RGB, feature PCA, text similarity) or of a scan
(its points, cameras and the field's box, to check a real scan's world frame)."""

from __future__ import annotations

import argparse
from pathlib import Path

from f3rm_drake.commands import add_downscale_argument


def add_arguments(parser: argparse.ArgumentParser) -> None:
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--scene", type=Path, help="scene directory (from `f3rm-drake train`): the field's surface "
                                                 "points coloured by RGB, by a PCA of the features and, with "
                                                 "--query, by similarity to the text")
    what.add_argument("--scan", type=Path, help="scan directory with depth or a point cloud (ply_file_path): its "
                                                "points, cameras and the field's box")
    parser.add_argument("--html", required=True, type=Path, help="HTML file to write")
    parser.add_argument("--query", default=None, help="text query for a similarity heatmap (teachers with text)")
    add_downscale_argument(parser)
    parser.add_argument("--voxel", type=float, default=0.0075, help="point spacing (m)")
    parser.add_argument("--device", default="cpu", help="torch device")


def _scan_page(args: argparse.Namespace) -> int:
    """The scan's depth points (uncropped: a wrong world frame shows), or without depth its point cloud,
    cameras and field box in W."""
    import numpy as np

    from f3rm_drake.data.scan import ScanDataset
    from f3rm_drake.fields.training import field_bounds
    from f3rm_drake.systems.meshcat_view import (
        fuse_points,
        show_scan_in_meshcat,
        view_points,
        workspace_meshcat,
        write_page,
    )

    if args.query:
        raise ValueError("--query needs --scene (a trained field), not --scan")
    ds = ScanDataset.load(args.scan, cache_mb=0, downscale=args.downscale)  # each file is read once
    if ds.has_depth:
        views = [view_points(ds.load_image(i), ds.load_masked_depth(i), ds.poses[i], ds.intrinsics, crop=False)
                 for i in range(len(ds))]
        xyz, rgb = fuse_points([v[0] for v in views], [v[1] for v in views], voxel=args.voxel)
        source = f"the depth of {len(ds)} views"
    elif ds.point_cloud is not None:
        xyz, rgb = ds.point_cloud.load()
        rgb = np.full((len(xyz), 3), 200, np.uint8) if rgb is None else rgb
        source = str(ds.point_cloud.path)
    else:
        raise ValueError(f"scan {args.scan} has neither depth for every frame nor a point cloud (ply_file_path): "
                         "--scan shows its points")
    meshcat = workspace_meshcat()
    show_scan_in_meshcat(meshcat, ds.poses, ds.intrinsics, xyz, rgb, field_bounds(ds))
    write_page(meshcat, args.html)
    print(f"{len(xyz)} points from {source}; page written to {args.html} (scan/box: the field's box in W; "
          "the grid is the table plane z = 0)")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.scan is not None:
        return _scan_page(args)
    from f3rm_drake.fields import load_field
    from f3rm_drake.fields.visualize import batched, heatmap_colors, pca_colors, similarity, surface_points

    field = load_field(args.scene, args.device)
    text_encoder = None
    if args.query:  # fail on a teacher without text before the slow part
        from f3rm_drake.teachers import get_text_encoder

        text_encoder = get_text_encoder(field.teacher, device=args.device)
    pts = surface_points(field, args.voxel)
    if len(pts) == 0:
        raise ValueError(f"the field in {args.scene} has no surface points (alpha >= 0.5) inside its bounds")
    from f3rm_drake.systems.meshcat_view import set_point_cloud, workspace_meshcat, write_page

    meshcat = workspace_meshcat()
    xyz = pts.cpu().numpy().astype(float)
    set_point_cloud(meshcat, "field/rgb", xyz, batched(field.color, pts).cpu().numpy(), args.voxel)
    feats = batched(field.feature, pts)
    set_point_cloud(meshcat, "field/feature_pca", xyz, pca_colors(feats), args.voxel)
    meshcat.SetProperty("field/feature_pca", "visible", False)
    if text_encoder is not None:
        q = text_encoder([args.query])[0]
        set_point_cloud(meshcat, "field/similarity", xyz, heatmap_colors(similarity(feats, q)), args.voxel)
        meshcat.SetProperty("field/rgb", "visible", False)
    write_page(meshcat, args.html)
    print(f"{len(xyz)} points; page written to {args.html} (toggle field/rgb, feature_pca"
          f"{', similarity' if text_encoder else ''} in the Meshcat controls)")
    return 0
