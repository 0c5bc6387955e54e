"""Whole feature fields: fusion geometry + distillation, the nerf, scene directories, input checks, the learner."""

from __future__ import annotations

import contextlib
import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.fields import load_field, train_field
from f3rm_drake.fields.components.encodings import HashEncodingConfig
from f3rm_drake.fields.components.heads import HeadConfig
from f3rm_drake.fields.fusion import FusionConfig
from f3rm_drake.fields.synthetic import FeatureFunction, render_view, synthetic_features, write_synthetic_scan
from f3rm_drake.fields.training import split_frames
from f3rm_drake.teachers.base import FeatureMaps

FEATURE_DIM = 16
#: Small heads keep the tests fast; the defaults are exercised by the benchmark.
SMALL_FUSION = FusionConfig(
    feature_head=HeadConfig(HashEncodingConfig(8, 4, 15, 16, 128), num_frequencies=4, hidden_dim=64),
    color_head=HeadConfig(HashEncodingConfig(8, 2, 15, 16, 256), num_frequencies=0, hidden_dim=32, num_layers=1),
    steps=400, rays_per_batch=256, samples_per_ray=2, color_rays_per_view=2048)  # steps enough for every object


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    return write_synthetic_scan(tmp_path_factory.mktemp("scan") / "scan", views=12, width=160, height=90)


@pytest.fixture(scope="module")
def function():
    return FeatureFunction(FEATURE_DIM, seed=1)


@pytest.fixture(scope="module")
def features(scan, function):
    return synthetic_features(ScanDataset.load(scan), function)


@pytest.fixture(scope="module")
def fusion_scene(scan, features, tmp_path_factory):
    out = tmp_path_factory.mktemp("scene") / "scene"
    field = train_field(scan, features, "fusion", out=out, config=SMALL_FUSION, progress=False)
    return field, out


@pytest.mark.slow
def test_fusion_recovers_depth_colour_and_features(fusion_scene):
    field, out = fusion_scene
    m = json.loads((out / "metrics.json").read_text())
    assert m["heldout_frames"] == [0, 10]
    assert m["depth_error_median_m"] < 0.003  # exact synthetic depth, 4 mm voxels
    assert m["psnr"] > 24.0
    assert m["feature_cosine_mean"] > 0.9


def test_feature_cosine_by_object_catches_an_object_with_the_wrong_feature(fusion_scene, scan, features):
    from f3rm_drake.fields.training import evaluate_field

    field, _ = fusion_scene
    ds = ScanDataset.load(scan)
    _, held = split_frames(len(ds))
    m = evaluate_field(field, ds, held, features)
    by_object = m["feature_cosine_by_object"]
    assert len(by_object) >= 3 and min(by_object.values()) > 0.8, by_object
    assert m["feature_cosine_object_mean"] == pytest.approx(np.mean(list(by_object.values())))
    # the teacher now says the opposite on the smallest object's cells: that object alone fails
    rows, cols = ds.intrinsics.pixel_index(*(c.reshape(-1) for c in features.pixel_centres()))
    cell_labels = np.stack([ds.load_labels(i)[rows, cols] for i in range(len(ds))]).reshape(features.features.shape[:3])
    ids, counts = np.unique(cell_labels[held][np.isin(cell_labels[held], [int(k) for k in by_object])],
                            return_counts=True)
    small = int(ids[np.argmin(counts)])
    flipped = np.array(features.features)
    flipped[cell_labels == small] *= -1
    m2 = evaluate_field(field, ds, held, FeatureMaps(flipped, features.cell_to_pixel, features.teacher,
                                                      features.feature_dim, features.image_size))
    assert m2["feature_cosine_by_object"][str(small)] == pytest.approx(-by_object[str(small)], abs=1e-3)
    assert all(m2["feature_cosine_by_object"][k] == pytest.approx(v, abs=1e-3)
               for k, v in by_object.items() if k != str(small))
    drop_objects = m["feature_cosine_object_mean"] - m2["feature_cosine_object_mean"]
    assert drop_objects > 2 * (m["feature_cosine_mean"] - m2["feature_cosine_mean"]) > 0


