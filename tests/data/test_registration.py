"""Registration of a scan's depth views (data.registration) and its use by the fusion and nerf fields."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from f3rm_drake.data.registration import register_views
from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.fields.fusion import FusionConfig
from f3rm_drake.fields.training import (evaluate_field, field_bounds, pose_refinement_report, split_frames,
                                        train_field, trained_with)

#: RMS pose error of the noisy scan: 1 deg, 1 cm (a poorly calibrated camera mount).
POSE_NOISE = (1.0, 0.01)
FAST_FUSION = FusionConfig(steps=100, rays_per_batch=1024, color_rays_per_view=2048)


@pytest.fixture(scope="module")
def noisy_scan(tiny_scan, tmp_path_factory):
    """16 views at 320x180 of the tiny scan's scene, the written poses off by POSE_NOISE."""
    from f3rm_drake.systems.scan import run_scan

    return run_scan(tiny_scan / "scene", tmp_path_factory.mktemp("noisy") / "scan", views=16, width=320,
                    height=180, pose_noise=POSE_NOISE, seed=3, progress=False)


def _report(scan):
    ds = ScanDataset.load(scan)
    return pose_refinement_report(ds, register_views(ds, field_bounds(ds)))


def test_registration_removes_most_of_the_pose_error(noisy_scan):
    r = _report(noisy_scan)
    before, after = r["error_before"], r["error_after"]
    assert before["rotation_deg_mean"] > 0.8 and before["translation_mm_mean"] > 8, before  # the premise
    assert after["rotation_deg_mean"] < 0.4 * before["rotation_deg_mean"], r
    assert after["translation_mm_mean"] < 0.4 * before["translation_mm_mean"], r
    # up to the motion of the whole scan, which nothing in the images shows, the poses are right
    assert r["error_after_aligned"]["rotation_deg_mean"] < 0.1, r
    assert r["error_after_aligned"]["translation_mm_mean"] < 1.0, r


def test_registration_leaves_correct_poses_where_they_are(tiny_scan):
    moved = _report(tiny_scan)["correction"]  # a scan without pose noise
    assert moved["rotation_deg_mean"] < 0.1 and moved["translation_mm_mean"] < 1.0, moved


@pytest.mark.slow
def test_a_fusion_field_on_registered_views_renders_the_truth_better(noisy_scan):
    ds = ScanDataset.load(noisy_scan)
    truth = ds.with_poses(dict(enumerate(np.asarray(ds.ground_truth["cameras"]["true_X_WC"]))))
    held = split_frames(len(ds))[1]
    fields = {refine: train_field(noisy_scan, "rgb", "fusion", progress=False,
                                  config=dataclasses.replace(FAST_FUSION, pose_refinement=refine))
              for refine in (False, True)}
    m = fields[True].metrics
    assert sorted(map(int, m["pose_refinement"]["refined_X_WC"])) == list(range(len(ds)))  # held-out views too
    assert "pose_refinement" not in fields[False].metrics
    psnr = {refine: evaluate_field(f, truth, held, None)["psnr"] for refine, f in fields.items()}
    assert psnr[True] > psnr[False] + 1.0, psnr  # at the true held-out poses


@pytest.mark.slow
def test_a_nerf_on_a_scan_with_depth_trains_on_its_registered_views(noisy_scan, monkeypatch):
    import f3rm_drake.fields.training as training
    from f3rm_drake.fields.nerf import cpu_config

    trained_on, train_nerf_field = [], training.train_nerf_field

    def recording(views, *args, **kwargs):  # the poses the nerf is given
        trained_on.append(views.poses)
        return train_nerf_field(views, *args, **kwargs)

    monkeypatch.setattr(training, "train_nerf_field", recording)
    cfg = cpu_config(40, steps=4, feature_steps=0, pose_refinement=True)
    r = train_field(noisy_scan, "density", "nerf", config=cfg, progress=False).metrics["pose_refinement"]
    refined = np.stack([r["refined_X_WC"][str(i)] for i in range(len(ScanDataset.load(noisy_scan)))])
    np.testing.assert_allclose(trained_on[0], refined)  # every view registered, the held-out ones too
    assert r["error_after"]["translation_mm_mean"] < 0.4 * r["error_before"]["translation_mm_mean"], r


def test_registration_needs_depth(tiny_scan):
    ds = ScanDataset.load(tiny_scan)
    ds.frames = [dataclasses.replace(f, depth_path=None) for f in ds.frames]
    with pytest.raises(ValueError, match="registering the views needs depth images"):
        register_views(ds, field_bounds(ds))


def test_a_cached_field_is_stale_unless_trained_with_these_settings_and_revision(tmp_path):
    recorded = json.loads(json.dumps(dataclasses.asdict(FusionConfig())))
    del recorded["pose_refinement"], recorded["registration"]  # a field trained before these settings existed
    metrics = {"format": "f3rm-drake-field-metrics", "version": 1, "field": "fusion", "revision": 2,
               "config": recorded}
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    assert trained_with(tmp_path, FusionConfig())
    assert not trained_with(tmp_path, FusionConfig(pose_refinement=True))
    assert not trained_with(tmp_path, FusionConfig(steps=201))
    metrics["hash_backend"] = "tcnn"  # trained on a GPU with tiny-cuda-nn grids, which a CPU cannot load
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    assert not trained_with(tmp_path, FusionConfig(), "cpu")
    metrics["hash_backend"] = "torch"
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    assert trained_with(tmp_path, FusionConfig(), "cpu")
    del metrics["revision"]  # no revision recorded: revision 1, older than the current one
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    assert not trained_with(tmp_path, FusionConfig())
