"""Distillation of 2D supervision (colour, teacher features) into field heads.

Geometry is frozen while a head is distilled, so each supervising ray's
volume-rendering weights are fixed: they are computed once, and the rendered
value is estimated from ``k`` samples at the weight quantiles of the ray
(``acc * mean_i head(x_i)``; see ``rendering.weight_quantile_samples``). A
step then costs ``k`` head evaluations per ray instead of a full ray march.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import torch
import torch._dynamo  # noqa: F401  (torch.optim imports it lazily; importing it after Drake's VTK segfaults)
from tqdm import tqdm

from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.fields.bounded import BoundedField
from f3rm_drake.fields.components.encodings import HashEncoding, interpolate
from f3rm_drake.fields.components.rendering import (camera_rays, composite_weights, sample_rays,
                                                    weight_quantile_samples)
from f3rm_drake.heap import retained_heap
from f3rm_drake.teachers.base import FeatureMaps

#: Training loops read their loss back (progress bar) every this many steps: no GPU wait per step.
READBACK_EVERY = 25


@dataclasses.dataclass
class RaySet:
    """Supervising rays: world origins / unit directions, targets, and the observed depth."""

    origins: torch.Tensor  # (R, 3)
    dirs: torch.Tensor  # (R, 3)
    targets: torch.Tensor  # (R, C), fp16 for features
    depth_t: torch.Tensor | None = None  # (R,) observed distance along the ray, 0 = none

    def subset(self, keep: torch.Tensor) -> "RaySet":
        return RaySet(self.origins[keep], self.dirs[keep], self.targets[keep],
                      None if self.depth_t is None else self.depth_t[keep])


def _frame_rays(dataset: ScanDataset, i: int, u: np.ndarray, v: np.ndarray, targets: torch.Tensor,
                with_depth: bool, X_WC: np.ndarray | None = None) -> RaySet:
    X_WC = dataset.frames[i].X_WC if X_WC is None else X_WC
    o, d, z_per_t = camera_rays(X_WC, dataset.intrinsics,
                                torch.as_tensor(u, dtype=torch.float32), torch.as_tensor(v, dtype=torch.float32))
    depth_t = None
    if with_depth:
        rows, cols = dataset.intrinsics.pixel_index(np.reshape(u, -1), np.reshape(v, -1))
        depth_t = torch.as_tensor(dataset.load_depth(i)[rows, cols]) / z_per_t
    return RaySet(o.contiguous(), d, targets, depth_t)


def _cat(sets: list[RaySet]) -> RaySet:
    return RaySet(torch.cat([s.origins for s in sets]), torch.cat([s.dirs for s in sets]),
                  torch.cat([s.targets for s in sets]),
                  None if sets[0].depth_t is None else torch.cat([s.depth_t for s in sets]))


def feature_rays(dataset: ScanDataset, frames: list[int], features: FeatureMaps, with_depth: bool,
                 poses: np.ndarray | None = None) -> RaySet:
    """One ray per teacher feature cell of each frame (patch resolution) whose centre pixel is
    unmasked, target = the cell's feature. ``poses``: (F, 4, 4) camera-to-world of ``frames``
    (e.g. refined ones; default the scan's)."""
    u, v = (c.reshape(-1) for c in features.pixel_centres())
    rows, cols = dataset.intrinsics.pixel_index(u, v)
    sets = []
    for n, i in enumerate(frames):
        keep = dataset.load_mask(i)[rows, cols]
        # torch.tensor copies: the cached maps are a read-only memmap
        targets = torch.tensor(features.features[i], dtype=torch.float16).reshape(-1, features.feature_dim)
        sets.append(_frame_rays(dataset, i, u[keep], v[keep], targets[torch.from_numpy(keep)], with_depth,
                                None if poses is None else poses[n]))
    return _cat(sets)


def pixel_rays(dataset: ScanDataset, frames: list[int], per_view: int, generator: np.random.Generator,
               with_depth: bool) -> RaySet:
    """``per_view`` random unmasked pixels of each frame, target = RGB in [0, 1]."""
    w = dataset.intrinsics.width
    sets = []
    for i in frames:
        kept = np.flatnonzero(dataset.load_mask(i))
        flat = generator.choice(kept, size=min(per_view, kept.size), replace=False)
        rows, cols = flat // w, flat % w
        rgb = torch.from_numpy(dataset.load_image(i)[rows, cols].astype(np.float32) / 255.0)
        sets.append(_frame_rays(dataset, i, cols + 0.5, rows + 0.5, rgb, with_depth))
    return _cat(sets)


@torch.no_grad()
def surface_samples(field: BoundedField, rays: RaySet, k: int, min_accumulation: float = 0.5,
                    chunk: int = 8192) -> tuple[torch.Tensor, RaySet]:
    """``k`` points per ray at the quantiles of its rendering weights (full occupancy-guided march).

    For the rays that hit (accumulation > ``min_accumulation``); returns ((R', k, 3) points, kept rays).
    """
    dev = field.bounds.device
    all_t, keep = [], []
    for s in range(0, rays.origins.shape[0], chunk):
        o, d = rays.origins[s:s + chunk].to(dev), rays.dirs[s:s + chunk].to(dev)
        ray_idx, t, delta = sample_rays(o, d, field.occupancy, field.render_step, near=field.near_plane)
        w = composite_weights(field.density(o[ray_idx] + d[ray_idx] * t[:, None]), delta, ray_idx, o.shape[0])
        tk, acc = weight_quantile_samples(w, t, ray_idx, o.shape[0], k)
        all_t.append(tk.cpu())
        keep.append((acc > min_accumulation).cpu())
    return _points(rays, torch.cat(all_t), torch.cat(keep))


@torch.no_grad()
def depth_guided_samples(field: BoundedField, rays: RaySet, k: int, half_width: float = 0.008,
                         window_samples: int = 16, min_accumulation: float = 0.5,
                         chunk: int = 65536) -> tuple[torch.Tensor, RaySet]:
    """Like :func:`surface_samples` but renders only the observed depth +- ``half_width``.

    ``window_samples`` evenly spaced samples cover the window; rays without depth,
    or whose surface is not inside the window, are dropped.
    """
    dev = field.bounds.device
    offsets = torch.linspace(-half_width, half_width, window_samples, device=dev)
    delta = float(offsets[1] - offsets[0])
    all_t, keep = [], []
    for s in range(0, rays.origins.shape[0], chunk):
        o, d = rays.origins[s:s + chunk].to(dev), rays.dirs[s:s + chunk].to(dev)
        dt = rays.depth_t[s:s + chunk].to(dev)
        t = dt[:, None] + offsets  # (R, n)
        sigma = field.density((o[:, None] + d[:, None] * t[..., None]).reshape(-1, 3)).reshape(t.shape)
        alpha = 1 - torch.exp(-sigma * delta)
        trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1)
        cw = torch.cumsum(alpha * trans, 1)
        acc = cw[:, -1]
        q = (torch.arange(k, device=dev, dtype=cw.dtype) + 0.5) / k
        idx = torch.searchsorted(cw.contiguous(), (q[None] * acc[:, None]).contiguous()).clamp(max=window_samples - 1)
        all_t.append(torch.gather(t, 1, idx).cpu())
        keep.append(((acc > min_accumulation) & (dt > 0)).cpu())
    return _points(rays, torch.cat(all_t), torch.cat(keep))