def test_distilled_field_matches_known_feature_function_at_surface_points(fusion_scene, scan, function):
    field, _ = fusion_scene
    ds = ScanDataset.load(scan)
    _, held = split_frames(len(ds))
    ws = np.array([[0.1, -0.4, -0.02], [0.8, 0.4, 0.35]])
    cos = []
    for i in held:
        jj, ii = np.meshgrid(np.arange(4, 160, 6) + 0.5, np.arange(4, 90, 6) + 0.5)
        pts, depth, label = render_view(ds.frames[i].X_WC, ds.intrinsics, jj, ii)
        ok = (depth > 0) & np.all((pts > ws[0]) & (pts < ws[1]), -1)
        with torch.no_grad():
            pred = field.feature(torch.as_tensor(pts[ok], dtype=torch.float32))
        cos.append(torch.nn.functional.cosine_similarity(pred, torch.from_numpy(function(pts[ok], label[ok])), -1))
    cos = torch.cat(cos)
    assert cos.numel() > 50
    assert float(cos.mean()) >= 0.9


def test_scene_round_trip_is_identical(fusion_scene, scan):
    field, out = fusion_scene
    loaded = load_field(out)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["format"] == "f3rm-drake-field" and cfg["version"] == 1
    assert cfg["teacher"] == "synthetic" and cfg["feature_dim"] == FEATURE_DIM
    assert cfg["scan"] == str(scan.resolve())
    x = torch.rand(200, 3) * (field.bounds[1] - field.bounds[0]) + field.bounds[0]
    with torch.no_grad():
        for fn in ("density", "color", "feature"):
            torch.testing.assert_close(getattr(loaded, fn)(x), getattr(field, fn)(x), rtol=0, atol=0)
    ds = ScanDataset.load(scan)
    intr = ds.intrinsics.scaled(40, 22)
    a = field.render(ds.frames[0].X_WC, intr)
    b = loaded.render(ds.frames[0].X_WC, intr)
    for key in ("rgb", "depth", "feature"):
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)
    assert a["feature"].shape == (22, 40, FEATURE_DIM)
    assert float(a["depth"].max()) > 0.2


@pytest.mark.slow
def test_fusion_training_is_reproducible_whatever_the_callers_rng(fusion_scene, scan, features):
    # the heads' initial weights come from the seed, whatever the state of torch's global RNG
    field, _ = fusion_scene
    torch.manual_seed(1234)
    again = train_field(scan, features, "fusion", config=SMALL_FUSION, progress=False, evaluate=False)
    for key, value in field.state_dict().items():
        torch.testing.assert_close(again.state_dict()[key], value, rtol=0, atol=0, msg=key)
    other = train_field(scan, features, "fusion", config=SMALL_FUSION, progress=False, evaluate=False, seed=1)
    key = "feature_head.mlp.0.weight"
    assert not torch.equal(other.state_dict()[key], field.state_dict()[key])


def test_truncated_or_mismatched_scene_fails_clearly(fusion_scene, tmp_path):
    _, out = fusion_scene
    bad = tmp_path / "truncated"
    shutil.copytree(out, bad)
    data = (bad / "weights.pt").read_bytes()
    (bad / "weights.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated"):
        load_field(bad)
    cfg = json.loads((out / "config.json").read_text())
    (bad / "weights.pt").write_bytes(data)
    cfg["version"] = 99
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="version 99"):
        load_field(bad)
    cfg["version"] = 1
    cfg["field"]["feature_head"]["hidden_dim"] = 32  # weights of another architecture
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="does not fit"):
        load_field(bad)
    (bad / "config.json").write_text(json.dumps(cfg)[:40])
    with pytest.raises(ValueError, match="truncated"):
        load_field(bad)
    with pytest.raises(FileNotFoundError, match="scene directory not found"):
        load_field(tmp_path / "missing")


def _copy_scan(scan, tmp_path):
    dst = tmp_path / "scan"
    shutil.copytree(scan, dst)
    return dst


def _edit_transforms(scan_dir, fn):
    path = scan_dir / "transforms.json"
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


