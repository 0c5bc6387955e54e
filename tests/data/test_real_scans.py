"""nerfstudio datasets from real cameras: per-frame intrinsics, lens distortion, .npy, smaller and EXIF-rotated
files, a scaled world_from_nerf, the check that a scan sees the field's box, ``align`` and ``view --scan``.

The scans of real cameras are made from the Drake-rendered ``tiny_scan`` (``data.realistic.as_real_scan``)
by taking its pinhole images through a known lens, or its poses into another world; reading them back must
give the pinhole images (and depth that back-projects where the scene is), and ignoring the lens must not.
"""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pytest

from f3rm_drake.data.camera import CameraIntrinsics
from f3rm_drake.data.lens import Lens, resampling_maps
from f3rm_drake.data.realistic import as_real_scan
from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.teachers.cache import content_digest
from f3rm_drake.teachers.registry import get_spec

BROWN = {"k1": -0.15, "k2": 0.05, "k3": 0.01, "p1": 0.002, "p2": -0.001}  # OPENCV, k4 = 0
FISHEYE = {"k1": 0.05, "k2": -0.02, "k3": 0.004, "k4": -0.001}


def _distorted_normalised(x, y, model, c):
    """The lens model written out (OpenCV's radial-tangential and equidistant fisheye formulas)."""
    if model == "OPENCV":
        r2 = x * x + y * y
        radial = 1 + c["k1"] * r2 + c["k2"] * r2 ** 2 + c["k3"] * r2 ** 3
        return (x * radial + 2 * c["p1"] * x * y + c["p2"] * (r2 + 2 * x * x),
                y * radial + c["p1"] * (r2 + 2 * y * y) + 2 * c["p2"] * x * y)
    r = np.hypot(x, y)
    theta = np.arctan(r)
    theta_d = theta * (1 + c["k1"] * theta ** 2 + c["k2"] * theta ** 4 + c["k3"] * theta ** 6
                       + c["k4"] * theta ** 8)
    return x * theta_d / r, y * theta_d / r


@pytest.mark.parametrize("model, coeffs", [("OPENCV", BROWN), ("OPENCV_FISHEYE", FISHEYE)])
def test_resampling_maps_follow_the_lens_model_and_pixel_centres(model, coeffs):
    pinhole = CameraIntrinsics(64, 48, 50.0, 52.0, 31.0, 25.0)
    values = {"fl_x": 55.0, "fl_y": 54.0, "cx": 33.5, "cy": 22.0, **coeffs}
    lens = Lens.from_json(model, values, "test")
    map_x, map_y, inside = resampling_maps(lens, pinhole)
    v, u = np.mgrid[0:48, 0:64]
    x, y = (u + 0.5 - pinhole.cx) / pinhole.fx, (v + 0.5 - pinhole.cy) / pinhole.fy
    xd, yd = _distorted_normalised(x, y, model, coeffs)
    # the source pixel's centre-at-+0.5 coordinate, less 0.5: OpenCV's remap coordinate
    np.testing.assert_allclose(map_x, values["fl_x"] * xd + values["cx"] - 0.5, atol=2e-3)
    np.testing.assert_allclose(map_y, values["fl_y"] * yd + values["cy"] - 0.5, atol=2e-3)
    assert inside.any() and inside[24, 32]


def _through_lens(scan, out, model, coeffs, scale=1.04, shift=(2.5, -1.5), shared=False):
    """``as_real_scan`` with a lens of focal lengths x ``scale``, principal point + ``shift`` and ``coeffs``,
    per frame (the pinhole kept for the file) or (``shared``) for the file; returns its nerfstudio keys."""
    pin = ScanDataset.load(scan).intrinsics
    values = {"fl_x": pin.fx * scale, "fl_y": pin.fy * scale, "cx": pin.cx + shift[0], "cy": pin.cy + shift[1],
              **coeffs}
    as_real_scan(scan, out, model, values, per_frame=not shared)
    return values


