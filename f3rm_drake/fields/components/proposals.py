"""Proposal sampling (mip-NeRF 360, as nerfstudio's nerfacto) for a field on a box.

Small density-only hash-grid networks propose where along a ray the field's weight lies: the first
is evaluated at uniform samples between the ray's entry into the box and its exit, each next one at
samples drawn from the previous one's (annealed, padded) weight histogram, and the field at samples
drawn from the last one's. The interlevel loss trains each proposal's weights to bound the field's
from above; the field needs no empty-space grid to train. Samples are dense: ``(rays, K + 1)`` bin
edges per level, sorted along each ray.
"""

from __future__ import annotations

import dataclasses

import torch

from f3rm_drake.fields.components.encodings import HashEncodingConfig, hash_encoding
from f3rm_drake.fields.components.heads import mlp
from f3rm_drake.fields.components.rendering import composite_weights


@dataclasses.dataclass
class ProposalConfig:
    """nerfacto's proposal sampler: two density networks (5 x 2 hash grids, 2^17, up to 128 then 256
    cells, one hidden layer of 16), 256 then 96 proposal samples and 48 field samples per ray, weight
    annealing over the first 1000 steps (slope 10), histogram padding 0.01, interlevel loss weight 1."""

    grids: tuple[HashEncodingConfig, ...] = (HashEncodingConfig(5, 2, 17, 16, 128, init_scale=1e-4),
                                             HashEncodingConfig(5, 2, 17, 16, 256, init_scale=1e-4))
    hidden_dim: int = 16
    samples: tuple[int, ...] = (256, 96)  # the uniform samples of the first network, the PDF samples of the next
    field_samples: int = 48
    histogram_padding: float = 0.01
    anneal_steps: int = 1000
    anneal_slope: float = 10.0
    interlevel_weight: float = 1.0

    def __post_init__(self) -> None:
        self.grids = tuple(HashEncodingConfig(**g) if isinstance(g, dict) else g for g in self.grids)
        self.samples = tuple(self.samples)
        if len(self.samples) != len(self.grids) or not self.grids:
            raise ValueError(f"ProposalConfig: one sample count per proposal network, not {self.samples} for "
                             f"{len(self.grids)} networks")

    def anneal(self, step: int) -> float:
        """The exponent the proposal weights are raised to before sampling at ``step`` (nerfstudio's
        schedule: 0 at the start, 1 from ``anneal_steps`` on)."""
        x = min(max(step / max(self.anneal_steps, 1), 0.0), 1.0)
        return self.anneal_slope * x / ((self.anneal_slope - 1) * x + 1)


class ProposalNetwork(torch.nn.Module):
    """Density only: hash grid + one small hidden layer; sigma = ``density_scale`` exp(raw - 1), as the field's."""

    def __init__(self, grid: HashEncodingConfig, hidden_dim: int, density_scale: float) -> None:
        super().__init__()
        self.grid = hash_encoding(grid)
        self.mlp = mlp(self.grid.output_dim, hidden_dim, 1, 1)
        self.density_scale = float(density_scale)

    def forward(self, x01: torch.Tensor) -> torch.Tensor:
        return torch.exp((self.mlp(self.grid(x01))[:, 0] - 1.0).clamp(-15.0, 15.0)) * self.density_scale