def test_inconsistent_inputs_fail_before_training(scan, features, tmp_path, monkeypatch):
    import f3rm_drake.fields.training as training

    def no_training(*a, **k):
        raise AssertionError("training started")

    monkeypatch.setattr(training, "build_fusion_field", no_training)
    # an image of another size
    s = _copy_scan(scan, tmp_path / "size")
    cv2.imwrite(str(s / "images" / "frame_00003.png"), np.zeros((45, 80, 3), np.uint8))
    cv2.imwrite(str(s / "images" / "frame_00007.png"), np.zeros((20, 40, 3), np.uint8))
    with pytest.raises(ValueError, match="frame_00003.png is 80x45 but the scan's intrinsics say 160x90"):
        train_field(s, features, "fusion", progress=False)  # the first bad frame, though read in threads
    # a non-rigid and a non-finite pose
    s = _copy_scan(scan, tmp_path / "pose")
    _edit_transforms(s, lambda m: m["frames"][2]["transform_matrix"][0].__setitem__(0, 2.0))
    with pytest.raises(ValueError, match="not a finite rigid"):
        train_field(s, features, "fusion", progress=False)
    _edit_transforms(s, lambda m: m["frames"][2].__setitem__("transform_matrix", [[float("nan")] * 4] * 4))
    with pytest.raises(ValueError, match="not a finite rigid"):
        train_field(s, features, "fusion", progress=False)
    # a missing file
    s = _copy_scan(scan, tmp_path / "missing")
    (s / "images" / "frame_00005.png").unlink()
    with pytest.raises(FileNotFoundError, match="frame_00005.png"):
        train_field(s, features, "fusion", progress=False)
    # no depth for fusion
    s = _copy_scan(scan, tmp_path / "nodepth")
    _edit_transforms(s, lambda m: [f.pop("depth_file_path") for f in m["frames"]])
    with pytest.raises(ValueError, match="needs depth"):
        train_field(s, features, "fusion", progress=False)
    # features for a different image size, or another number of frames
    other = FeatureMaps(features.features, features.cell_to_pixel, "synthetic", FEATURE_DIM, (320, 180))
    with pytest.raises(ValueError, match="320x180"):
        train_field(scan, other, "fusion", progress=False)
    fewer = FeatureMaps(features.features[:5], features.cell_to_pixel, "synthetic", FEATURE_DIM, (160, 90))
    with pytest.raises(ValueError, match="5 frames"):
        train_field(scan, fewer, "fusion", progress=False)
    with pytest.raises(ValueError, match="unknown field kind"):
        train_field(scan, features, "voxels", progress=False)


MAGENTA_BGR = (255, 0, 255)


