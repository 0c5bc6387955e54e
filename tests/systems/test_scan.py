"""Selfie-stick scan: poses vs depth, coverage, determinism, modes, noise, bad input, format."""

from __future__ import annotations

import base64
import re
import struct

import cv2
import numpy as np
import pytest

from f3rm_drake import cli
from f3rm_drake.data.scan import CACHE_MB_ENV, ScanDataset, backproject_depth
from f3rm_drake.scan_path import ScanPathConfig, d415_intrinsics, helical_scan_poses, look_at
from f3rm_drake.frames import WORKSPACE_MAX, WORKSPACE_MIN
from f3rm_drake.systems.meshcat_view import MESHCAT_FOV_DEG, fuse_points, view_points, workspace_camera_pose
from f3rm_drake.systems.scan import ScanUnreachableError, run_scan
from f3rm_drake.systems.world import BACKGROUND_LABEL, FIRST_OBJECT_LABEL, ROBOT_LABEL, TABLE_LABEL


def _project(points_W, intr, X_WC):
    """Continuous pixel coordinates (pixel centres at +0.5) and z-depth of world points."""
    p_C = (points_W - X_WC[:3, 3]) @ X_WC[:3, :3]
    z = p_C[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([intr.fx * p_C[:, 0] / z + intr.cx, intr.fy * p_C[:, 1] / z + intr.cy], axis=1)
    return uv, z


def round_trip_errors(ds: ScanDataset, i: int, j: int, X_j: np.ndarray | None = None) -> np.ndarray:
    """Pixel errors of view i's depth -> world -> view j's depth -> world -> view i.

    Only points that view j sees on the same surface (its depth agrees within
    1 cm) count. ``X_j`` overrides view j's pose (to show the check can fail).
    """
    intr = ds.intrinsics
    X_i = ds.poses[i]
    X_j = ds.poses[j] if X_j is None else X_j
    depth_i, depth_j = ds.load_depth(i), ds.load_depth(j)
    pts, uv_i = backproject_depth(depth_i, intr, X_i)
    uv_j, z_j = _project(pts, intr, X_j)
    px = np.floor(uv_j).astype(int)
    inside = (z_j > 0) & (px[:, 0] >= 0) & (px[:, 0] < intr.width) & (px[:, 1] >= 0) & (px[:, 1] < intr.height)
    pts, uv_i, px, z_j = pts[inside], uv_i[inside], px[inside], z_j[inside]
    d_j = depth_j[px[:, 1], px[:, 0]]
    same_surface = (d_j > 0) & (np.abs(d_j - z_j) < 0.01)
    depth_at_j = np.zeros((intr.height, intr.width))
    depth_at_j[px[same_surface, 1], px[same_surface, 0]] = d_j[same_surface]
    back, px_back = backproject_depth(depth_at_j, intr, X_j)
    uv_back, _ = _project(back, intr, X_i)
    # Match each back-projected pixel of j with the view-i pixel that landed on it.
    lookup = {tuple(p): k for k, p in enumerate(px[same_surface])}
    uv_src = uv_i[same_surface] + 0.5
    errors = [np.linalg.norm(uv_back[k] - uv_src[lookup[tuple(p)]]) for k, p in enumerate(px_back)]
    return np.array(errors)


def test_camera_poses_agree_with_depth(tiny_scan):
    ds = ScanDataset.load(tiny_scan)
    pairs = [(0, 1), (1, 2), (4, 5), (8, 9), (2, 6), (6, 10)]
    for i, j in pairs:
        err = round_trip_errors(ds, i, j)
        assert len(err) > 200, f"views {i} and {j} share too little surface ({len(err)} px)"
        assert np.median(err) < 1.0, f"views {i}->{j}: median reprojection error {np.median(err):.2f} px"
    # The check can fail: a 1-degree error in one camera's pose breaks it.
    from scipy.spatial.transform import Rotation

    X_bad = ds.poses[1].copy()
    X_bad[:3, :3] = X_bad[:3, :3] @ Rotation.from_euler("x", 1.0, degrees=True).as_matrix()
    bad = round_trip_errors(ds, 0, 1, X_bad)
    assert len(bad) == 0 or np.median(bad) > 1.0


def test_table_back_projects_onto_its_plane(tiny_scan):
    """Intrinsics and poses agree to a fraction of a pixel: a half-pixel error in
    the principal point would lift or sink the table by about 2 mm here."""
    ds = ScanDataset.load(tiny_scan)
    for i in range(len(ds)):
        table = ds.load_depth(i) * (ds.load_labels(i) == TABLE_LABEL)
        pts, _ = backproject_depth(table, ds.intrinsics, ds.poses[i])
        assert len(pts) > 1000
        assert abs(np.mean(pts[:, 2])) < 0.0005, f"view {i}: table at z = {np.mean(pts[:, 2]):.4f} m"


def test_the_table_is_textured(tiny_scan):
    """The wooden table shows grain (an RGB-only NeRF cannot place a uniform surface): a flat
    colour gives a median gradient of 0 inside the table, the wood about 50 at 320x180."""
    ds = ScanDataset.load(tiny_scan)
    for i in range(len(ds)):
        grey = cv2.cvtColor(ds.load_image(i), cv2.COLOR_RGB2GRAY).astype(np.float32)
        inside = cv2.erode((ds.load_labels(i) == TABLE_LABEL).astype(np.uint8), np.ones((5, 5))) > 0
        gradient = np.abs(cv2.Sobel(grey, cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(grey, cv2.CV_32F, 0, 1))
        assert np.median(gradient[inside]) > 10, f"view {i}"


def test_scan_format_round_trips_and_matches_ground_truth(tiny_scan):
    ds = ScanDataset.load(tiny_scan)
    assert len(ds) == 12 and ds.has_depth and ds.has_labels
    assert ds.intrinsics == d415_intrinsics(160, 90)
    gt = ds.ground_truth
    assert gt["format"] == "f3rm-drake-ground-truth" and gt["scene"]["directory"] == "scene"
    assert (tiny_scan / "scene" / "scene.json").is_file()
    np.testing.assert_allclose(ds.poses, np.array(gt["cameras"]["true_X_WC"]), atol=1e-6)
    # The cameras are where the path asked (within the IK tolerance), looking at the centre.
    wanted = helical_scan_poses(12, ScanPathConfig())
    assert np.abs(ds.poses[:, :3, 3] - wanted[:, :3, 3]).max() < 0.011
    to_center = np.asarray(ScanPathConfig().center) - ds.poses[:, :3, 3]
    to_center /= np.linalg.norm(to_center, axis=1, keepdims=True)
    assert np.all(np.einsum("ni,ni->n", ds.poses[:, :3, 2], to_center) > np.cos(np.radians(1.01)))
    img, depth, labels = ds.load_image(0), ds.load_depth(0), ds.load_labels(0)
    assert img.shape == (90, 160, 3) and depth.shape == labels.shape == (90, 160)
    ids = set(np.unique(labels).tolist())
    assert TABLE_LABEL in ids and ids <= set(map(int, gt["labels"]))
    assert 0.2 < np.median(depth[depth > 0]) < 2.0
    # the masks leave out the moving robot and the background at infinity, and keep the scene
    robot_seen = 0
    for i in range(len(ds)):
        labels, mask = ds.load_labels(i), ds.load_mask(i)
        robot_seen += int((labels == ROBOT_LABEL).sum())
        assert not mask[(labels == ROBOT_LABEL) | (labels == BACKGROUND_LABEL)].any()
        assert mask[labels == TABLE_LABEL].all() and mask[labels >= FIRST_OBJECT_LABEL].all()
    assert robot_seen > 0


def test_decoded_files_are_read_once_within_the_budget_and_handed_out_read_only(tiny_scan, monkeypatch):
    decodes = []
    imread = cv2.imread
    monkeypatch.setattr(cv2, "imread", lambda path, flags: decodes.append(path) or imread(path, flags))
    loaders = ("load_image", "load_depth", "load_mask")
    single_pass = ScanDataset.load(tiny_scan, cache_mb=0)
    first = {(name, i): getattr(single_pass, name)(i) for name in loaders for i in range(len(single_pass))}
    for name, i in first:
        getattr(single_pass, name)(i)
    assert len(decodes) == 2 * len(first) and single_pass.decoded.used_bytes == 0

    decodes.clear()
    ds = ScanDataset.load(tiny_scan)  # the default budget holds the whole scan
    ds.validate_images()
    assert len(decodes) == len(first)
    registered = ds.with_poses({0: np.eye(4)})
    for (name, i), arr in first.items():
        for view in (ds, registered):
            np.testing.assert_array_equal(getattr(view, name)(i), arr)
    assert len(decodes) == len(first), "a file was decoded again"
    from f3rm_drake.fields.fusion import FusionConfig
    from f3rm_drake.fields.training import build_fusion_field, field_bounds

    build_fusion_field(ds, list(range(len(ds))), "density", None, field_bounds(ds), FusionConfig(steps=0),
                       progress=False)
    assert len(decodes) == len(first) and ds.decoded.used_bytes == 0  # let go before distillation (no reads)

    # a budget of frame 0's image and depth keeps just those; the rest is decoded on every read
    budget = first["load_image", 0].nbytes + first["load_depth", 0].nbytes
    decodes.clear()
    small = ScanDataset.load(tiny_scan, cache_mb=budget / 2**20)
    for _ in range(2):
        for i in range(3):
            small.load_image(i), small.load_depth(i)
    assert len(decodes) == 2 + 2 * 2 * 2 and small.decoded.used_bytes == budget

    # what is handed out is read-only, kept or not: no caller can change another's copy
    for view in (ds, single_pass):
        for arr in (view.load_image(1), view.load_depth(1), view.load_mask(1), view.load_labels(1),
                    view.load_masked_depth(1)):
            with pytest.raises(ValueError, match="read-only"):
                arr[0, 0] = 0
    monkeypatch.setenv(CACHE_MB_ENV, "0")
    assert ScanDataset.load(tiny_scan).decoded.budget_bytes == 0
    monkeypatch.setenv(CACHE_MB_ENV, "lots")
    with pytest.raises(ValueError, match=CACHE_MB_ENV):
        ScanDataset.load(tiny_scan)


def test_the_threaded_check_names_the_first_bad_frame_though_a_later_one_fails_sooner(tiny_scan, monkeypatch):
    import time

    read = ScanDataset.load_image
    started = []

    def frame_3_fails_late(self, i):
        started.append(i)
        if i == 3:
            time.sleep(0.3)
            raise ValueError("frame 3 is bad")
        if i == 7:  # begun while frame 3 sleeps (4 threads), fails at once
            raise ValueError("frame 7 is bad")
        return read(self, i)

    monkeypatch.setattr(ScanDataset, "load_image", frame_3_fails_late)
    with pytest.raises(ValueError, match="frame 3 is bad"):
        ScanDataset.load(tiny_scan, cache_mb=0).validate_images(threads=4)
    assert 7 in started
    started.clear()
    monkeypatch.setattr(ScanDataset, "load_image", lambda self, i: started.append(i) or read(self, i))
    ScanDataset.load(tiny_scan, cache_mb=0).validate_images(threads=4)
    assert sorted(started) == list(range(12))


def test_every_object_is_seen_in_at_least_20_of_50_views(tiny_scan, tmp_path):
    out = run_scan(tiny_scan / "scene", tmp_path / "scan50", views=50, width=128, height=72, progress=False)
    ds = ScanDataset.load(out)
    seen_by = [set(np.unique(ds.load_labels(i)).tolist()) for i in range(len(ds))]
    for obj in ds.ground_truth["objects"]:
        parts = {p["label"] for p in obj["parts"]}
        views = sum(bool(parts & seen) for seen in seen_by)
        assert views >= 20, f"{obj['name']} seen in only {views} of 50 views"
    # The robot never fills the view (the stick and hand stay out of it).
    robot_share = [np.mean(ds.load_labels(i) == ROBOT_LABEL) for i in range(len(ds))]
    assert max(robot_share) < 0.35


def test_same_scene_same_images_and_pose_noise_keeps_true_poses(tiny_scan, tmp_path):
    out = run_scan(tiny_scan / "scene", tmp_path / "again", views=12, width=160, height=90,
                   pose_noise=(1.0, 0.01), seed=5, progress=False)
    a, b = ScanDataset.load(tiny_scan), ScanDataset.load(out)
    for i in range(len(a)):
        assert np.array_equal(a.load_image(i), b.load_image(i))
        assert np.array_equal(a.load_depth(i), b.load_depth(i))
    true_b = np.array(b.ground_truth["cameras"]["true_X_WC"])
    np.testing.assert_allclose(true_b, a.poses, atol=1e-9)
    assert b.ground_truth["cameras"]["noise"] == {"rotation_deg": 1.0, "translation_m": 0.01, "seed": 5}
    shift = np.linalg.norm(b.poses[:, :3, 3] - true_b[:, :3, 3], axis=1)
    assert 0.001 < np.sqrt(np.mean(shift ** 2)) < 0.03


def test_different_scene_seed_gives_different_images(tiny_scan, tmp_path):
    from f3rm_drake.systems.scene_settle import generate_settled_scene

    scene = generate_settled_scene("mug_handle", seed=1, num_distractors=1, out_dir=tmp_path / "scene1")
    out = run_scan(scene, tmp_path / "scan1", views=12, width=160, height=90, progress=False)
    a, b = ScanDataset.load(tiny_scan), ScanDataset.load(out)
    differing = sum(not np.array_equal(a.load_image(i), b.load_image(i)) for i in range(len(a)))
    assert differing >= 10


def test_dynamic_mode_puts_the_camera_where_kinematic_mode_does(tiny_scan, tmp_path, recwarn):
    html = tmp_path / "scan.html"
    kin = run_scan(tiny_scan / "scene", tmp_path / "kin", views=3, width=64, height=36,
                   mode="kinematic", html=html, progress=False)
    dyn = run_scan(tiny_scan / "scene", tmp_path / "dyn", views=3, width=64, height=36,
                   mode="dynamic", progress=False)
    assert not [w for w in recwarn if "touches the scene" in str(w.message)]
    X_k, X_d = ScanDataset.load(kin).poses, ScanDataset.load(dyn).poses
    assert np.linalg.norm(X_k[:, :3, 3] - X_d[:, :3, 3], axis=1).max() < 0.003
    cos = (np.einsum("nij,nij->n", X_k[:, :3, :3], X_d[:, :3, :3]) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.3
    page = html.read_text()
    assert page[:200].lstrip().lower().startswith("<!doctype html>")
    # Meshcat embeds its commands as base64 msgpack data URLs: the frustums and the cloud are there, and
    # the camera (three.js, y up) is at workspace_camera_pose, so the page opens framed on the workspace.
    commands = b"".join(base64.b64decode(c) for c in re.findall(r"data:application/octet-binary;base64,([^\"]+)", page))
    assert b"scan/cameras" in commands and b"scan/point_cloud" in commands
    camera, target = workspace_camera_pose()
    for key, point in ((b"\xa8position\xa5value\x93", camera), (b"\xaaset_target\xa5value\x93", target)):
        at = commands.index(key, commands.index(b"/Cameras/default") if point is camera else 0) + len(key)
        np.testing.assert_allclose(struct.unpack(">xdxdxd", commands[at:at + 27]), [point[0], point[2], -point[1]])


def test_workspace_camera_sees_the_whole_workspace_from_in_front_of_the_table():
    camera, target = workspace_camera_pose()
    corners = np.array([[(WORKSPACE_MAX if c >> k & 1 else WORKSPACE_MIN)[k] for k in range(3)] for c in range(8)])
    rays = (corners - camera) / np.linalg.norm(corners - camera, axis=1, keepdims=True)
    axis = (target - camera) / np.linalg.norm(target - camera)
    off_axis_deg = np.degrees(np.arccos(rays @ axis))
    assert np.all(off_axis_deg < MESHCAT_FOV_DEG / 2) and off_axis_deg.max() > 0.6 * MESHCAT_FOV_DEG / 2
    assert camera[0] > WORKSPACE_MAX[0] and camera[2] > WORKSPACE_MAX[2]  # in front of the table, above it


def test_fused_point_cloud_lies_on_the_scene(tiny_scan):
    ds = ScanDataset.load(tiny_scan)
    views = [view_points(ds.load_image(i), ds.load_depth(i), ds.poses[i], ds.intrinsics) for i in range(len(ds))]
    xyz, rgb = fuse_points([v[0] for v in views], [v[1] for v in views], voxel=0.01)
    assert len(xyz) > 1000 and rgb.shape == xyz.shape and rgb.dtype == np.uint8
    # Most points are on the table top (z = 0); the rest stand on it (objects).
    assert np.mean(np.abs(xyz[:, 2]) < 0.005) > 0.5
    assert np.percentile(xyz[:, 2], 1) > -0.01


@pytest.mark.parametrize("argv, message", [
    (["--task", "mug_handles"], "valid families: mug_lip"),
    (["--views", "0"], "views"),
    (["--width", "0"], "image size"),
])
def test_bad_cli_input_fails_clearly_and_leaves_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "scan"
    assert cli.main(["scan", "--out", str(out), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_unreachable_scan_fails_clearly_and_leaves_nothing(tiny_scan, tmp_path):
    far = ScanPathConfig(radii=(2.0,), heights=(0.4,), azimuth_deg=(0.0,))
    with pytest.raises(ScanUnreachableError, match="unreachable"):
        run_scan(tiny_scan / "scene", tmp_path / "scan", views=1, width=32, height=18, path=far, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_bad_run_scan_arguments(tiny_scan, tmp_path):
    with pytest.raises(ValueError, match="mode"):
        run_scan(tiny_scan / "scene", tmp_path / "a", views=2, mode="teleport")
    with pytest.raises(FileNotFoundError, match="scene directory"):
        run_scan(tmp_path, tmp_path / "b", views=2)
    with pytest.raises(FileExistsError):
        run_scan(tiny_scan / "scene", tiny_scan, views=2)
    with pytest.raises(ValueError, match="noise"):
        run_scan(tiny_scan / "scene", tmp_path / "c", views=2, pose_noise=(-1.0, 0.0))
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_look_at_is_opencv_camera_to_world():
    X = look_at([1.0, 0.0, 0.5], [0.0, 0.0, 0.5])
    np.testing.assert_allclose(X[:3, 2], [-1, 0, 0], atol=1e-12)  # looks along -x
    np.testing.assert_allclose(X[:3, 1], [0, 0, -1], atol=1e-12)  # image down is world down
    np.testing.assert_allclose(X[:3, :3] @ X[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(X[:3, :3]) > 0