@pytest.mark.parametrize("model, coeffs", [("OPENCV", BROWN), ("OPENCV_FISHEYE", FISHEYE)])
def test_frames_of_a_real_lens_read_as_the_scans_pinhole_camera(tiny_scan, tmp_path, model, coeffs):
    original = ScanDataset.load(tiny_scan)
    _through_lens(tiny_scan, tmp_path / "lens", model, coeffs)
    ds = ScanDataset.load(tmp_path / "lens")
    assert ds.intrinsics == original.intrinsics and all(f.lens is not None for f in ds.frames)
    # the same files, their lens ignored (the control: what reading them as pinhole images gives)
    meta = json.loads((tmp_path / "lens" / "transforms.json").read_text())
    meta["camera_model"] = "PINHOLE"
    for fr in meta["frames"]:
        for k in ("fl_x", "fl_y", "cx", "cy", *coeffs):
            fr.pop(k)
    shutil.copytree(tmp_path / "lens", tmp_path / "ignored")
    (tmp_path / "ignored" / "transforms.json").write_text(json.dumps(meta))
    ignored = ScanDataset.load(tmp_path / "ignored")
    assert all(f.lens is None for f in ignored.frames)
    errors, control, rgb_err, rgb_control, labels_agree, inside = [], [], [], [], [], []
    for i in range(0, len(ds), 3):
        mask = ds.load_mask(i) & original.load_mask(i)
        inside.append(ds.load_mask(i).mean() / original.load_mask(i).mean())
        d0, d = original.load_depth(i), ds.load_depth(i)
        errors.append(np.abs(d - d0)[mask & (d0 > 0)])
        control.append(np.abs(ignored.load_depth(i) - d0)[mask & (d0 > 0)])
        rgb0 = original.load_image(i).astype(float)
        rgb_err.append(np.abs(ds.load_image(i) - rgb0)[mask].mean())
        rgb_control.append(np.abs(ignored.load_image(i) - rgb0)[mask].mean())
        labels_agree.append((ds.load_labels(i) == original.load_labels(i))[mask].mean())
    errors, control = np.concatenate(errors), np.concatenate(control)
    assert np.median(errors) < 1e-3, np.median(errors)  # nearest-pixel depth: most pixels exact
    assert np.median(control) > 3e-3 and np.median(control) > 10 * np.median(errors), np.median(control)
    assert np.mean(rgb_err) < 0.5 * np.mean(rgb_control), (rgb_err, rgb_control)
    assert min(labels_agree) > 0.97, labels_agree
    assert 0.5 < min(inside) and min(inside) < 1.0  # rays that leave the lens's image are masked out
    # the teachers' caches know the lens: the same files read another way are other features
    spec = get_spec("clip-vit-b16")
    assert content_digest(ds, spec) != content_digest(ignored, spec)


def test_a_lens_given_for_the_whole_file_resamples_to_its_pinhole_part(tiny_scan, tmp_path):
    original = ScanDataset.load(tiny_scan)
    values = _through_lens(tiny_scan, tmp_path / "lens", "OPENCV", BROWN, shared=True)
    ds = ScanDataset.load(tmp_path / "lens")
    assert (ds.intrinsics.fx, ds.intrinsics.cx) == (values["fl_x"], values["cx"])
    assert all(f.lens == ds.frames[0].lens is not None for f in ds.frames)
    _write_transforms(tmp_path / "lens", lambda m: [m.pop(k) for k in BROWN])
    ignored = ScanDataset.load(tmp_path / "lens")  # the same files as pinhole images
    # depth back-projects where the pinhole scan sees the scene: re-projected into its views, the
    # points lie at its depth
    i = 4
    errors = [_reprojection_depth_error(d, original, i) for d in (ds, ignored)]
    assert np.median(errors[0]) < 1e-3 and np.median(errors[1]) > 3e-3, [np.median(e) for e in errors]


def _reprojection_depth_error(ds, reference, i):
    """|depth| differences of frame ``i``'s depth points of ``ds`` seen from ``reference``'s view ``i``."""
    from f3rm_drake.data.scan import backproject_depth

    pts, _ = backproject_depth(ds.load_masked_depth(i), ds.intrinsics, ds.frames[i].X_WC)
    X_CW = np.linalg.inv(reference.frames[i].X_WC)
    p_C = pts @ X_CW[:3, :3].T + X_CW[:3, 3]
    intr = reference.intrinsics
    u, v = intr.fx * p_C[:, 0] / p_C[:, 2] + intr.cx, intr.fy * p_C[:, 1] / p_C[:, 2] + intr.cy
    seen = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    rows, cols = intr.pixel_index(u[seen], v[seen])
    ref = reference.load_masked_depth(i)[rows, cols]
    return np.abs(ref - p_C[seen, 2])[ref > 0]


