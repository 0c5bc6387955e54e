"""The search's shortcuts give the search's answers: the feature cache's reads, screened proposals, tasks
searched in threads."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from f3rm_drake.grasping import Demo, InferenceConfig, infer_language, make_task, preset
from f3rm_drake.grasping.optimisation import pose_cost
from f3rm_drake.grasping.proposals import occupied_voxels, propose
from f3rm_drake.grasping.run import InferenceRun
from f3rm_drake.grasping.synthetic import LookupTextEncoder, mug_handle_grasp
from f3rm_drake.grasping.voxels import FeatureCache, interpolate, trilinear_corners
from tests.grasping.mug_scene import BODY, DEMO_POSES, DIM, FAST, HANDLE, TEST_POSE, WS, mug_field


def test_feature_cache_reads_its_voxels_trilinearly_with_gradients_and_zero_outside():
    gen = torch.Generator().manual_seed(0)
    shape, origin, spacing = (9, 7, 5), torch.tensor([0.1, -0.2, 0.0]), 0.01
    ids = torch.randperm(9 * 7 * 5, generator=gen)[:60]
    fa = torch.randn(60, 16, generator=gen, dtype=torch.float64)
    basis = torch.linalg.qr(torch.randn(16, 4, generator=gen, dtype=torch.float64))[0]
    cache = FeatureCache(origin, spacing, shape, ids, fa, basis)
    dense = torch.zeros(9 * 7 * 5, 5, dtype=torch.float64)  # the reference: every node's V^T f and residual
    proj = fa @ basis
    dense[ids] = torch.cat([proj, ((fa * fa).sum(1) - (proj * proj).sum(1))[:, None]], 1)
    extent = torch.tensor(shape, dtype=torch.float64) * spacing
    x = (origin - 0.02 + torch.rand(500, 3, generator=gen, dtype=torch.float64) * (extent + 0.04)).requires_grad_()
    feat, residual = cache(x)
    idx, w = trilinear_corners(x, origin.double(), torch.tensor(spacing, dtype=torch.float64), torch.tensor(shape))
    ref = interpolate(dense, idx, w)
    torch.testing.assert_close(torch.cat([feat, residual[:, None]], 1), ref)
    outside = ((x < origin) | (x > origin + (torch.tensor(shape) - 1) * spacing)).any(1)
    assert outside.sum() > 50 and feat[outside].abs().max() == 0
    g, = torch.autograd.grad((feat.square().sum() + residual.sum()), x)
    g_ref, = torch.autograd.grad((ref[:, :4].square().sum() + ref[:, 4].sum()), x)
    torch.testing.assert_close(g, g_ref)


@pytest.fixture(scope="module")
def handle_task():
    demos = [Demo("mug_handle", "demo", X @ mug_handle_grasp(), "handle") for X in DEMO_POSES]
    return make_task("mug_handle", demos, mug_field(*DEMO_POSES), workspace=WS)


def test_screened_proposals_keep_the_best_proposals(handle_task):
    field = mug_field(TEST_POSE)
    best = {}
    for screen in (None, 25):
        run = InferenceRun(field, InferenceConfig(**FAST, screen_points=screen, screen_keep=256))
        voxels, _, _ = occupied_voxels(run)
        Z = torch.as_tensor(handle_task.embedding(run.cfg.voxel_size))
        t, R, cost = propose(run, voxels, torch.as_tensor(handle_task.query_points), pose_cost(Z))
        best[screen] = (t[:16], cost[:16])
        assert run.counts.get("proposals_screened") == (None if screen is None else 256)
    torch.testing.assert_close(best[25][1], best[None][1])  # the 16 best proposals survive the screen
    torch.testing.assert_close(best[25][0], best[None][0])


@pytest.mark.slow
def test_tasks_searched_in_threads_give_the_same_poses(handle_task):
    X_OG = np.eye(4)
    X_OG[:3, :3], X_OG[:3, 3] = np.diag([1.0, -1.0, -1.0]), [-0.035, 0.0, 0.07]
    lip_task = make_task("mug_lip", [Demo("mug_lip", "demo", X @ X_OG, "lip") for X in DEMO_POSES],
                         mug_field(*DEMO_POSES), workspace=WS)
    encoder = LookupTextEncoder({"the mug handle": HANDLE, "the mug body": BODY}, DIM)
    cfg = preset("language", **{**FAST, "steps": 20})
    results = [infer_language(mug_field(TEST_POSE), [lip_task, handle_task], "the mug handle", encoder,
                              dataclasses.replace(cfg, search_threads=n)) for n in (1, 2)]
    assert results[0].grasps and results[0].retrieval["fit"] == results[1].retrieval["fit"]
    assert [g["cost"] for g in results[0].grasps] == [g["cost"] for g in results[1].grasps]
    np.testing.assert_array_equal(np.stack([g["X_WG"] for g in results[0].grasps]),
                                  np.stack([g["X_WG"] for g in results[1].grasps]))
    assert "search" in results[1].timings and set(results[1].retrieval["search_timings"]) == {"mug_lip", "mug_handle"}