def packed(edges: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Dense bins ``edges`` (R, K + 1) as packed samples: ``ray_idx`` (R K,), midpoints and widths (R K,)."""
    r, k = edges.shape[0], edges.shape[1] - 1
    ray_idx = torch.arange(r, device=edges.device).repeat_interleave(k)
    return ray_idx, (0.5 * (edges[:, 1:] + edges[:, :-1])).reshape(-1), (edges[:, 1:] - edges[:, :-1]).reshape(-1)


def dense_weights(sigma: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Volume-rendering weights (R, K) of densities ``sigma`` (R K,) at the bins ``edges`` (R, K + 1)."""
    ray_idx, _, delta = packed(edges)
    return composite_weights(sigma, delta, ray_idx, edges.shape[0]).view(edges.shape[0], -1)


def uniform_edges(near: torch.Tensor, far: torch.Tensor, k: int, generator: torch.Generator | None) -> torch.Tensor:
    """(R, k + 1) edges of k equal bins on [near, far]; with a ``generator`` each ray's inner edges are
    jittered by one random fraction of a bin (nerfstudio's single jitter)."""
    s = torch.linspace(0.0, 1.0, k + 1, device=near.device)[None].expand(near.shape[0], -1)
    if generator is not None:
        mid = 0.5 * (s[:, 1:] + s[:, :-1])
        lower, upper = torch.cat([s[:, :1], mid], 1), torch.cat([mid, s[:, -1:]], 1)
        s = lower + (upper - lower) * torch.rand(near.shape[0], 1, generator=generator).to(near.device)
    return near[:, None] + (far - near)[:, None] * s


def pdf_edges(edges: torch.Tensor, weights: torch.Tensor, k: int, padding: float,
              generator: torch.Generator | None) -> torch.Tensor:
    """(R, k + 1) edges drawn from the histogram ``weights`` (R, K) on ``edges`` (R, K + 1) by inverting its
    CDF (``padding`` added to every bin; stratified with one jitter per ray when a ``generator`` is given,
    else at the bins' centres). No gradient."""
    with torch.no_grad():
        w = weights + padding
        pdf = w / w.sum(-1, keepdim=True).clamp(min=1e-5)
        cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1).clamp(max=1.0)], -1)
        n = k + 1
        u = torch.linspace(0.0, 1.0 - 1.0 / n, n, device=edges.device)[None].expand(edges.shape[0], -1)
        if generator is not None:
            u = u + torch.rand(edges.shape[0], 1, generator=generator).to(edges.device) / n
        else:
            u = u + 0.5 / n
        u = u.contiguous()
        idx = torch.searchsorted(cdf, u, right=True)
        below, above = (idx - 1).clamp(0, cdf.shape[1] - 1), idx.clamp(0, cdf.shape[1] - 1)
        c0, c1 = cdf.gather(1, below), cdf.gather(1, above)
        b0, b1 = edges.gather(1, below), edges.gather(1, above)
        frac = torch.nan_to_num((u - c0) / (c1 - c0), 0.0).clamp(0.0, 1.0)
        return b0 + frac * (b1 - b0)


def propose(networks: torch.nn.ModuleList, config: ProposalConfig, points01, near: torch.Tensor, far: torch.Tensor,
            anneal: float, generator: torch.Generator | None) -> tuple[torch.Tensor, list[torch.Tensor],
                                                                     list[torch.Tensor]]:
    """The field's bin edges (R, field_samples + 1) between ``near`` and ``far`` (R,), and each proposal
    level's edges and weights (for ``interlevel_loss``). ``points01(ray_idx, t)``: the points at distances
    ``t`` (M,) along the rays ``ray_idx`` (M,), normalised to the box, and whether they lie in it."""
    edges = uniform_edges(near, far, config.samples[0], generator)
    level_edges, level_weights = [], []
    counts = list(config.samples[1:]) + [config.field_samples]
    for net, k in zip(networks, counts):
        ray_idx, t, _ = packed(edges)
        x01, inside = points01(ray_idx, t)
        sigma = torch.where(inside, net(x01), torch.zeros_like(t))
        w = dense_weights(sigma, edges)
        level_edges.append(edges)
        level_weights.append(w)
        edges = pdf_edges(edges, w.detach() ** anneal, k, config.histogram_padding, generator)
    return edges, level_edges, level_weights


def _outer(t0: torch.Tensor, t1: torch.Tensor, y1: torch.Tensor) -> torch.Tensor:
    """For each bin of the edges ``t0`` (R, K0 + 1): the sum of the weights ``y1`` (R, K1) of the bins of
    ``t1`` (R, K1 + 1) that overlap it (mip-NeRF 360's outer measure)."""
    cy1 = torch.cat([torch.zeros_like(y1[:, :1]), torch.cumsum(y1, -1)], -1)
    last = y1.shape[1] - 1
    lo = (torch.searchsorted(t1[:, :-1].contiguous(), t0[:, :-1].contiguous(), right=True) - 1).clamp(0, last)
    hi = torch.searchsorted(t1[:, 1:].contiguous(), t0[:, 1:].contiguous(), right=True).clamp(0, last)
    return cy1[:, 1:].gather(1, hi) - cy1[:, :-1].gather(1, lo)


def interlevel_loss(field_edges: torch.Tensor, field_weights: torch.Tensor, level_edges: list[torch.Tensor],
                    level_weights: list[torch.Tensor]) -> torch.Tensor:
    """mip-NeRF 360's proposal loss: the field's weight (held fixed) a proposal level's envelope misses, squared
    over the weight, summed over levels (mean over bins)."""
    w = field_weights.detach()
    loss = field_weights.new_zeros(())
    for edges, weights in zip(level_edges, level_weights):
        envelope = _outer(field_edges.detach(), edges, weights)
        loss = loss + torch.mean((w - envelope).clamp(min=0) ** 2 / (w + torch.finfo(w.dtype).eps))
    return loss