def _points(rays: RaySet, t: torch.Tensor, keep: torch.Tensor) -> tuple[torch.Tensor, RaySet]:
    rays = rays.subset(keep)
    return rays.origins[:, None, :] + rays.dirs[:, None, :] * t[keep][..., None], rays


@dataclasses.dataclass
class DistillTerm:
    """One supervised head: fixed sample points (R, k, 3), targets (R, C), and the head."""

    name: str
    points: torch.Tensor
    targets: torch.Tensor
    predict: Callable[[torch.Tensor], torch.Tensor]  # world points (N, 3) -> (N, C)


def make_optimizer(params, lr: float) -> torch.optim.Optimizer:
    """Adam as in nerfstudio (eps 1e-15), fused (one kernel over all tensors)."""
    params = [p for p in params if p.requires_grad]
    try:
        return torch.optim.Adam(params, lr=lr, eps=1e-15, fused=bool(params))
    except (RuntimeError, TypeError):  # a device without fused Adam
        return torch.optim.Adam(params, lr=lr, eps=1e-15)


class _StopForward(Exception):
    """Raised by the recorder once every compacted encoding of a term has been evaluated."""


@dataclasses.dataclass
class _CompactTable:
    """The rows of one hash table that fixed training points touch, trained in place of the table."""

    encoding: HashEncoding
    rows: torch.Tensor  # (M,) int64 rows of encoding.table
    param: torch.nn.Parameter  # (M, F) their values, trained
    corners: dict[int, tuple[torch.Tensor, torch.Tensor]]  # term -> (R, k L 8) int32 compact rows, weights

    def replay(self, term: int, batch: torch.Tensor) -> Callable[[HashEncoding, torch.Tensor], torch.Tensor]:
        idx, w = self.corners[term]
        levels = self.encoding.config.num_levels
        idx = idx.index_select(0, batch).to(torch.int64).reshape(-1, levels, 8)
        w = w.index_select(0, batch).reshape(-1, levels, 8)

        def encode(_enc: HashEncoding, x: torch.Tensor) -> torch.Tensor:
            if x.shape[0] != idx.shape[0] or x.requires_grad:
                raise RuntimeError("a compacted hash encoding was called with points other than its batch")
            return interpolate(self.param, idx, w)

        return encode

    def write_back(self) -> None:
        with torch.no_grad():
            self.encoding.table.index_copy_(0, self.rows, self.param.detach().to(self.encoding.table.dtype))


