"""6-DOF grasp/place inference in a feature field (paper Sec. 3.2-3.3, App. E-F).

Pipeline, vectorised and chunked so memory stays bounded:

1. voxel filter: a dense grid over the workspace (``voxel_size``); free space
   (alpha < ``alpha_free``) removed; then the voxels most similar to the task
   (``similarity_keep_fraction``) or, for language, those closer to the query
   than to every negative (pairwise softmax probability >= 0.5) are kept (with
   ``language_focus``, proposals start only from the most query-similar of them;
   with ``relations``, "A next to B" starts only on the A nearest to B);
2. proposals: ``rotations_per_voxel`` uniformly random rotations per voxel
   (raised where the hand would reach below ``hand_floor``), scored once; the
   best ``max_poses`` go on;
3. optimisation: Adam on (translation, axis-angle increment of the rotation)
   minimising J_pose = -cos(z_T, Z_M) (or J_lang = C_q * J_pose), pruning to
   ``keep_fraction`` per step after ``prune_after`` steps, never below ``min_poses``,
   each step lifting the hand back above ``hand_floor``;
4. collision: alpha at the voxelised Panda hand; a pose with at least
   ``collision_max_points`` points of alpha >= ``collision_alpha`` is rejected,
   and so is one whose hand reaches below ``hand_floor`` (fingers in the table).

Only the ``FeatureField`` interface is used. Deterministic for a ``seed``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from f3rm_drake.fields.base import FeatureField
from f3rm_drake.frames import WORKSPACE_MAX, WORKSPACE_MIN
from f3rm_drake.grasping.gripper import hand_collision_points, hand_hull_points
from f3rm_drake.grasping.poses import pose_to_json, so3_exp, uniform_rotations
from f3rm_drake.grasping.task import DEFAULT_VOXEL_SIZE, Task, alpha_from_density, field_device
from f3rm_drake.grasping.voxels import FeatureCache, orthonormal_basis
from f3rm_drake.io import atomic_write_json, read_json

GRASPS_FORMAT = "f3rm-drake-grasps"
GRASPS_VERSION = 1
#: LERF's canonical negatives (paper Sec. 3.3).
LERF_NEGATIVES = ("object", "things", "stuff", "texture")
#: Object names sampled as extra negatives (paper App. F).
NEGATIVE_OBJECT_NAMES = ("mug", "cup", "bowl", "screwdriver", "caterpillar", "marker", "tape", "spoon",
                         "fork", "apple", "box", "bottle", "rack", "table", "toy", "brush")


@dataclasses.dataclass
class InferenceConfig:
    """Parameters of :func:`infer_poses` / :func:`infer_language` (defaults: the paper's demo-driven values).

    ``max_poses`` and ``min_poses`` size the optimisation to a 2-core CPU; on a
    GPU the public code's 2048 minimum is affordable (``min_poses=2048``).
    The public code optimises every proposal; with only the best ``max_poses``
    optimised, more ``rotations_per_voxel`` (the evaluation pipeline uses 32) find
    optima that the paper's 8 miss, at ~4x the proposal time (docs/grasping.md).
    ``collision_before_optimisation``: keep the best ``max_poses`` proposals
    whose hand is free (else the best, free or not).
    ``hand_floor``: the lowest world height (m; the table top is z = 0) that any
    point of the open hand may reach (None: no such check); the workspace's bottom,
    5 mm. The density check does not catch fingertips sunk into the table when the
    fingers are left out (language) or the field is thin there. 5 mm leaves the
    planner's 2 mm contact clearance to IK's 3 mm tolerance, and lies below every
    ground-truth grasp's lowest point (8.9 mm, screwdriver handles).
    Proposals are raised above the floor and the optimisation keeps them there
    (a projected step).
    ``feature_cache``: optimise against f_alpha cached at the voxels and
    projected on the task's subspace (see ``grasping.voxels``); the final
    ranking always uses exact field queries. ``False`` queries the field at
    every step.
    ``retrieval`` (language): ``"text"`` takes the task whose query-point-averaged
    demo feature is closest to the query (paper Sec. 3.3); ``"fit"`` searches the
    ``retrieval_candidates`` closest tasks and keeps the one whose best
    collision-free pose has the lowest J_lang (the demo geometry that fits the
    named object; ~``retrieval_candidates`` x the search time, docs/grasping.md).
    ``language_focus`` (language; None: the paper): of the voxels that pass the
    language filter, propose only from those whose cosine to the query lies within
    this fraction of their cosine range below the best one (the named object rather
    than everything the sampled negatives fail to reject); C_q stays normalised over
    all the language voxels.
    ``relations`` (language; False: the paper): a query "A next to / beside / near B"
    is searched as A (retrieval, filter, C_q), with B as one more negative; B's voxels
    (closer to B than to A and every negative, in the upper half of their cosine to B)
    locate it, and proposals start only on the connected piece of A's voxels that comes
    nearest to B, within ``relation_radius`` of that nearest voxel. Without B's voxels
    A's proposals are not restricted (B stays a negative).
    """

    voxel_size: float = DEFAULT_VOXEL_SIZE
    workspace: tuple = (tuple(WORKSPACE_MIN), tuple(WORKSPACE_MAX))
    alpha_free: float = 0.1
    similarity_keep_fraction: float = 0.2
    rotations_per_voxel: int = 8
    max_poses: int = 256
    steps: int = 50
    lr: float = 5e-3
    prune_after: int = 10
    keep_fraction: float = 0.975
    min_poses: int = 64
    collision_alpha: float = 0.2
    collision_max_points: int = 10
    collision_include_fingers: bool = True
    collision_before_optimisation: bool = False
    hand_floor: float | None = float(WORKSPACE_MIN[2])
    use_hand_meshes: bool = True
    num_results: int = 100
    chunk_points: int = 1 << 16
    feature_cache: bool = True
    cache_alpha: float = 0.01
    subspace_dim: int = 48
    scene_pca_dim: int = 4
    seed: int = 0
    device: str | None = None
    dtype: str = "float32"
    negatives: tuple = LERF_NEGATIVES
    num_sampled_negatives: int = 4
    softmax_temperature: float = 0.1
    retrieval: str = "text"
    retrieval_candidates: int = 4
    language_focus: float | None = None
    relations: bool = False
    relation_radius: float = 0.15

    @classmethod
    def language(cls, **overrides) -> "InferenceConfig":
        """The paper's language-guided defaults: 200 Adam steps at lr 2e-3; as the public
        code, proposals in collision are dropped before optimisation and only the palm is
        checked (fingers may touch: a handle grasp's fingers hug the mug)."""
        return cls(**{"steps": 200, "lr": 2e-3, "max_poses": 128, "min_poses": 32,
                      "collision_before_optimisation": True, "collision_include_fingers": False, **overrides})


RETRIEVAL_METHODS = ("text", "fit")
#: Words that make a query relational with ``InferenceConfig.relations``: "<target> <word> <anchor>".
RELATION_WORDS = ("next to", "beside", "near")


@dataclasses.dataclass
class GraspResult:
    """Ranked poses (best first) with costs; empty with a ``reason`` when nothing passed.

    ``grasps``: list of {"X_WG": (4, 4) array, "cost": float}. ``voxels`` /
    ``voxel_similarity``: the voxels after the free-space filter and their
    similarity to the task or query (for heatmaps; not written to JSON).
    """

    mode: str
    grasps: list[dict]
    task: str | None = None
    query: str | None = None
    teacher: str | None = None
    reason: str | None = None
    timings: dict = dataclasses.field(default_factory=dict)
    counts: dict = dataclasses.field(default_factory=dict)
    retrieval: dict = dataclasses.field(default_factory=dict)
    config: dict = dataclasses.field(default_factory=dict)
    voxels: np.ndarray | None = None
    voxel_similarity: np.ndarray | None = None

    @property
    def retrieved_task(self) -> str | None:
        return self.task if self.mode == "language" else None

    def to_json(self) -> dict:
        return {"format": GRASPS_FORMAT, "version": GRASPS_VERSION, "mode": self.mode, "task": self.task,
                "retrieved_task": self.retrieved_task, "query": self.query, "teacher": self.teacher,
                "reason": self.reason,
                "grasps": [{"rank": i, **pose_to_json(g["X_WG"]), "cost": float(g["cost"])}
                           for i, g in enumerate(self.grasps)],
                "timings": self.timings, "counts": self.counts, "retrieval": self.retrieval,
                "config": self.config}

    def save(self, path: str | Path) -> None:
        atomic_write_json(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "GraspResult":
        d = read_json(path, "grasps file")
        if not isinstance(d, dict) or d.get("format") != GRASPS_FORMAT or d.get("version") != GRASPS_VERSION:
            raise ValueError(f"{path} is not a grasps file (format {GRASPS_FORMAT!r} version {GRASPS_VERSION})")
        grasps = [{"X_WG": np.asarray(g["X_WG"]), "cost": g["cost"]} for g in d["grasps"]]
        return cls(mode=d["mode"], grasps=grasps, task=d["task"], query=d["query"], teacher=d["teacher"],
                   reason=d["reason"], timings=d["timings"], counts=d["counts"],
                   retrieval=d.get("retrieval", {}), config=d.get("config", {}))


CostFn = Callable[[torch.Tensor], torch.Tensor]


class _Pipeline:
    """Shared state of one inference run: field, device/dtype, chunked field queries, timings."""

    def __init__(self, field: FeatureField, config: InferenceConfig) -> None:
        self.field, self.cfg = field, config
        self.device = torch.device(config.device) if config.device else field_device(field)
        self.dtype = getattr(torch, config.dtype)
        self.timings: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self.cache: FeatureCache | None = None
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        if self.device.type == "cuda":  # the stage's queued kernels are its time, not the next stage's
            torch.cuda.synchronize(self.device)
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self._t
        self._t = now

    def alpha_features(self, x: torch.Tensor) -> torch.Tensor:
        """alpha-weighted features f_alpha(x), (N, D), differentiable."""
        sigma, f = self.field.density_and_feature(x)
        return alpha_from_density(sigma.to(self.dtype), self.cfg.voxel_size)[:, None] * f.to(self.dtype)

    @torch.no_grad()
    def occupied_voxels(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Workspace voxel centres with alpha >= alpha_free, and their f_alpha (also kept for the cache)."""
        cfg, h = self.cfg, self.cfg.voxel_size
        lo, hi = (torch.as_tensor(b, dtype=self.dtype) for b in cfg.workspace)
        b = self.field.bounds.detach().cpu().to(self.dtype)
        lo, hi = torch.maximum(lo, b[0]), torch.minimum(hi, b[1])
        axes = [torch.arange(float(lo[i]) + h / 2, float(hi[i]), h, dtype=self.dtype) for i in range(3)]
        self.grid_origin, self.grid_shape = torch.stack([a[0] for a in axes]), [len(a) for a in axes]
        grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        self.counts["voxels"] = len(grid)
        keep_alpha = min(cfg.cache_alpha, cfg.alpha_free) if cfg.feature_cache else cfg.alpha_free
        ids, alphas = [], []
        for i in range(0, len(grid), cfg.chunk_points):
            a = alpha_from_density(self.field.density(grid[i:i + cfg.chunk_points].to(self.device)).to(self.dtype), h)
            sel = torch.nonzero(a >= keep_alpha)[:, 0]
            ids.append(i + sel)
            alphas.append(a[sel])
        self.cache_ids, alphas = torch.cat(ids), torch.cat(alphas)
        x = grid.to(self.device)[self.cache_ids]
        self.cache_fa = torch.cat([self.alpha_features(x[i:i + cfg.chunk_points])
                                   for i in range(0, len(x), cfg.chunk_points)]) if len(x) else \
            torch.zeros(0, self.field.feature_dim, dtype=self.dtype, device=self.device)
        occupied = alphas >= cfg.alpha_free
        self.counts["occupied_voxels"] = int(occupied.sum())
        return x[occupied], self.cache_fa[occupied]

    def build_cache(self, vectors: torch.Tensor) -> torch.Tensor | None:
        """Caches f_alpha on a basis spanning ``vectors`` (rows) and the scene's main directions; returns it."""
        cfg = self.cfg
        self.cache = None
        if not cfg.feature_cache:
            return None
        V = orthonormal_basis(vectors, cfg.subspace_dim)
        if cfg.scene_pca_dim and len(self.cache_fa):
            rest = self.cache_fa - (self.cache_fa @ V) @ V.T
            _, vecs = torch.linalg.eigh((rest.T @ rest).double())
            V = torch.linalg.qr(torch.cat([V, vecs[:, -cfg.scene_pca_dim:].to(V.dtype)], 1))[0]
        self.cache = FeatureCache(self.grid_origin.to(self.device), cfg.voxel_size, self.grid_shape,
                                  self.cache_ids, self.cache_fa, V)
        self.counts["cache_voxels"], self.counts["cache_dim"] = len(self.cache_ids), V.shape[1]
        return V

    def connected(self, voxels: torch.Tensor, seed: int) -> torch.Tensor:
        """(N,) mask of the ``voxels`` (grid centres) 26-connected to ``voxels[seed]`` through one another."""
        from scipy import ndimage

        ijk = torch.round((voxels - self.grid_origin.to(voxels)) / self.cfg.voxel_size).long().cpu().numpy()
        grid = np.zeros(self.grid_shape, dtype=bool)
        grid[tuple(ijk.T)] = True
        labels, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
        piece = labels[tuple(ijk.T)]
        return torch.as_tensor(piece == piece[seed], device=voxels.device)

    def sample(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(f_alpha, residual energy) at ``x``: from the cache when built, else exact with residual 0."""
        if self.cache is not None:
            return self.cache(x)
        fa = self.alpha_features(x)
        return fa, torch.zeros_like(fa[:, 0])

    def evaluate(self, t: torch.Tensor, R0: torch.Tensor, omega: torch.Tensor, query_points: torch.Tensor,
                 cost_fn: CostFn, backward: bool) -> torch.Tensor:
        """Costs of poses (t, R0 @ exp(omega)) in chunks; with ``backward`` accumulates their gradients."""
        per_chunk = max(1, self.cfg.chunk_points // len(query_points))
        costs = []
        for i in range(0, len(t), per_chunk):
            with torch.set_grad_enabled(backward):
                R = R0[i:i + per_chunk] @ so3_exp(omega[i:i + per_chunk])
                x = query_points @ R.transpose(1, 2) + t[i:i + per_chunk, None]
                fa, res = self.sample(x.reshape(-1, 3))
                c = cost_fn(fa.reshape(len(R), len(query_points), -1), res.reshape(len(R), -1))
                if backward:  # the poses' gradients only, never the field's parameters
                    c.sum().backward(inputs=[p for p in (t, omega) if p.requires_grad])
            costs.append(c.detach())
        return torch.cat(costs)

    def propose(self, voxels: torch.Tensor, query_points: torch.Tensor, cost_fn: CostFn):
        """N_r random rotations per voxel, scored; the best ``max_poses`` as (t, R0, cost)."""
        gen = torch.Generator().manual_seed(self.cfg.seed)
        n_r = self.cfg.rotations_per_voxel
        R0 = uniform_rotations(len(voxels) * n_r, gen).to(self.device, self.dtype)
        t = self.lifted(voxels.repeat_interleave(n_r, dim=0), R0)
        cost = self.evaluate(t, R0, torch.zeros_like(t), query_points, cost_fn, backward=False)
        self.counts["proposals"] = len(t)
        order = torch.argsort(cost, stable=True)
        if self.cfg.collision_before_optimisation:  # the best max_poses whose hand is free (public code)
            free, self.counts["proposals_checked"], self.counts["proposals_below_floor"] = self.free_poses(
                t[order], R0[order], self.cfg.max_poses)
            self.counts["proposals_free"] = len(free)
            keep = order[free] if len(free) else order[: self.cfg.max_poses]  # all collide: _finish says so
        else:
            keep = order[: self.cfg.max_poses]
        return t[keep], R0[keep], cost[keep]

    def optimise(self, t: torch.Tensor, R0: torch.Tensor, query_points: torch.Tensor, cost_fn: CostFn):
        """Adam on (t, omega) with pruning; returns the final (t, R)."""
        cfg = self.cfg
        t = t.clone().requires_grad_(True)
        omega = torch.zeros_like(t, requires_grad=True)
        m = [torch.zeros_like(t), torch.zeros_like(t)]
        v = [torch.zeros_like(t), torch.zeros_like(t)]
        b1, b2, eps = 0.9, 0.999, 1e-8
        for step in range(1, cfg.steps + 1):
            t.grad = omega.grad = None
            cost = self.evaluate(t, R0, omega, query_points, cost_fn, backward=True)
            with torch.no_grad():
                for p, mi, vi in zip((t, omega), m, v):  # Adam (Kingma & Ba), per-pose state kept on pruning
                    mi.mul_(b1).add_(p.grad, alpha=1 - b1)
                    vi.mul_(b2).addcmul_(p.grad, p.grad, value=1 - b2)
                    p -= cfg.lr * (mi / (1 - b1 ** step)) / ((vi / (1 - b2 ** step)).sqrt() + eps)
                t.copy_(self.lifted(t, R0 @ so3_exp(omega)))  # projected: back above the floor
            n = len(t)
            if step > cfg.prune_after and cfg.keep_fraction < 1 and n > cfg.min_poses:
                keep = torch.argsort(cost, stable=True)[: max(int(cfg.keep_fraction * n), cfg.min_poses)]
                t = t.detach()[keep].requires_grad_(True)
                omega = omega.detach()[keep].requires_grad_(True)
                R0 = R0[keep]
                m, v = [x[keep] for x in m], [x[keep] for x in v]
        self.counts["optimised_poses"] = len(t)
        return t.detach(), R0 @ so3_exp(omega.detach())

    @torch.no_grad()
    def rank(self, t: torch.Tensor, R: torch.Tensor, query_points: torch.Tensor, exact_cost: CostFn):
        """Final (t, R, cost) sorted by the cost from exact field queries."""
        self.cache = None
        cost = self.evaluate(t, R, torch.zeros_like(t), query_points, exact_cost, backward=False)
        order = torch.argsort(cost, stable=True)
        return t[order], R[order], cost[order]

    def hand_lowest(self, R: torch.Tensor) -> torch.Tensor:
        """(N,) height of the open hand's lowest point above G's origin for rotations R."""
        hull = torch.as_tensor(hand_hull_points(use_meshes=self.cfg.use_hand_meshes), device=R.device,
                               dtype=R.dtype)
        return (R[:, 2, :] @ hull.T).amin(1)  # world z of the hull vertex v, less t_z: R[2, :] . v

    def lifted(self, t: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        """``t`` raised where the open hand at (t, R) would reach below ``hand_floor``."""
        if self.cfg.hand_floor is None:
            return t
        z = t[:, 2].clamp(min=self.cfg.hand_floor + 1e-6 - self.hand_lowest(R))
        return torch.cat([t[:, :2], z[:, None]], 1)

    def above_floor(self, t: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        """(N,) True where no point of the open hand at (t, R) lies below ``hand_floor``."""
        if self.cfg.hand_floor is None:
            return torch.ones(len(t), dtype=torch.bool, device=t.device)
        return t[:, 2] + self.hand_lowest(R) >= self.cfg.hand_floor

    @torch.no_grad()
    def free_poses(self, t: torch.Tensor, R: torch.Tensor, limit: int) -> tuple[torch.Tensor, int, int]:
        """Indices (in order) of the first ``limit`` poses whose hand is free of dense geometry
        and above ``hand_floor``, how many poses were checked to find them, and how many of
        those reached below the floor."""
        cfg = self.cfg
        hand = torch.as_tensor(hand_collision_points(cfg.voxel_size, cfg.collision_include_fingers,
                                                     use_meshes=cfg.use_hand_meshes), device=self.device,
                               dtype=self.dtype)
        per_chunk = max(1, cfg.chunk_points // len(hand))
        free: list[torch.Tensor] = []
        checked = below = 0
        for i in range(0, len(t), per_chunk):
            t_i, R_i = t[i:i + per_chunk], R[i:i + per_chunk]
            x = hand @ R_i.transpose(1, 2) + t_i[:, None]
            a = alpha_from_density(self.field.density(x.reshape(-1, 3)).to(self.dtype), cfg.voxel_size)
            hits = (a.reshape(len(x), -1) >= cfg.collision_alpha).sum(1)
            above = self.above_floor(t_i, R_i)
            below += int((~above).sum())
            free.append(i + torch.nonzero((hits < cfg.collision_max_points) & above)[:, 0])
            checked = i + len(x)
            if sum(len(f) for f in free) >= limit:
                break
        idx = torch.cat(free)[:limit] if free else torch.zeros(0, dtype=torch.long, device=t.device)
        return idx, checked, below

    def collision_free(self, t: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        """Indices (in order) of the first ``num_results`` collision-free poses."""
        idx, self.counts["collision_checked"], self.counts["below_floor"] = self.free_poses(
            t, R, self.cfg.num_results)
        self.counts["collision_free"] = len(idx)
        return idx


def collision_free_mask(field: FeatureField, X_WG: np.ndarray, config: InferenceConfig | None = None) -> np.ndarray:
    """(P,) True where the voxelised open hand at pose X_WG[i] has fewer than
    ``collision_max_points`` points with alpha >= ``collision_alpha`` and stays above ``hand_floor``."""
    cfg = dataclasses.replace(config or InferenceConfig(), num_results=len(X_WG))
    pipe = _Pipeline(field, cfg)
    X = torch.as_tensor(np.asarray(X_WG), device=pipe.device, dtype=pipe.dtype)
    mask = np.zeros(len(X), dtype=bool)
    mask[pipe.collision_free(X[:, :3, 3], X[:, :3, :3]).cpu().numpy()] = True
    return mask


def _pose_cost(Z: torch.Tensor, V: torch.Tensor | None) -> CostFn:
    """J_pose = -cos(z_T, Z_M), z_T the flattened (N_q, D) f_alpha (given in the basis ``V`` when not None)."""
    Z_norm = Z.norm()
    Zs = Z if V is None else Z @ V

    def cost(fa: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        norm = ((fa * fa).sum((1, 2)) + residual.sum(1)).clamp_min(1e-12).sqrt()
        return -(fa * Zs).sum((1, 2)) / (norm * Z_norm + 1e-8)
    return cost


def _lang_cost(Z: torch.Tensor, q: torch.Tensor, V: torch.Tensor | None, s_min, s_range) -> CostFn:
    """J_lang = C_q * J_pose; C_q = 1 + cos(q, mean f_alpha) min-max normalised over the kept voxels, >= 0."""
    pose_cost = _pose_cost(Z, V)
    qs = q if V is None else q @ V

    def cost(fa: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        c_q = torch.nn.functional.cosine_similarity(fa.mean(1), qs[None], dim=1)
        return (1 + (c_q - s_min) / s_range).clamp_min(0) * pose_cost(fa, residual)
    return cost


def _check_inputs(field: FeatureField, tasks: Sequence[Task], config: InferenceConfig) -> None:
    if not tasks:
        raise ValueError("no tasks given; make one with `f3rm-drake task`")
    for task in tasks:
        task.check_field(field)
        if not np.all(np.isfinite(task.demo_features)) or not np.all(np.isfinite(task.demo_density)):
            raise ValueError(f"task {task.name!r} contains NaN or infinite demo features")
    lo, hi = np.asarray(config.workspace[0]), np.asarray(config.workspace[1])
    if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
        raise ValueError(f"workspace must be (min xyz, max xyz) with min < max, got {config.workspace}")
    if config.retrieval not in RETRIEVAL_METHODS or config.retrieval_candidates < 1:
        raise ValueError(f"retrieval must be one of {RETRIEVAL_METHODS} with retrieval_candidates >= 1, got "
                         f"{config.retrieval!r} / {config.retrieval_candidates}")
    if config.language_focus is not None and not 0 <= config.language_focus <= 1:
        raise ValueError(f"language_focus must be None or in [0, 1], got {config.language_focus}")
    if config.relation_radius <= 0:
        raise ValueError(f"relation_radius must be > 0 m, got {config.relation_radius}")


def _free_grasps(pipe: _Pipeline, t, R, cost) -> list[dict]:
    """The ranked poses' first ``num_results`` collision-free ones as {"X_WG", "cost"}."""
    idx = pipe.collision_free(t, R)
    pipe.lap("collision")
    X = torch.eye(4, dtype=torch.float64).repeat(len(idx), 1, 1)
    X[:, :3, :3], X[:, :3, 3] = R[idx].double().cpu(), t[idx].double().cpu()
    return [{"X_WG": X[i].numpy(), "cost": float(cost[j])} for i, j in enumerate(idx.tolist())]


def _finish(pipe: _Pipeline, result: GraspResult, grasps: list[dict]) -> GraspResult:
    result.grasps = grasps
    if not grasps:
        floor = ("" if pipe.cfg.hand_floor is None else
                 f"; {pipe.counts.get('below_floor', 0)} reach below the hand floor {pipe.cfg.hand_floor} m")
        result.reason = (f"all {pipe.counts.get('collision_checked', 0)} optimised poses collide with the scene "
                         f"(>= {pipe.cfg.collision_max_points} hand voxels with alpha >= {pipe.cfg.collision_alpha}"
                         f"{floor})")
    return _close(pipe, result)


def _close(pipe: _Pipeline, result: GraspResult) -> GraspResult:
    pipe.timings["total"] = sum(v for k, v in pipe.timings.items() if k != "total")
    result.timings, result.counts = dict(pipe.timings), dict(pipe.counts)
    result.config = {k: v for k, v in dataclasses.asdict(pipe.cfg).items()}
    return result


def infer_poses(field: FeatureField, task: Task, config: InferenceConfig | None = None) -> GraspResult:
    """Ranked gripper poses X_WG in ``field`` that best match the demos of ``task``."""
    cfg = config or InferenceConfig()
    _check_inputs(field, [task], cfg)
    pipe = _Pipeline(field, cfg)
    result = GraspResult(mode="demo", grasps=[], task=task.name, teacher=task.teacher)
    Z = torch.as_tensor(task.embedding(cfg.voxel_size), device=pipe.device, dtype=pipe.dtype)
    qp = torch.as_tensor(task.query_points, device=pipe.device, dtype=pipe.dtype)
    voxels, feats = pipe.occupied_voxels()
    if len(voxels) == 0:
        result.reason = f"no occupied voxel (alpha >= {cfg.alpha_free}) in the workspace"
        return _close(pipe, result)
    sim = torch.nn.functional.cosine_similarity(feats, Z.mean(0, keepdim=True), dim=1)
    result.voxels, result.voxel_similarity = voxels.cpu().numpy(), sim.float().cpu().numpy()
    k = max(1, int(round(cfg.similarity_keep_fraction * len(voxels))))
    voxels = voxels[torch.argsort(sim, descending=True, stable=True)[:k]]
    pipe.counts["similar_voxels"] = len(voxels)
    pipe.lap("voxel_filter")
    cost_fn = _pose_cost(Z, pipe.build_cache(Z))
    t, R0, _ = pipe.propose(voxels, qp, cost_fn)
    pipe.lap("proposals")
    t, R = pipe.optimise(t, R0, qp, cost_fn)
    t, R, cost = pipe.rank(t, R, qp, _pose_cost(Z, None))
    pipe.lap("optimisation")
    return _finish(pipe, result, _free_grasps(pipe, t, R, cost))


def check_query(query) -> str:
    """The stripped query; ValueError when it is empty or whitespace."""
    if not isinstance(query, str) or not query.strip():
        raise ValueError(f"the language query is empty ({query!r}); name the object, e.g. 'the blue mug'")
    return query.strip()


def split_relation(query: str) -> tuple[str, str] | None:
    """("the mug", "the bowl") for "the mug next to the bowl" (first of ``RELATION_WORDS``), else None."""
    for word in RELATION_WORDS:
        target, sep, anchor = query.partition(f" {word} ")
        if sep and target.strip() and anchor.strip():
            return target.strip(), anchor.strip()
    return None


def _closer_than_all(sims: torch.Tensor, positive: int, negatives: list[int], temperature: float) -> torch.Tensor:
    """Voxels whose pairwise softmax probability of column ``positive`` is >= 0.5 against every ``negatives``."""
    return torch.sigmoid((sims[:, positive:positive + 1] - sims[:, negatives]) / temperature).min(dim=1).values >= 0.5


def _min_distance(a: torch.Tensor, b: torch.Tensor, chunk: int) -> torch.Tensor:
    """(len(a),) distance from each row of ``a`` to its nearest row of ``b``, in chunks of ``a``."""
    per = max(1, chunk // max(1, len(b)))
    return torch.cat([torch.cdist(a[i:i + per], b).min(dim=1).values for i in range(0, len(a), per)])


def sample_negatives(query: str, config: InferenceConfig) -> list[str]:
    """LERF's negatives plus sampled object names that share no word with ``query``."""
    words = set(query.lower().split())
    names = [n for n in NEGATIVE_OBJECT_NAMES if not words & set(n.split())]
    rng = np.random.default_rng(config.seed)
    picked = rng.choice(len(names), size=min(config.num_sampled_negatives, len(names)), replace=False)
    return list(config.negatives) + [names[i] for i in sorted(picked)]


def retrieve_task(tasks: Sequence[Task], q: torch.Tensor, delta: float) -> tuple[Task, dict[str, float]]:
    """The task whose query-point-averaged demo features have the highest cosine with ``q``, and every task's."""
    F = torch.as_tensor(np.stack([t.retrieval_feature(delta) for t in tasks]), dtype=q.dtype, device=q.device)
    sims = torch.nn.functional.cosine_similarity(F, q[None], dim=1)
    scores = {t.name: float(s) for t, s in zip(tasks, sims)}
    return tasks[int(torch.argmax(sims))], scores


def _language_search(pipe: _Pipeline, task: Task, q: torch.Tensor, voxels: torch.Tensor, s_q: torch.Tensor):
    """Proposals from ``voxels``, J_lang optimisation (C_q normalised over the range of ``s_q``) and collision
    check of ``task``: ranked grasps."""
    cfg = pipe.cfg
    Z = torch.as_tensor(task.embedding(cfg.voxel_size), device=pipe.device, dtype=pipe.dtype)
    qp = torch.as_tensor(task.query_points, device=pipe.device, dtype=pipe.dtype)
    s_min, s_range = s_q.min(), (s_q.max() - s_q.min()).clamp_min(1e-6)
    lang_cost = _lang_cost(Z, q, pipe.build_cache(torch.cat([Z, q[None]])), s_min, s_range)
    t, R0, _ = pipe.propose(voxels, qp, lang_cost)
    pipe.lap("proposals")
    t, R = pipe.optimise(t, R0, qp, lang_cost)
    t, R, cost = pipe.rank(t, R, qp, _lang_cost(Z, q, None, s_min, s_range))
    pipe.lap("optimisation")
    return _free_grasps(pipe, t, R, cost)


def infer_language(field: FeatureField, tasks: Sequence[Task], query: str,
                   text_encoder: Callable[[list[str]], torch.Tensor],
                   config: InferenceConfig | None = None) -> GraspResult:
    """Ranked poses for a free-text ``query``: retrieve a task, filter voxels by language, optimise J_lang.

    ``text_encoder`` maps a list of strings to L2-normalised (n, D) embeddings
    in the field's feature space (``f3rm_drake.teachers.get_text_encoder``).
    ``result.retrieval`` holds the method, each task's text cosine and, for
    ``"fit"``, each searched task's best cost (None: no collision-free pose);
    with ``relations``, ``"relation"`` holds the query's target and anchor.
    """
    query = check_query(query)
    cfg = config or InferenceConfig.language()
    _check_inputs(field, list(tasks), cfg)
    pipe = _Pipeline(field, cfg)
    negatives = sample_negatives(query, cfg)
    relation = split_relation(query) if cfg.relations else None
    texts = [relation[0] if relation else query] + negatives + ([relation[1]] if relation else [])
    with torch.no_grad():
        emb = text_encoder(texts).to(pipe.device, pipe.dtype)
    if emb.shape != (len(texts), field.feature_dim):
        raise ValueError(f"the text encoder returned shape {tuple(emb.shape)}, expected "
                         f"({len(texts)}, {field.feature_dim}) for teacher {field.teacher!r}")
    emb = emb / emb.norm(dim=1, keepdim=True)
    q = emb[0]
    _, text_scores = retrieve_task(list(tasks), q, cfg.voxel_size)
    by_text = sorted(tasks, key=lambda t: -text_scores[t.name])  # stable: ties keep the given order
    candidates = by_text[:cfg.retrieval_candidates] if cfg.retrieval == "fit" else by_text[:1]
    pipe.lap("retrieval")
    result = GraspResult(mode="language", grasps=[], task=candidates[0].name, query=query,
                         teacher=candidates[0].teacher, retrieval={"method": cfg.retrieval, "text": text_scores})
    if relation:
        result.retrieval["relation"] = {"target": relation[0], "anchor": relation[1]}
    voxels, feats = pipe.occupied_voxels()
    if len(voxels) == 0:
        result.reason = f"no occupied voxel (alpha >= {cfg.alpha_free}) in the workspace"
        return _close(pipe, result)
    sims = torch.nn.functional.normalize(feats, dim=1) @ emb.T  # (N, len(texts)): q, negatives[, anchor]
    result.voxels, result.voxel_similarity = voxels.cpu().numpy(), sims[:, 0].float().cpu().numpy()
    # Pairwise softmax of (q, q-) per negative: keep voxels whose probability of q is >= 0.5 for all.
    others = list(range(1, len(texts)))
    mask = _closer_than_all(sims, 0, others, cfg.softmax_temperature)
    if relation:  # B: voxels closer to B than to A and every negative, the upper half of their cosine to B
        in_b = _closer_than_all(sims, others[-1], others[:-1] + [0], cfg.softmax_temperature)
        anchors, s_b = voxels[in_b], sims[in_b, others[-1]]
        anchors = anchors[s_b >= 0.5 * (s_b.max() + s_b.min())] if len(anchors) else anchors
    voxels, s_q = voxels[mask], sims[mask, 0]
    pipe.counts["language_voxels"] = len(voxels)
    pipe.lap("voxel_filter")
    if len(voxels) == 0:
        result.reason = (f"no occupied voxel is closer to {texts[0]!r} than to the negatives {texts[1:]}; "
                         f"try another query")
        return _close(pipe, result)
    starts, s_start = voxels, s_q
    if relation:
        pipe.counts["anchor_voxels"] = len(anchors)
        result.retrieval["relation"]["anchor_found"] = bool(len(anchors))
    if relation and len(anchors):
        seed = int(torch.argmin(_min_distance(voxels, anchors, cfg.chunk_points)))
        near = pipe.connected(voxels, seed) & ((voxels - voxels[seed]).norm(dim=1) <= cfg.relation_radius)
        starts, s_start = voxels[near], s_q[near]
        pipe.counts["relation_voxels"] = len(starts)
    if cfg.language_focus is not None:
        best = s_start.max()
        starts = starts[s_start >= best - cfg.language_focus * (best - s_q.min())]
        pipe.counts["focus_voxels"] = len(starts)
    shared_counts, searched = dict(pipe.counts), []
    for task in candidates:
        pipe.counts = dict(shared_counts)
        searched.append((task, _language_search(pipe, task, q, starts, s_q), pipe.counts))
    if cfg.retrieval == "fit":
        result.retrieval["fit"] = {t.name: (g[0]["cost"] if g else None) for t, g, _ in searched}
    fitted = [s for s in searched if s[1]]
    task, grasps, pipe.counts = min(fitted, key=lambda s: s[1][0]["cost"]) if fitted else searched[0]
    result.task, result.teacher = task.name, task.teacher
    return _finish(pipe, result, grasps)