def _write_transforms(scan_dir, fn):
    path = scan_dir / "transforms.json"
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


def test_intrinsics_given_only_per_frame_and_bad_cameras(tiny_scan, tmp_path):
    s = tmp_path / "per_frame"
    shutil.copytree(tiny_scan, s)
    original = ScanDataset.load(tiny_scan).intrinsics

    def per_frame(meta):
        for i, fr in enumerate(meta["frames"]):
            fr.update({k: meta[k] + (0.5 * (i % 3) if k == "fl_x" else 0.0) for k in ("fl_x", "fl_y", "cx", "cy")})
        for k in ("fl_x", "fl_y", "cx", "cy"):
            meta.pop(k)

    _write_transforms(s, per_frame)
    ds = ScanDataset.load(s)
    assert ds.intrinsics.fx == original.fx + 0.5 and ds.intrinsics.cy == original.cy  # the median camera
    assert [f.lens is None for f in ds.frames[:3]] == [False, True, False]
    assert ds.load_image(0).shape == (original.height, original.width, 3)
    for edit, message in [
        (lambda m: m.__setitem__("camera_model", "EQUIRECTANGULAR"), "EQUIRECTANGULAR.*not supported"),
        (lambda m: m["frames"][2].pop("fl_y"), "frame 2: missing intrinsics key.*fl_y"),
        (lambda m: m["frames"][1].update(k4=0.01), "frame 1: k4 .*undistort the images first"),
        (lambda m: m["frames"][1].update(fl_x=-3.0), "frame 1: .*positive focal lengths"),
        (lambda m: m.pop("w"), "frame 0: missing image size"),
    ]:
        bad = tmp_path / f"bad{len(list(tmp_path.iterdir()))}"
        shutil.copytree(s, bad)
        _write_transforms(bad, edit)
        with pytest.raises(ValueError, match=message):
            ScanDataset.load(bad)


def test_npy_depth_reads_as_png_depth_and_a_scaled_world_from_nerf_maps_to_the_robot_base(tiny_scan, tmp_path):
    original = ScanDataset.load(tiny_scan)
    s = tmp_path / "npy"
    shutil.copytree(tiny_scan, s)
    T = np.eye(4)  # a similarity from the poses' world (in its own units, as COLMAP's) to the robot base
    c, sn, scale = np.cos(0.7), np.sin(0.7), 2.5
    T[:3, :3] = scale * np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    T[:3, 3] = [0.3, -0.2, 0.05]

    def edit(meta):
        for i, fr in enumerate(meta["frames"]):
            depth = original.load_depth(i).copy()
            depth[0, 0] = np.nan  # no return, as real sensors write it
            np.save(s / f"depth/frame_{i:05d}.npy", depth)
            fr["depth_file_path"] = f"depth/frame_{i:05d}.npy"
            X_nerf = np.linalg.inv(T) @ np.asarray(fr["transform_matrix"])
            X_nerf[:3, :3] *= scale  # a rigid camera pose, its position in the world's units
            fr["transform_matrix"] = X_nerf.tolist()
        meta["depth_unit_scale_factor"] = 1.0
        meta["world_from_nerf"] = T.tolist()

    _write_transforms(s, edit)
    ds = ScanDataset.load(s)
    for i in (0, 5):
        expected = original.load_depth(i).copy()
        expected[0, 0] = 0.0
        np.testing.assert_array_equal(ds.load_depth(i), expected)
    np.testing.assert_allclose(ds.poses, original.poses, atol=1e-9)
    _write_transforms(s, lambda m: m["world_from_nerf"][0].__setitem__(1, 0.0))  # a shear
    with pytest.raises(ValueError, match="world_from_nerf is not a 4x4 rigid or similarity"):
        ScanDataset.load(s)
    np.save(s / "depth/frame_00002.npy", np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="frame_00002.npy holds an array of shape"):
        ds.load_depth(2)