def _masked_copy(scan, out, features: FeatureMaps, zero_depth: bool = False):
    """A copy of ``scan`` in which a quarter of each frame, at a different place per frame (like
    the robot moving between views), is magenta and masked; with ``zero_depth`` it has no mask
    and no depth there instead. Also returns the features with those cells set to one poison
    vector (the features of a copy: the fixture's are shared)."""
    shutil.copytree(scan, out)
    meta = json.loads((out / "transforms.json").read_text())
    (out / "masks").mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    feats = np.array(features.features)
    poison = np.full(features.feature_dim, 3.0 * float(np.abs(feats).max()), dtype=feats.dtype)
    u, v = features.pixel_centres()
    for i, frame in enumerate(meta["frames"]):
        depth = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
        h, w = depth.shape
        keep = np.ones((h, w), dtype=bool)
        r0, c0 = rng.integers(0, h // 2), rng.integers(0, w // 2)
        keep[r0:r0 + h // 2, c0:c0 + w // 2] = False
        if zero_depth:
            depth[~keep] = 0
            cv2.imwrite(str(out / frame["depth_file_path"]), depth)
            continue
        img = cv2.imread(str(out / frame["file_path"]))
        img[~keep] = MAGENTA_BGR
        cv2.imwrite(str(out / frame["file_path"]), img)
        frame["mask_path"] = f"masks/{i:05d}.png"
        cv2.imwrite(str(out / frame["mask_path"]), keep.astype(np.uint8) * 255)
        feats[i][~keep[v.astype(int), u.astype(int)]] = poison
    (out / "transforms.json").write_text(json.dumps(meta))
    return out, FeatureMaps(feats, features.cell_to_pixel, features.teacher, features.feature_dim,
                            features.image_size)


@pytest.mark.slow
def test_masked_pixels_supervise_nothing_in_fusion(scan, features, tmp_path):
    from f3rm_drake.fields.fusion import integrate_tsdf
    from f3rm_drake.fields.training import field_bounds

    masked, poisoned = _masked_copy(scan, tmp_path / "masked", features)
    ds = ScanDataset.load(masked)
    assert ds.has_masks and 0.7 < ds.load_mask(3).mean() < 0.8
    assert (ds.load_image(3)[~ds.load_mask(3)] == (255, 0, 255)).all()
    # the TSDF integrates exactly what a scan without those depth pixels gives
    zeroed, _ = _masked_copy(scan, tmp_path / "zeroed", features, zero_depth=True)
    frames, bounds = list(range(len(ds))), field_bounds(ds)
    sdf_masked, _ = integrate_tsdf(ds, frames, bounds, 0.004, 3.0, 3.0)
    sdf_zeroed, _ = integrate_tsdf(ScanDataset.load(zeroed), frames, bounds, 0.004, 3.0, 3.0)
    np.testing.assert_array_equal(sdf_masked, sdf_zeroed)
    # colour and features are distilled from the unmasked pixels only: the clean scene's quality
    # (depth within the issue's 5 mm: a quarter of the 10 training views' depth is gone)
    m = train_field(masked, poisoned, "fusion", config=SMALL_FUSION, progress=False).metrics
    quality = {k: m[k] for k in ("depth_error_median_m", "psnr", "feature_cosine_mean")}
    assert m["depth_error_median_m"] < 0.005 and m["psnr"] > 24.0 and m["feature_cosine_mean"] > 0.9, quality


@pytest.mark.slow
def test_nerf_trains_on_unmasked_pixels_only(scan, features, tmp_path):
    from f3rm_drake.fields.nerf import NerfConfig

    masked, _ = _masked_copy(scan, tmp_path / "masked", features)
    field = train_field(masked, "density", "nerf", config=NerfConfig(**TINY_NERF, steps=NERF_STEPS),
                        progress=False)
    assert field.metrics["psnr"] >= NERF_MIN_PSNR, field.metrics


def test_nerf_pose_refinement_without_depth_refines_the_training_poses(scan, features, tmp_path):
    from f3rm_drake.fields.nerf import NerfConfig

    masked, poisoned = _masked_copy(scan, tmp_path / "masked", features)
    meta = json.loads((masked / "transforms.json").read_text())
    for frame in meta["frames"]:  # an RGB scan: nothing to register, so SO3xR3 while training
        del frame["depth_file_path"]
    (masked / "transforms.json").write_text(json.dumps(meta))
    cfg = NerfConfig(**TINY_NERF, steps=20, feature_steps=10, pose_refinement=True)
    m = train_field(masked, poisoned, "nerf", config=cfg, progress=False).metrics  # stage 2 from refined poses
    assert np.isfinite(m["psnr"]) and m["feature_cosine_mean"] > 0.5, m
    refined = m["pose_refinement"]["refined_X_WC"]
    assert sorted(map(int, refined)) == split_frames(len(ScanDataset.load(masked)))[0]
    # the scan's poses are right: refinement leaves them near (Adam on noisy gradients moves each pose in a
    # random walk of ~pose_lr x sqrt(steps) per coordinate)
    moved = m["pose_refinement"]["correction"]
    assert moved["translation_mm_mean"] < 2.0 and moved["rotation_deg_mean"] < 0.1, moved


def test_pose_refinement_report_measures_against_the_true_poses(scan):
    from scipy.spatial.transform import Rotation

    from f3rm_drake.fields.training import pose_refinement_report

    ds = ScanDataset.load(scan)
    written = np.stack([f.X_WC for f in ds.frames])
    true = written.copy()  # the written poses are 2 deg and 10 mm off the true ones
    true[:, :3, :3] = written[:, :3, :3] @ Rotation.from_rotvec([0.0, np.radians(2.0), 0.0]).as_matrix()
    true[:, :3, 3] += [0.0, 0.006, 0.008]
    ds.ground_truth = {"cameras": {"true_X_WC": true.tolist()}}
    report = pose_refinement_report(ds, {i: true[i] for i in (1, 4, 7)})  # a perfect refinement
    assert report["error_before"] == pytest.approx({"rotation_deg_mean": 2.0, "translation_mm_mean": 10.0})
    assert report["correction"] == pytest.approx(report["error_before"])
    assert report["error_after"] == pytest.approx({"rotation_deg_mean": 0.0, "translation_mm_mean": 0.0}, abs=1e-4)
    assert list(report["refined_X_WC"]) == ["1", "4", "7"]
    moved = np.eye(4)  # the same refinement, all cameras moved together (5 deg about z, 2 cm along x)
    moved[:3, :3], moved[:3, 3] = Rotation.from_rotvec([0.0, 0.0, np.radians(5.0)]).as_matrix(), [0.02, 0.0, 0.0]
    report = pose_refinement_report(ds, {i: moved @ true[i] for i in (1, 4, 7)})
    assert report["error_after"]["rotation_deg_mean"] == pytest.approx(5.0)
    assert report["error_after_aligned"] == pytest.approx({"rotation_deg_mean": 0.0, "translation_mm_mean": 0.0},
                                                          abs=1e-4)
    assert report["drift"]["rotation_deg_mean"] == pytest.approx(5.0)


def test_a_mask_of_the_wrong_size_fails_clearly(scan, features, tmp_path):
    masked, _ = _masked_copy(scan, tmp_path / "masked", features)
    cv2.imwrite(str(masked / "masks" / "00003.png"), np.full((10, 20), 255, np.uint8))
    with pytest.raises(ValueError, match="00003.png is 20x10 but the scan's intrinsics say 160x90"):
        train_field(masked, "density", "fusion", config=SMALL_FUSION, progress=False)


TINY_NERF = dict(density_grid=HashEncodingConfig(8, 2, 14, 8, 128), hidden_dim=32,
                 feature_head=HeadConfig(HashEncodingConfig(6, 4, 14, 16, 64), num_frequencies=4),
                 rays_per_batch=256, feature_rays_per_batch=256, render_samples=64, occupancy_resolution=16,
                 warmup_steps=16, occupancy_every=8, max_image_width=40,
                 # 60 steps are too few for the default random background (the density must explain
                 # the whole table first); the benchmark measures the default
                 background="learned", box_margin=0.0)
#: Stated CPU target for the tiny scene (40x22 px RGB, 10 training views).
NERF_STEPS, NERF_MIN_PSNR, NERF_MIN_GAIN = 60, 15.5, 2.0


@pytest.mark.slow
def test_nerf_reaches_stated_psnr_on_cpu(scan, features):
    from f3rm_drake.fields.nerf import NerfConfig

    untrained = train_field(scan, "density", "nerf", config=NerfConfig(**TINY_NERF, steps=0), progress=False)
    cfg = NerfConfig(**TINY_NERF, steps=NERF_STEPS, feature_steps=20)
    field = train_field(scan, features, "nerf", config=cfg, progress=False)
    m = field.metrics
    assert m["psnr"] >= NERF_MIN_PSNR, m
    assert m["psnr"] >= untrained.metrics["psnr"] + NERF_MIN_GAIN, (m, untrained.metrics)
    assert field.feature(field.bounds.mean(0, keepdim=True)).shape == (1, FEATURE_DIM)


def test_nerf_rejects_an_unknown_background():
    from f3rm_drake.fields.nerf import NerfConfig, cpu_config

    for make in (NerfConfig, cpu_config):
        with pytest.raises(ValueError, match="background must be 'random' or 'learned'"):
            make(background="white")


def test_nerf_occupancy_grid_prunes_empty_space_and_fits_the_box():
    from f3rm_drake.fields.nerf import NerfField, nerf_box

    box = nerf_box(np.array([[0.1, -0.4, -0.03], [0.8, 0.4, 0.35]]), 0.3)
    assert box[:, :2].reshape(-1).tolist() == pytest.approx([-0.2, -0.7, 1.1, 0.7])
    field = NerfField("density", 1, box, HashEncodingConfig(4, 2, 12, 4, 32), 7, 16, 0.005, 32, None, 30.0)
    assert field.occupancy.occupied.shape == (30, 32, 9)  # near-cubic cells, 32 along the longest side
    ball = torch.tensor([0.45, 0.0, 0.05])
    field.density = lambda x: 1e4 * ((x - ball).norm(dim=-1) < 0.08).float()  # a dense ball, empty elsewhere
    assert field.occupancy.occupied.all()
    field.update_occupancy(0.01)
    centres = field.occupancy.cell_centres()
    occ = field.occupancy.occupied.reshape(-1)
    near = (centres - ball).norm(dim=-1)
    assert occ[near < 0.04].all() and not occ[near > 0.08 + float(field.occupancy.cell_size.norm())].any()
    for _ in range(3):  # partial updates keep the ball and never refill empty space
        field.update_occupancy(0.01, all_cells=False)
    assert field.occupancy.occupied.reshape(-1)[near < 0.04].all()
    assert field.occupancy.occupied.float().mean() < 0.01


def test_seen_cells_are_those_an_unmasked_pixel_sees_beyond_the_near_plane():
    from f3rm_drake.data.scan import CameraIntrinsics
    from f3rm_drake.fields.components.rendering import OccupancyGrid, seen_cells

    grid = OccupancyGrid(torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]]), (40, 40, 40))  # 5 cm cells
    intr = CameraIntrinsics(100, 100, 50.0, 50.0, 50.0, 50.0)  # 90 deg field of view along +z
    mask = np.ones((100, 100), dtype=bool)
    mask[:, :50] = False  # the left half (x < 0) is masked
    seen = seen_cells(grid, np.eye(4)[None], intr, [mask], near=0.5)
    cell = lambda x, y, z: tuple(((torch.tensor([x, y, z]) - grid.bounds[0]) / 0.05).long().tolist())  # noqa: E731
    assert seen[cell(0.3, 0.0, 1.0)] and seen[cell(0.5, -0.4, 1.5)]
    assert not seen[cell(-0.3, 0.0, 1.0)]  # masked
    assert not seen[cell(0.1, 0.0, 0.3)]  # nearer than the near plane
    assert not seen[cell(0.9, 0.0, 0.4)]  # outside the view
    assert seen[cell(-0.025, 0.0, 1.0)]  # one cell into the masked half: dilated


