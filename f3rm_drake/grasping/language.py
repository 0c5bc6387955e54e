"""Language-guided inference (paper Sec. 3.3, App. F): :func:`infer_language` for a free-text query.

The query (with ``relations``, the target A of "A next to B") retrieves a task by
text or by fit; the occupied voxels closer to it than to every negative (LERF's
and sampled object names; with relations also B) are kept, proposals start on
them (on the piece of A nearest to B; with ``language_focus`` near the best
query similarity) and optimise J_lang = C_q J_pose. With ``ranking="geometric"`` the
poses are refined and ranked with their grasp geometry, and the selected object (the
connected piece of the kept voxels holding the best start) gets geometric grasps too:
they come first when the best demo pose does not hold it (``grasping.refinement``).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
from typing import Callable, Sequence

import numpy as np
import torch

from f3rm_drake.fields.base import FeatureField
from f3rm_drake.grasping.collision import free_grasps
from f3rm_drake.grasping.config import InferenceConfig, preset
from f3rm_drake.grasping.inference import GraspResult, check_inputs, close_result, finish_result
from f3rm_drake.grasping.optimisation import Cost, language_cost, optimise, rank
from f3rm_drake.grasping.proposals import VoxelGrid, build_cache, occupied_voxels, propose
from f3rm_drake.grasping.refinement import TargetMask, geometric_candidates, geometry_of, refined_grasps
from f3rm_drake.grasping.run import InferenceRun
from f3rm_drake.grasping.task import Task

#: Object names sampled as extra negatives (paper App. F).
NEGATIVE_OBJECT_NAMES = ("mug", "cup", "bowl", "screwdriver", "caterpillar", "marker", "tape", "spoon",
                         "fork", "apple", "box", "bottle", "rack", "table", "toy", "brush")
#: Words that make a query relational with ``InferenceConfig.relations``: "<target> <word> <anchor>".
RELATION_WORDS = ("next to", "beside", "near")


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


def _embed(run: InferenceRun, text_encoder: Callable[[list[str]], torch.Tensor], texts: list[str]) -> torch.Tensor:
    """(len(texts), D) unit embeddings of ``texts``; ValueError when the encoder does not fit the field."""
    with torch.no_grad():
        emb = text_encoder(texts).to(run.device, run.dtype)
    if emb.shape != (len(texts), run.field.feature_dim):
        raise ValueError(f"the text encoder returned shape {tuple(emb.shape)}, expected "
                         f"({len(texts)}, {run.field.feature_dim}) for teacher {run.field.teacher!r}")
    return emb / emb.norm(dim=1, keepdim=True)


def _closer_than_all(sims: torch.Tensor, positive: int, negatives: list[int], temperature: float) -> torch.Tensor:
    """Voxels whose pairwise softmax probability of column ``positive`` is >= 0.5 against every ``negatives``."""
    return torch.sigmoid((sims[:, positive:positive + 1] - sims[:, negatives]) / temperature).min(dim=1).values >= 0.5


def _min_distance(a: torch.Tensor, b: torch.Tensor, chunk: int) -> torch.Tensor:
    """(len(a),) distance from each row of ``a`` to its nearest row of ``b``, in chunks of ``a``."""
    per = max(1, chunk // max(1, len(b)))
    return torch.cat([torch.cdist(a[i:i + per], b).min(dim=1).values for i in range(0, len(a), per)])


def _anchor_voxels(voxels: torch.Tensor, sims: torch.Tensor, temperature: float) -> torch.Tensor:
    """B's voxels: closer to B (the last column of ``sims``) than to A and every negative, in the upper
    half of their cosine to B."""
    b = sims.shape[1] - 1
    in_b = _closer_than_all(sims, b, list(range(1, b)) + [0], temperature)
    anchors, s_b = voxels[in_b], sims[in_b, b]
    return anchors[s_b >= 0.5 * (s_b.max() + s_b.min())] if len(anchors) else anchors


def _near_anchor(run: InferenceRun, grid: VoxelGrid, voxels: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """(N,) mask of the piece of ``voxels`` that comes nearest to ``anchors``, within ``relation_radius``
    of its voxel nearest to them; pieces of fewer than ``relation_min_voxels`` count only when all are."""
    piece = grid.pieces(voxels)
    objects = torch.bincount(piece)[piece] >= run.cfg.relation_min_voxels
    distance = _min_distance(voxels, anchors, run.cfg.chunk_points)
    if objects.any():
        distance = torch.where(objects, distance, torch.full_like(distance, float("inf")))
    seed = int(torch.argmin(distance))
    return (piece == piece[seed]) & ((voxels - voxels[seed]).norm(dim=1) <= run.cfg.relation_radius)


@dataclasses.dataclass
class _Search:
    """One task's search: its optimised poses ranked by ``exact`` cost and the collision-free ones as grasps."""

    t: torch.Tensor
    R: torch.Tensor
    costs: torch.Tensor
    query_points: torch.Tensor
    exact: Cost
    grasps: list[dict]