def test_fusion_recovers_depth_of_a_scan_through_a_lens(tiny_scan, tmp_path):
    from f3rm_drake.fields.fusion import FusionConfig
    from f3rm_drake.fields.training import train_field

    _through_lens(tiny_scan, tmp_path / "lens", "OPENCV", BROWN)
    gt = json.loads((tiny_scan / "ground_truth.json").read_text())  # a real scan's: the workspace only
    (tmp_path / "lens" / "ground_truth.json").write_text(json.dumps({"workspace": gt["workspace"]}))
    cfg = FusionConfig(steps=2)
    field = train_field(tmp_path / "lens", "density", "fusion", config=cfg, progress=False)
    # under 3 mm only with the lens undone: read as pinhole images, the same files are about 1 cm off
    assert field.metrics["depth_error_median_m"] < 0.003, field.metrics


def test_a_scan_in_another_frame_or_depth_unit_fails_before_training(tiny_scan, tmp_path, monkeypatch):
    import f3rm_drake.fields.training as training

    def no_training(*args, **kwargs):
        raise AssertionError("training started")

    monkeypatch.setattr(training, "build_fusion_field", no_training)
    below = tmp_path / "below"  # poses in a world whose origin is 5 m above the robot's: the views look away
    shutil.copytree(tiny_scan, below)
    T = np.eye(4)
    T[2, 3] = -5.0
    _write_transforms(below, lambda m: m.__setitem__("world_from_nerf", T.tolist()))
    with pytest.raises(ValueError, match="no view of scan .* sees the field's box .*world_from_nerf"):
        training.train_field(below, "density", "fusion", progress=False)
    millimetres = tmp_path / "mm"  # 16-bit millimetres read as metres
    shutil.copytree(tiny_scan, millimetres)
    _write_transforms(millimetres, lambda m: m.__setitem__("depth_unit_scale_factor", 1.0))
    with pytest.raises(ValueError, match=r"only 0.0 % of the depth points .* check depth_unit_scale_factor \(1.0"):
        training.train_field(millimetres, "density", "fusion", progress=False)


def test_align_puts_a_scan_from_another_world_on_its_table(tiny_scan, tmp_path, capsys):
    from f3rm_drake.cli import main
    from f3rm_drake.data.alignment import pose_scale
    from f3rm_drake.data.scan import backproject_depth

    original = ScanDataset.load(tiny_scan)
    assert pose_scale(original) == pytest.approx(1.0, rel=0.01)
    s = tmp_path / "moved"
    unit = 0.4  # metres per unit of the moved poses
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    nerf_from_world = np.eye(4)  # the poses' world is tilted, turned, shifted and scaled from W
    nerf_from_world[:3, :3] = cv2.Rodrigues(axis * 2.0)[0] / unit
    nerf_from_world[:3, 3] = np.array([1.5, -0.7, 2.0]) / unit
    as_real_scan(tiny_scan, s, nerf_from_world=nerf_from_world)
    before = (s / "transforms.json").read_text()
    assert main(["align", "--data", str(s), "--dry-run"]) == 0  # as if the poses were metric
    assert (s / "transforms.json").read_text() == before
    assert "warning: --scale 1 differs" in capsys.readouterr().out
    assert pose_scale(ScanDataset.load(s)) == pytest.approx(unit, rel=0.01)
    assert main(["align", "--data", str(s), "--scale", "auto"]) == 0
    out = capsys.readouterr().out
    assert "table plane" in out and "warning" not in out
    ds = ScanDataset.load(s)
    # one rigid motion about z from the Drake world W to the aligned one (to the estimated scale's 0.1 %)
    rel = [ds.frames[i].X_WC @ np.linalg.inv(original.frames[i].X_WC) for i in range(len(ds))]
    assert max(np.abs(r - rel[0]).max() for r in rel) < 2e-3
    assert np.degrees(np.arccos(np.clip(rel[0][2, 2], -1, 1))) < 0.5 and abs(rel[0][2, 3]) < 0.003, rel[0]
    table, objects = [], []
    for i in range(len(ds)):
        labels = ds.load_labels(i)
        for ids, out in ((labels == 50, table), (labels >= 100, objects)):
            p, _ = backproject_depth(np.where(ids, ds.load_depth(i), 0.0), ds.intrinsics, ds.frames[i].X_WC)
            out.append(p)
    table, objects = np.concatenate(table), np.concatenate(objects)
    assert abs(np.median(table[:, 2])) < 0.002 and objects[:, 2].min() > -0.005
    assert np.all(ds.poses[:, 2, 3] > 0.2) and ds.poses[:, 0, 3].mean() > 0.45  # above, on the far side
    assert np.linalg.norm(objects[:, :2].mean(0) - [0.45, 0.0]) < 0.05, objects[:, :2].mean(0)