def test_nerf_leaves_unseen_cells_empty_and_keeps_its_near_plane(scan, features, tmp_path):
    from f3rm_drake.fields.components.rendering import seen_cells
    from f3rm_drake.fields.nerf import NerfConfig

    masked, _ = _masked_copy(scan, tmp_path / "masked", features)
    ds = ScanDataset.load(masked)
    out = tmp_path / "scene"
    # a box whose corners no camera sees
    cfg = NerfConfig(**{**TINY_NERF, "box_margin": 1.0}, steps=20, near_plane=0.1)
    field = train_field(masked, "density", "nerf", out=out, config=cfg, progress=False)
    assert field.near_plane == load_field(out).near_plane == 0.1
    train = split_frames(len(ds))[0]  # cells no training view sees stay empty (not the initial fog)
    seen = seen_cells(field.occupancy, np.stack([ds.frames[i].X_WC for i in train]), ds.intrinsics,
                      [ds.load_mask(i) for i in train], field.near_plane)
    assert (~seen).any() and not (field.occupancy.occupied & ~seen).any()
    # nothing nearer than the near plane is rendered
    u, v = torch.tensor([80.5]), torch.tensor([45.5])
    X_WC = ds.frames[split_frames(len(ds))[1][0]].X_WC
    hit = field.render_pixels(X_WC, ds.intrinsics, u, v, ("accumulation",))["accumulation"]
    field.near_plane = 10.0
    assert float(hit) > 0.5 and float(field.render_pixels(X_WC, ds.intrinsics, u, v, ("accumulation",))[
        "accumulation"]) == 0.0