def _compact_tables(params: list[torch.nn.Parameter], terms: list[DistillTerm], device,
                    chunk: int = 16384) -> list[_CompactTable]:
    """Compact trainable tables for the hash encodings the terms' heads evaluate once per point.

    Exactness: with fixed points only the rows at their cell corners ever get a gradient, and Adam
    without weight decay leaves a row whose gradient has always been zero unchanged; so Adam on
    the gathered rows, scattered back afterwards, is dense Adam on the table. The corner rows and
    trilinear weights of every point are computed once here instead of at every step, and kept on the
    table's device (no host-to-device copy per step on a GPU: 4 B + 4 B per point, level and corner).
    """
    trainable = {id(p) for p in params}
    calls: dict[int, dict[HashEncoding, int]] = {}
    for ti, term in enumerate(terms):  # which encodings does each term evaluate, how often?
        owner = getattr(term.predict, "__self__", None)
        encs = [m for m in owner.modules() if isinstance(m, HashEncoding) and id(m.table) in trainable] \
            if isinstance(owner, torch.nn.Module) else []
        counts = dict.fromkeys(encs, 0)

        def count(enc: HashEncoding, x: torch.Tensor) -> torch.Tensor:
            counts[enc] += 1
            return interpolate(enc.table, *enc.corners(x))

        _with_replay(encs, count, lambda: term.predict(term.points[:1].reshape(-1, 3).to(device)))
        calls[ti] = counts
    # an encoding evaluated more than once by some term cannot be replayed: it stays dense
    usable = [e for e in {e for c in calls.values() for e in c}
              if all(c.get(e, 0) <= 1 for c in calls.values()) and any(c.get(e, 0) for c in calls.values())]
    recorded: dict[HashEncoding, dict[int, tuple[list, list]]] = {e: {} for e in usable}
    for ti, term in enumerate(terms):
        encs = [e for e in usable if calls[ti].get(e)]
        if not encs:
            continue
        for s in range(0, term.points.shape[0], chunk):
            left = [len(encs)]

            def record(enc: HashEncoding, x: torch.Tensor) -> torch.Tensor:
                idx, w = enc.corners(x)
                store = recorded[enc].setdefault(ti, ([], []))
                store[0].append(idx.to(torch.int32))
                store[1].append(w)
                left[0] -= 1
                if left[0] == 0:
                    raise _StopForward
                return interpolate(enc.table, idx, w)

            pts = term.points[s:s + chunk]
            _with_replay(encs, record, lambda: term.predict(pts.reshape(-1, 3).to(device)))
    tables = []
    for enc, per_term in recorded.items():
        idx = {ti: torch.cat(i) for ti, (i, _) in per_term.items()}
        table_device = enc.table.device
        used = torch.zeros(enc.table.shape[0], dtype=torch.bool, device=table_device)
        for i in idx.values():
            used[i.reshape(-1).long()] = True
        rows = used.nonzero().reshape(-1)
        remap = torch.full((enc.table.shape[0],), -1, dtype=torch.int32, device=table_device)
        remap[rows] = torch.arange(rows.numel(), dtype=torch.int32, device=table_device)
        corners = {}
        for ti, (_, w) in per_term.items():
            rays = terms[ti].points.shape[0]
            corners[ti] = (remap.index_select(0, idx[ti].reshape(-1)).reshape(rays, -1), torch.cat(w).reshape(rays, -1))
        param = torch.nn.Parameter(enc.table.detach()[rows].clone())
        tables.append(_CompactTable(enc, rows, param, corners))
    return tables