def test_align_finds_the_table_of_a_scan_without_depth_in_its_point_cloud(tiny_scan, tmp_path, capsys):
    import open3d as o3d

    from f3rm_drake.cli import main
    from f3rm_drake.fields.training import check_scan_sees_box, field_bounds

    original = ScanDataset.load(tiny_scan)
    s = tmp_path / "colmap"
    unit = 0.4  # metres per unit of the moved poses and points, as COLMAP's arbitrary ones
    nerf_from_world = np.eye(4)
    nerf_from_world[:3, :3] = cv2.Rodrigues(np.array([0.9, 0.4, -1.1]))[0] / unit
    nerf_from_world[:3, 3] = np.array([-0.4, 1.2, 0.6]) / unit
    as_real_scan(tiny_scan, s, nerf_from_world=nerf_from_world, depth=False, point_cloud=3000)
    ds = ScanDataset.load(s)
    assert not ds.has_depth and ds.point_cloud is not None and not list(s.glob("depth/*"))
    points, colors = ds.point_cloud.load()
    assert points.shape == (3000, 3) and colors.shape == (3000, 3) and colors.dtype == np.uint8
    assert main(["align", "--data", str(s), "--scale", "auto"]) == 2
    assert "scale of its poses cannot be measured" in capsys.readouterr().err
    assert main(["align", "--data", str(s), "--dry-run"]) == 0
    heights = re.search(r"the cameras' heights \(([\d.]+)-([\d.]+)\) are in the poses' own unit",
                        capsys.readouterr().out)
    truth = (original.poses[:, 2, 3].min(), original.poses[:, 2, 3].max())  # above W's table
    assert heights and np.allclose(truth, np.array(heights.groups(), float) * unit, rtol=0.02), heights
    assert main(["align", "--data", str(s), "--scale", str(unit)]) == 0
    out = capsys.readouterr().out
    assert "no depth: the table is found in the point cloud" in out and "table plane" in out
    ds = ScanDataset.load(s)
    # the aligned world is W turned about z only: the table at z = 0, as from the depth
    rel = [ds.frames[i].X_WC @ np.linalg.inv(original.frames[i].X_WC) for i in range(len(ds))]
    assert max(np.abs(r - rel[0]).max() for r in rel) < 1e-6
    assert np.degrees(np.arccos(np.clip(rel[0][2, 2], -1, 1))) < 0.5 and abs(rel[0][2, 3]) < 0.003, rel[0]
    points, _ = ds.point_cloud.load()  # read through the new world_from_nerf, now in metres in W
    objects = points[points[:, 2] > 0.01]
    assert np.linalg.norm(objects[:, :2].mean(0) - [0.45, 0.0]) < 0.05 and ds.poses[:, 0, 3].mean() > 0.45
    html = tmp_path / "colmap.html"
    assert main(["view", "--scan", str(s), "--html", str(html)]) == 0
    assert capsys.readouterr().out.startswith("3000 points from ") and html.stat().st_size > 100_000
    check_scan_sees_box(ds, field_bounds(ds))  # aligned: the cloud lies in the box
    cloud = o3d.io.read_point_cloud(str(ds.point_cloud.path))
    cloud.translate(nerf_from_world[:3, :3] @ [5.0, 0.0, 0.0])  # the points 5 m off the poses
    o3d.io.write_point_cloud(str(ds.point_cloud.path), cloud)
    with pytest.raises(ValueError, match=r"only 0.0 % of the points of the point cloud .* lie in the field's box"):
        check_scan_sees_box(ScanDataset.load(s), field_bounds(ds))

    _write_transforms(s, lambda m: m.pop("ply_file_path"))
    for argv in (["align", "--data", str(s), "--scale", "1"], ["view", "--scan", str(s), "--html", str(html)]):
        assert main(argv) == 2
        assert "neither depth for every frame nor a point cloud" in capsys.readouterr().err
    _write_transforms(s, lambda m: m.__setitem__("ply_file_path", "missing.ply"))
    with pytest.raises(FileNotFoundError, match="ply_file_path .*missing.ply does not exist"):
        ScanDataset.load(s)