def test_nerf_resumes_from_its_checkpoint(scan, tmp_path, monkeypatch):
    import dataclasses

    import f3rm_drake.fields.nerf as nerf

    cfg = nerf.NerfConfig(**{**TINY_NERF, "rays_per_batch": 64, "background": "random", "warmup_steps": 2,
                             "occupancy_every": 2}, steps=8, feature_steps=0, checkpoint_every=4)
    calls = {"n": 0}
    real = nerf.distortion_loss

    def crash_at_step_6(*a, **k):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt("simulated crash")
        return real(*a, **k)

    monkeypatch.setattr(nerf, "distortion_loss", crash_at_step_6)
    out = tmp_path / "scene"
    with pytest.raises(KeyboardInterrupt):
        train_field(scan, "density", "nerf", out=out, config=cfg, progress=False, evaluate=False)
    ckpt = tmp_path / ".scene.checkpoint.pt"
    assert ckpt.is_file() and not out.exists()
    other = dataclasses.replace(cfg, rays_per_batch=32, steps=12)  # more steps may resume; other rays may not
    with pytest.raises(ValueError, match=r"trained with other settings \(rays_per_batch\)"):
        train_field(scan, "density", "nerf", out=out, config=other, progress=False, evaluate=False, resume=True)
    assert ckpt.is_file()
    calls["n"] = -100
    train_field(scan, "density", "nerf", out=out, config=cfg, progress=False, evaluate=False, resume=True)
    assert calls["n"] == -100 + 4  # steps 4..7 only
    assert not ckpt.exists() and load_field(out).teacher == "density"
    monkeypatch.setattr(nerf, "distortion_loss", real)
    train_field(scan, "density", "nerf", out=tmp_path / "uninterrupted", config=cfg, progress=False, evaluate=False)
    resumed, uninterrupted = load_field(out).state_dict(), load_field(tmp_path / "uninterrupted").state_dict()
    assert all(torch.equal(resumed[k], uninterrupted[k]) for k in uninterrupted)  # same rays, backgrounds, cells
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train_field(scan, "density", "nerf", out=tmp_path / "other", config=cfg, progress=False, resume=True)