def _search(run: InferenceRun, grid: VoxelGrid, task: Task, q: torch.Tensor, starts: torch.Tensor,
            s_q: torch.Tensor) -> _Search:
    """Proposals from ``starts``, J_lang optimisation (C_q normalised over the range of ``s_q``), ranking and
    collision check of ``task``."""
    cfg = run.cfg
    Z = torch.as_tensor(task.embedding(cfg.voxel_size), device=run.device, dtype=run.dtype)
    qp = torch.as_tensor(task.query_points, device=run.device, dtype=run.dtype)
    s_min, s_range = s_q.min(), (s_q.max() - s_q.min()).clamp_min(1e-6)
    cost = language_cost(Z, q, s_min, s_range, build_cache(run, grid, torch.cat([Z, q[None]])))
    t, R0, _ = propose(run, starts, qp, cost)
    run.lap("proposals")
    t, R = optimise(run, t, R0, qp, cost)
    exact = language_cost(Z, q, s_min, s_range)
    t, R, costs = rank(run, t, R, qp, exact)
    run.lap("optimisation")
    return _Search(t, R, costs, qp, exact, free_grasps(run, t, R, costs))


def _search_tasks(run: InferenceRun, grid: VoxelGrid, tasks: list[Task], q: torch.Tensor, starts: torch.Tensor,
                  s_q: torch.Tensor) -> tuple[list[tuple[Task, _Search, dict]], dict[str, dict] | None]:
    """Each of ``tasks``' search with its counts, and None or, with ``search_threads`` > 1, each task's stage
    times: then the searches run that many at once (torch releases the GIL; each search reads the field and
    writes only its own state) and their wall time goes to ``timings["search"]``."""
    threads = min(run.cfg.search_threads, len(tasks))
    if threads == 1:
        shared_counts, searched = dict(run.counts), []
        for task in tasks:
            run.counts = dict(shared_counts)
            searched.append((task, _search(run, grid, task, q, starts, s_q), run.counts))
        return searched, None

    def search(task: Task) -> tuple[Task, _Search, InferenceRun]:
        sub = run.fork()
        return task, _search(sub, grid, task, q, starts, s_q), sub

    with concurrent.futures.ThreadPoolExecutor(threads) as pool:
        searched = list(pool.map(search, tasks))
    run.lap("search")
    return [(task, found, sub.counts) for task, found, sub in searched], {t.name: sub.timings for t, _, sub in searched}


def _on_target(run: InferenceRun, grasps: list[dict], mask: TargetMask) -> None:
    """Marks each of ``grasps`` "on_target" when both its pads' contacts lie on the selected object."""
    if not grasps:
        return
    X = torch.as_tensor(np.stack([g["X_WG"] for g in grasps]), device=run.device, dtype=run.dtype)
    holds = mask.holds(geometry_of(run, X[:, :3, 3], X[:, :3, :3])).tolist()
    for g, h in zip(grasps, holds):
        g["on_target"] = bool(h)


def _geometric_fallback(run: InferenceRun, grid: VoxelGrid, target: torch.Tensor, grasps: list[dict]
                        ) -> tuple[list[dict], str]:
    """The demo poses ``grasps`` when the first holds the selected object (``target`` voxels) well enough
    (closable, on it, score >= ``accept_score``), then the geometric grasps on it; otherwise the geometric
    grasps first. Returns the grasps and the path that chose the first."""
    mask = TargetMask(grid, target, run.cfg.geometry.target_dilation)
    _on_target(run, grasps, mask)
    t, R, geometry = geometric_candidates(run, target, mask)
    run.lap("geometric_candidates")
    counts = dict(run.counts)
    geometric = free_grasps(run, t, R, -geometry.score, geometry, source="geometric")
    for g in geometric:
        g["on_target"] = True
    run.counts = {**counts, "geometric_free": len(geometric)}
    best = grasps[0] if grasps else None
    if best is not None and best["closable"] and best["on_target"] and best["geometry"] >= run.cfg.geometry.accept_score:
        return grasps + geometric, "demo"
    return (geometric + grasps, "geometric") if geometric else (grasps, "demo")