def test_a_photo_with_an_exif_rotation_reads_as_stored(tiny_scan, tmp_path):
    from PIL import Image

    s = tmp_path / "jpeg"
    shutil.copytree(tiny_scan, s)
    rgb = ScanDataset.load(tiny_scan).load_image(1)
    exif = Image.Exif()
    exif[0x0112] = 6  # orientation: shown turned 90 degrees (phones write it)
    Image.fromarray(rgb).save(s / "images" / "frame_00001.jpg", exif=exif, quality=95)
    _write_transforms(s, lambda m: m["frames"][1].__setitem__("file_path", "images/frame_00001.jpg"))
    loaded = ScanDataset.load(s).load_image(1)
    assert loaded.shape == rgb.shape and np.abs(loaded.astype(float) - rgb).mean() < 3.0


def test_depth_smaller_than_the_images_is_resized_to_them(tiny_scan, tmp_path):
    original = ScanDataset.load(tiny_scan)
    s = tmp_path / "lidar"
    shutil.copytree(tiny_scan, s)
    for i in (2, 5):  # a phone's LiDAR map: half the photo's size
        png = s / "depth" / f"frame_{i:05d}.png"
        cv2.imwrite(str(png), cv2.imread(str(png), cv2.IMREAD_UNCHANGED)[::2, ::2])
    ds = ScanDataset.load(s)
    expected = np.repeat(np.repeat(original.load_depth(2)[::2, ::2], 2, 0), 2, 1)
    np.testing.assert_array_equal(ds.load_depth(2), expected)
    cv2.imwrite(str(s / "depth" / "frame_00005.png"), np.zeros((45, 45), np.uint16))
    with pytest.raises(ValueError, match=r"frame_00005.png is 45x45 .* same aspect ratio"):
        ds.load_depth(5)


def test_view_draws_a_scans_points_and_box(tiny_scan, tmp_path, capsys):
    from f3rm_drake.cli import main

    html = tmp_path / "scan.html"
    assert main(["view", "--scan", str(tiny_scan), "--html", str(html)]) == 0
    out = capsys.readouterr().out
    assert html.stat().st_size > 100_000 and "meshcat" in html.read_text()[:5000].lower()
    assert int(out.split()[0]) > 10_000, out  # the fused depth points of its 12 views
    assert main(["view", "--scan", str(tiny_scan), "--html", str(html), "--query", "a mug"]) == 2
    assert "--query needs --scene" in capsys.readouterr().err


def _downscaled_copy(tiny_scan, dst, skip=(3,)):
    """``tiny_scan`` with nerfstudio's images_2/ and depths_2/ for every frame but ``skip`` (masks full size)."""
    shutil.copytree(tiny_scan, dst)
    for folder, full in (("images_2", "images"), ("depths_2", "depth")):
        (dst / folder).mkdir()
        for png in sorted((dst / full).glob("*.png")):
            if int(png.stem.split("_")[1]) not in skip:
                img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
                small = cv2.resize(img, (80, 45), interpolation=cv2.INTER_AREA) if full == "images" else img[::2, ::2]
                cv2.imwrite(str(dst / folder / png.name), small)
    return dst