def test_field_learner_reuses_its_fields_in_memory_and_on_disk(scan, tmp_path, monkeypatch):
    from pydrake.systems.framework import DiagramBuilder

    import f3rm_drake.fields.training as training
    from f3rm_drake.fields.scene import field_dir
    from f3rm_drake.systems.field_learner import FeatureFieldLearner

    trainings, real_train = [], training.train_field

    def counted(scan_dir, *args, **kwargs):
        trainings.append(scan_dir)
        return real_train(scan_dir, *args, **kwargs)

    monkeypatch.setattr(training, "train_field", counted)
    work = shutil.copytree(scan, tmp_path / "scan")
    cfg = FusionConfig(**{**SMALL_FUSION.__dict__, "steps": 2})

    def learner_on(scan_dir):
        builder = DiagramBuilder()
        learner = builder.AddSystem(FeatureFieldLearner("rgb", cfg))
        builder.ExportInput(learner.get_input_port(0), "scan")
        diagram = builder.Build()
        ctx = diagram.CreateDefaultContext()
        diagram.get_input_port(0).FixValue(ctx, scan_dir)
        return diagram, ctx, learner, learner.GetMyContextFromRoot(ctx)

    diagram, ctx, learner, lctx = learner_on(str(work))
    f1 = learner.get_output_port(0).Eval(lctx)
    f2 = learner.get_output_port(0).Eval(lctx)
    assert f1 is f2 and len(trainings) == 1 and f1.feature_dim == 4
    assert (field_dir(work, "rgb", "fusion") / "config.json").is_file()  # the function path's scene directory
    other = tmp_path / "scan2"
    shutil.copytree(scan, other)
    diagram.get_input_port(0).FixValue(ctx, other)  # a Path
    f3 = learner.get_output_port(0).Eval(lctx)
    assert f3 is not f1 and len(trainings) == 2
    _, _, again, actx = learner_on(work)  # a new learner (a new process) loads the field from disk
    loaded = again.get_output_port(0).Eval(actx)
    assert len(trainings) == 2 and all(torch.equal(v, loaded.state_dict()[k]) for k, v in f1.state_dict().items())
    _, _, fresh, fctx = learner_on(work)
    fresh.get_input_port(0).FixValue(fctx, 3)
    with pytest.raises(TypeError, match="FeatureFieldLearner input port 'scan' carries str or Path, got int"):
        fresh.get_output_port(0).Eval(fctx)


def test_train_command_writes_a_scene(scan, tmp_path):
    from f3rm_drake.cli import main

    out = tmp_path / "scene"
    assert main(["train", "--data", str(scan), "--teacher", "density", "--field", "fusion", "--out", str(out),
                 "--steps", "2"]) == 0
    field = load_field(out)
    assert field.feature_dim == 1 and json.loads((out / "metrics.json").read_text())["depth_error_median_m"] < 0.003
    assert main(["train", "--data", str(scan), "--teacher", "density", "--out", str(out)]) == 2  # exists