def infer_language(field: FeatureField, tasks: Sequence[Task], query: str,
                   text_encoder: Callable[[list[str]], torch.Tensor],
                   config: InferenceConfig | None = None) -> GraspResult:
    """Ranked poses for a free-text ``query``: retrieve a task, filter voxels by language, optimise J_lang.

    ``text_encoder`` maps a list of strings to L2-normalised (n, D) embeddings
    in the field's feature space (``f3rm_drake.teachers.get_text_encoder``).
    ``config`` defaults to ``preset("paper-language")``. ``result.retrieval`` holds
    the method, each task's text cosine and, for ``"fit"``, each searched task's
    best cost (None: no collision-free pose); with ``relations``, ``"relation"``
    holds the query's target and anchor.
    """
    query = check_query(query)
    cfg = config or preset("paper-language")
    check_inputs(field, list(tasks), cfg)
    run = InferenceRun(field, cfg)
    negatives = sample_negatives(query, cfg)
    relation = split_relation(query) if cfg.relations else None
    texts = [relation[0] if relation else query] + negatives + ([relation[1]] if relation else [])
    emb = _embed(run, text_encoder, texts)  # rows: q, negatives[, anchor]
    q = emb[0]
    _, text_scores = retrieve_task(list(tasks), q, cfg.voxel_size)
    by_text = sorted(tasks, key=lambda t: -text_scores[t.name])  # stable: ties keep the given order
    candidates = by_text[:cfg.retrieval_candidates] if cfg.retrieval == "fit" else by_text[:1]
    run.lap("retrieval")
    result = GraspResult(mode="language", grasps=[], task=candidates[0].name, query=query,
                         teacher=candidates[0].teacher, retrieval={"method": cfg.retrieval, "text": text_scores})
    if relation:
        result.retrieval["relation"] = {"target": relation[0], "anchor": relation[1]}

    voxels, feats, grid = occupied_voxels(run)
    if len(voxels) == 0:
        result.reason = f"no occupied voxel (alpha >= {cfg.alpha_free}) in the workspace"
        return close_result(run, result)
    sims = torch.nn.functional.normalize(feats, dim=1) @ emb.T
    result.voxels, result.voxel_similarity = voxels.cpu().numpy(), sims[:, 0].float().cpu().numpy()
    mask = _closer_than_all(sims, 0, list(range(1, len(texts))), cfg.softmax_temperature)
    anchors = _anchor_voxels(voxels, sims, cfg.softmax_temperature) if relation else None
    voxels, s_q = voxels[mask], sims[mask, 0]
    run.counts["language_voxels"] = len(voxels)
    run.lap("voxel_filter")
    if len(voxels) == 0:
        result.reason = (f"no occupied voxel is closer to {texts[0]!r} than to the negatives {texts[1:]}; "
                         f"try another query")
        return close_result(run, result)

    start_index = torch.arange(len(voxels), device=voxels.device)  # the starts' indices in ``voxels``
    starts, s_start = voxels, s_q
    if relation:
        run.counts["anchor_voxels"] = len(anchors)
        result.retrieval["relation"]["anchor_found"] = bool(len(anchors))
        if len(anchors):
            near = _near_anchor(run, grid, voxels, anchors)
            starts, s_start, start_index = voxels[near], s_q[near], start_index[near]
            run.counts["relation_voxels"] = len(starts)
    if cfg.language_focus is not None:
        best = s_start.max()
        focus = s_start >= best - cfg.language_focus * (best - s_q.min())
        starts, s_start, start_index = starts[focus], s_start[focus], start_index[focus]
        run.counts["focus_voxels"] = len(starts)
    target_index = start_index[torch.argmax(s_start)]  # the selected object: the piece of this voxel

    searched, task_timings = _search_tasks(run, grid, candidates, q, starts, s_q)
    if cfg.retrieval == "fit":
        result.retrieval["fit"] = {t.name: (s.grasps[0]["cost"] if s.grasps else None) for t, s, _ in searched}
    if task_timings is not None:
        result.retrieval["search_timings"] = task_timings
    fitted = [s for s in searched if s[1].grasps]
    task, search, run.counts = min(fitted, key=lambda s: s[1].grasps[0]["cost"]) if fitted else searched[0]
    result.task, result.teacher = task.name, task.teacher
    if cfg.ranking != "geometric":
        return finish_result(run, result, search.grasps)
    grasps = refined_grasps(run, search.t, search.R, search.query_points, search.exact, search.costs)
    target = voxels[grid.connected(voxels, int(target_index))]
    run.counts["target_voxels"] = len(target)
    grasps, result.path = _geometric_fallback(run, grid, target, grasps)
    return finish_result(run, result, grasps)