def test_a_scan_read_downscaled_uses_its_images_n_folders_and_resizes_what_they_lack(tiny_scan, tmp_path):
    full = ScanDataset.load(tiny_scan)
    s = _downscaled_copy(tiny_scan, tmp_path / "ns")
    assert ScanDataset.load(s).downscale == 1  # 160 px wide: nerfstudio too reads the full size
    ds = ScanDataset.load(s, downscale=2)
    assert ds.intrinsics == full.intrinsics.scaled(80, 45)
    assert ds.frames[0].image_path.parent.name == "images_2" and ds.frames[3].image_path.parent.name == "images"
    assert ds.frames[0].depth_path.parent.name == "depths_2" and ds.frames[0].mask_path.parent.name == "masks"
    np.testing.assert_array_equal(ds.load_image(0), cv2.resize(full.load_image(0), (80, 45),
                                                               interpolation=cv2.INTER_AREA))
    np.testing.assert_array_equal(ds.load_image(3), cv2.resize(full.load_image(3), (80, 45),
                                                               interpolation=cv2.INTER_AREA))
    assert ds.load_mask(3).shape == (45, 80)
    np.testing.assert_array_equal(ds.load_depth(0), full.load_depth(0)[::2, ::2])  # as written to depths_2
    np.testing.assert_array_equal(ds.load_depth(3), full.load_depth(3)[::2, ::2])  # resized at the nearest pixel
    cv2.imwrite(str(s / "images_2" / "frame_00005.png"), np.zeros((45, 81, 3), np.uint8))
    with pytest.raises(ValueError, match=r"frame_00005.png is 81x45 but .* 80x45 \(1/2 of the size"):
        ds.load_image(5)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="downscale must be a whole number >= 1"):
            ScanDataset.load(s, downscale=bad)


def test_a_large_scan_reads_as_nerfstudio_picks_its_images_n_folder(tiny_scan, tmp_path):
    s = tmp_path / "large"
    shutil.copytree(tiny_scan, s)
    full = ScanDataset.load(tiny_scan).intrinsics

    def times_ten(meta):  # as if taken at 1600x900 (the files are not read here)
        for key in ("w", "h", "fl_x", "fl_y", "cx", "cy"):
            meta[key] = meta[key] * 10

    _write_transforms(s, times_ten)
    assert ScanDataset.load(s).downscale == 1  # no images_2: read at the full size
    (s / "images_2").mkdir()
    shutil.copy(s / "images" / "frame_00000.png", s / "images_2")
    ds = ScanDataset.load(s)
    assert ds.downscale == 2 and (ds.intrinsics.width, ds.intrinsics.height) == (800, 450)
    np.testing.assert_allclose([ds.intrinsics.fx, ds.intrinsics.cy], [5 * full.fx, 5 * full.cy])
    assert ScanDataset.load(s, downscale=1).downscale == 1


@pytest.mark.slow
def test_a_field_trained_downscaled_renders_the_full_size_views(tiny_scan, tmp_path, capsys):
    from f3rm_drake.cli import main
    from f3rm_drake.fields.scene import load_field
    from f3rm_drake.fields.training import evaluate_field, split_frames
    from f3rm_drake.teachers.cache import CorruptCacheError, load_features

    s = _downscaled_copy(tiny_scan, tmp_path / "ns")
    shutil.rmtree(s / "features", ignore_errors=True)
    assert main(["features", "--data", str(s), "--teacher", "sim-oracle", "--downscale", "2", "--no-progress"]) == 0
    assert "for 80x45 images (read at 1/2 of their size)" in capsys.readouterr().out
    with pytest.raises(CorruptCacheError, match=r"another --downscale\); rerun `f3rm-drake features .*sim-oracle`"):
        load_features(s, "sim-oracle")  # the full-size scan
    out = tmp_path / "scene"
    assert main(["train", "--data", str(s), "--teacher", "sim-oracle", "--downscale", "2", "--steps", "60",
                 "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["downscale"] == 2
    assert metrics["depth_error_median_m"] < 0.005 and metrics["feature_cosine_mean"] > 0.9, metrics
    full = ScanDataset.load(tiny_scan)  # the field renders the held-out views at their full size too
    at_full_size = evaluate_field(load_field(out), full, split_frames(len(full))[1], None)
    # under 3 mm only with the intrinsics scaled exactly: half a (small) pixel off in the principal point is 4 mm
    assert at_full_size["depth_error_median_m"] < 0.003, at_full_size