def test_a_nerf_trains_with_the_cpu_setting_on_a_cpu_unless_told(scan, tmp_path, capsys):
    from f3rm_drake.cli import main
    from f3rm_drake.fields.nerf import CPU_IMAGE_WIDTH, NerfConfig, cpu_config
    from f3rm_drake.fields.training import effective_config

    on_cpu = effective_config("nerf")
    assert on_cpu == cpu_config(CPU_IMAGE_WIDTH) and (on_cpu.rays_per_batch, on_cpu.max_image_width) == (1024, 320)
    assert effective_config("nerf", device="cuda") == NerfConfig()  # the paper's, steps and all
    assert effective_config("fusion") == FusionConfig()
    argv = ["train", "--data", str(scan), "--teacher", "density", "--out", str(tmp_path / "x"), "--paper-setting"]
    assert main(argv) == 2 and "--paper-setting applies to --field nerf" in capsys.readouterr().err


def test_a_cached_field_is_loaded_and_retrained_when_its_settings_change(scan, tmp_path):
    import dataclasses

    from f3rm_drake.fields import ensure_field
    from f3rm_drake.fields.scene import field_dir

    work = tmp_path / "scan"
    shutil.copytree(scan, work)
    config = FusionConfig(feature_head=SMALL_FUSION.feature_head, color_head=SMALL_FUSION.color_head,
                          color_rays_per_view=256, steps=3)
    stages = []
    timer = lambda stage: stages.append(stage) or contextlib.nullcontext()  # noqa: E731
    built = ensure_field(work, "density", config, timer=timer)
    assert stages == ["field"]  # a baseline teacher: nothing to extract
    scene = field_dir(work, "density", "fusion")
    assert json.loads((scene / "metrics.json").read_text())["config"] == dataclasses.asdict(config)
    loaded = ensure_field(work, "density", FusionConfig(**config.__dict__), timer=timer)  # the same settings
    assert stages == ["field"] and loaded is not built
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in built.state_dict().items())
    ensure_field(work, "density", dataclasses.replace(config, steps=4), timer=timer)  # stale: retrained
    assert stages == ["field", "field"]
    assert json.loads((scene / "metrics.json").read_text())["config"]["steps"] == 4


def test_fusion_recovers_depth_of_a_drake_scan(tiny_scan):
    cfg = FusionConfig(**{**SMALL_FUSION.__dict__, "steps": 2})
    field = train_field(tiny_scan, "density", "fusion", config=cfg, progress=False)
    assert field.metrics["depth_error_median_m"] < 0.005, field.metrics


def test_tsdf_keeps_no_solid_voxel_that_a_view_sees_as_free_space(tiny_scan):
    """Every view updates every TSDF block: no voxel counted inside (sdf < 0) lies clearly in
    front of the surface that some view sees through it (a view integrated into the blocks near its
    own surface only would leave such voxels unobserved, hence solid: phantom walls near objects)."""
    from scipy import ndimage

    from f3rm_drake.fields.fusion import integrate_tsdf
    from f3rm_drake.fields.training import field_bounds

    ds = ScanDataset.load(tiny_scan)
    voxel, trunc_voxels = 0.004, 4.0
    sdf, grid = integrate_tsdf(ds, list(range(len(ds))), field_bounds(ds), voxel, trunc_voxels, 3.0)
    k, j, i = np.nonzero(sdf < 0)
    x_W = grid[0] + voxel * np.stack([i, j, k], 1)
    seen_free = np.zeros(len(x_W), dtype=bool)
    for f in range(len(ds)):
        X_CW = np.linalg.inv(ds.frames[f].X_WC)
        p_C = x_W @ X_CW[:3, :3].T + X_CW[:3, 3]
        uv = p_C @ ds.intrinsics.K.T
        u, v = (uv[:, :2] / uv[:, 2:]).T
        inside = (p_C[:, 2] > 0) & (u >= 0) & (u < ds.intrinsics.width) & (v >= 0) & (v < ds.intrinsics.height)
        # the nearest depth around the pixel, so that voxels at silhouettes do not count
        depth = ndimage.minimum_filter(ds.load_masked_depth(f), size=3)
        d = depth[ds.intrinsics.pixel_index(u[inside], v[inside])]
        seen_free[np.nonzero(inside)[0]] |= (d > 0) & (d - p_C[inside, 2] > 2 * trunc_voxels * voxel)
    assert len(x_W) > 1000 and seen_free.sum() == 0, (len(x_W), int(seen_free.sum()))