def _with_replay(encodings: list[HashEncoding], replay, run: Callable[[], object]) -> None:
    """``run()`` without gradients while ``encodings`` evaluate through ``replay``; stops at ``_StopForward``."""
    for e in encodings:
        e.replay = replay
    try:
        with torch.no_grad():
            run()
    except _StopForward:
        pass
    finally:
        for e in encodings:
            e.replay = None


@retained_heap()
def distill(params, terms: list[DistillTerm], steps: int, rays_per_batch: int, lr: float,
            device: torch.device | str, progress: bool = True, desc: str = "distil",
            seed: int = 0, compact_tables: bool = True) -> list[float]:
    """Adam on the mean squared error of every term; lr decays x0.1 over the run. Returns the loss history.

    With ``compact_tables`` the hash tables of the terms' heads are trained through a compact
    copy of the rows the points touch (exactly the same result, much less work per step).
    """
    params = [p for p in params if p.requires_grad]
    # on the training device once, not a batch's copy per step
    terms = [dataclasses.replace(t, points=t.points.to(device), targets=t.targets.to(device))
             for t in terms if t.points.shape[0] > 0]
    tables = _compact_tables(params, terms, device) if compact_tables and steps > 0 else []
    replaced = {id(t.encoding.table) for t in tables}
    opt = make_optimizer([p for p in params if id(p) not in replaced] + [t.param for t in tables], lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.1 ** (s / max(steps, 1)))
    gen = torch.Generator().manual_seed(seed)
    history = []
    bar = tqdm(range(steps), desc=desc, disable=not progress, leave=False)
    try:
        for step in bar:
            loss = torch.zeros((), device=device)
            for ti, term in enumerate(terms):
                idx = torch.randint(0, term.points.shape[0], (min(rays_per_batch, term.points.shape[0]),),
                                    generator=gen).sort().values.to(device)  # sorted: nearby table rows
                for t in tables:
                    t.encoding.replay = t.replay(ti, idx) if ti in t.corners else None
                pts = term.points.index_select(0, idx)
                pred = term.predict(pts.reshape(-1, 3)).reshape(*pts.shape[:2], -1).mean(1)
                loss = loss + torch.mean((pred - term.targets.index_select(0, idx).float()) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            history.append(loss.detach())
            if step % READBACK_EVERY == 0 or step == steps - 1:
                bar.set_postfix(loss=f"{float(history[-1]):.4g}")
    finally:
        for t in tables:
            t.encoding.replay = None
            t.write_back()
    return torch.stack(history).tolist() if history else []
