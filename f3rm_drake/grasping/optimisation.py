"""Pose costs (J_pose, J_lang) and their optimisation: Adam on (t, omega) with pruning, kept above the floor.

A pose is (t, R0 @ exp(omega)); its cost reads f_alpha at the task's query points
placed by the pose, from the feature cache (``grasping.voxels``) or the field.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import torch

from f3rm_drake.grasping.collision import lifted
from f3rm_drake.grasping.poses import so3_exp
from f3rm_drake.grasping.run import InferenceRun
from f3rm_drake.grasping.voxels import FeatureCache

#: (P, N_q, r) f_alpha at each pose's query points, (P, N_q) their residual energy -> (P,) costs.
CostFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclasses.dataclass
class Cost:
    """A pose cost, where it reads f_alpha (``cache``, the cost given in its basis, or, when None, the field) and
    ``at(idx)``: the same cost over the query points ``idx`` alone."""

    fn: CostFn
    cache: FeatureCache | None
    at: Callable[[torch.Tensor], "Cost"]


def pose_cost(Z: torch.Tensor, cache: FeatureCache | None = None) -> Cost:
    """J_pose = -cos(z_T, Z_M), z_T the flattened (N_q, D) f_alpha."""
    Z_norm = Z.norm()
    Zs = Z if cache is None else Z @ cache.basis

    def cost(fa: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        norm = ((fa * fa).sum((1, 2)) + residual.sum(1)).clamp_min(1e-12).sqrt()
        return -(fa * Zs).sum((1, 2)) / (norm * Z_norm + 1e-8)
    return Cost(cost, cache, lambda idx: pose_cost(Z[idx], cache))


def language_cost(Z: torch.Tensor, q: torch.Tensor, s_min, s_range, cache: FeatureCache | None = None) -> Cost:
    """J_lang = C_q * J_pose; C_q = 1 + cos(q, mean f_alpha) min-max normalised by ``s_min`` / ``s_range``, >= 0."""
    pose = pose_cost(Z, cache).fn
    qs = q if cache is None else q @ cache.basis

    def cost(fa: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        c_q = torch.nn.functional.cosine_similarity(fa.mean(1), qs[None], dim=1)
        return (1 + (c_q - s_min) / s_range).clamp_min(0) * pose(fa, residual)
    return Cost(cost, cache, lambda idx: language_cost(Z[idx], q, s_min, s_range, cache))


def _sample(run: InferenceRun, cache: FeatureCache | None, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(f_alpha, residual energy) at ``x``: from ``cache``, else from the field with residual 0."""
    if cache is not None:
        return cache(x)
    fa = run.alpha_features(x)
    return fa, torch.zeros_like(fa[:, 0])


def evaluate(run: InferenceRun, t: torch.Tensor, R0: torch.Tensor, omega: torch.Tensor, query_points: torch.Tensor,
             cost: Cost, backward: bool) -> torch.Tensor:
    """Costs of poses (t, R0 @ exp(omega)) in chunks; with ``backward`` accumulates their gradients."""
    per_chunk = max(1, run.cfg.chunk_points // len(query_points))
    costs = []
    for i in range(0, len(t), per_chunk):
        with torch.set_grad_enabled(backward):
            R = R0[i:i + per_chunk] @ so3_exp(omega[i:i + per_chunk])
            x = query_points @ R.transpose(1, 2) + t[i:i + per_chunk, None]
            fa, res = _sample(run, cost.cache, x.reshape(-1, 3))
            c = cost.fn(fa.reshape(len(R), len(query_points), -1), res.reshape(len(R), -1))
            if backward:  # the poses' gradients only, never the field's parameters
                c.sum().backward(inputs=[p for p in (t, omega) if p.requires_grad])
        costs.append(c.detach())
    return torch.cat(costs)


def optimise(run: InferenceRun, t: torch.Tensor, R0: torch.Tensor, query_points: torch.Tensor, cost: Cost
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Adam on (t, omega) from the poses (t, R0), pruned to the best after ``prune_after`` steps; the final (t, R)."""
    cfg = run.cfg
    t = t.clone().requires_grad_(True)
    omega = torch.zeros_like(t, requires_grad=True)
    # Adam by hand, moments pruned with the poses: torch.optim.Adam rounds otherwise and moves poses up to 1e-4 m.
    m = [torch.zeros_like(t), torch.zeros_like(t)]
    v = [torch.zeros_like(t), torch.zeros_like(t)]
    b1, b2, eps = 0.9, 0.999, 1e-8
    for step in range(1, cfg.steps + 1):
        t.grad = omega.grad = None
        c = evaluate(run, t, R0, omega, query_points, cost, backward=True)
        with torch.no_grad():
            for p, mi, vi in zip((t, omega), m, v):
                mi.mul_(b1).add_(p.grad, alpha=1 - b1)
                vi.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
                p -= cfg.lr * (mi / (1 - b1 ** step)) / ((vi / (1 - b2 ** step)).sqrt() + eps)
            t.copy_(lifted(cfg, t, R0 @ so3_exp(omega)))  # projected: back above the floor
        n = len(t)
        if step > cfg.prune_after and cfg.keep_fraction < 1 and n > cfg.min_poses:
            keep = torch.argsort(c, stable=True)[: max(int(cfg.keep_fraction * n), cfg.min_poses)]
            t = t.detach()[keep].requires_grad_(True)
            omega = omega.detach()[keep].requires_grad_(True)
            R0 = R0[keep]
            m, v = [x[keep] for x in m], [x[keep] for x in v]
    run.counts["optimised_poses"] = len(t)
    return t.detach(), R0 @ so3_exp(omega.detach())


@torch.no_grad()
def rank(run: InferenceRun, t: torch.Tensor, R: torch.Tensor, query_points: torch.Tensor, exact: Cost
         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(t, R, cost) sorted by ``exact`` (a cost read from the field)."""
    cost = evaluate(run, t, R, torch.zeros_like(t), query_points, exact, backward=False)
    order = torch.argsort(cost, stable=True)
    return t[order], R[order], cost[order]
