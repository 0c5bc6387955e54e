"""The nerf's geometry: proposal sampling against an analytic sphere, held-out depth on the synthetic scan."""

from __future__ import annotations

import torch

from f3rm_drake.fields.components.encodings import HashEncodingConfig
from f3rm_drake.fields.components.proposals import (ProposalConfig, ProposalNetwork, dense_weights, interlevel_loss,
                                                    packed, propose, uniform_edges)
from f3rm_drake.fields.distill import make_optimizer

SPHERE_CENTRE, SPHERE_RADIUS, SPHERE_SIGMA = torch.tensor([0.5, 0.5, 0.5]), 0.2, 2000.0  # box [0, 1]^3, m


def _sphere_rays(n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rays from a camera at (0.5, -0.6, 0.5) through the sphere's disc, and their true hit distances."""
    origin = torch.tensor([0.5, -0.6, 0.5])
    target = SPHERE_CENTRE + (torch.rand(n, 3, generator=generator) - 0.5) * torch.tensor([0.25, 0.0, 0.25])
    dirs = torch.nn.functional.normalize(target - origin, dim=-1)
    oc = origin - SPHERE_CENTRE
    b = dirs @ oc
    hit = -b - torch.sqrt(b ** 2 - (oc @ oc - SPHERE_RADIUS ** 2))
    return origin.expand(n, 3), dirs, hit


def _sphere_density(x: torch.Tensor) -> torch.Tensor:
    return torch.where((x - SPHERE_CENTRE).norm(dim=-1) < SPHERE_RADIUS, SPHERE_SIGMA, 0.0)


def test_proposal_samples_concentrate_at_the_surface_of_an_analytic_sphere():
    """Proposal networks trained by the interlevel loss alone on the weights of a known opaque sphere put the
    field's samples at its surface: the rendered distance is within 3 mm of the true hit (uniform bins of the
    same count are a centimetre off) and most of the samples lie within 2 cm of it."""
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    config = ProposalConfig(grids=(HashEncodingConfig(4, 2, 12, 8, 32), HashEncodingConfig(4, 2, 12, 8, 64)),
                            samples=(64, 32), field_samples=16, anneal_steps=50)
    nets = torch.nn.ModuleList([ProposalNetwork(g, config.hidden_dim, 1.0) for g in config.grids])
    opt = make_optimizer(nets.parameters(), 1e-2)
    near, far = torch.full((256,), 0.5), torch.full((256,), 1.6)

    def points01(origins, dirs):
        return lambda ray_idx, t: (origins[ray_idx] + dirs[ray_idx] * t[:, None], torch.ones_like(t, dtype=torch.bool))

    def field_weights(origins, dirs, edges):
        ray_idx, t, _ = packed(edges)
        return dense_weights(_sphere_density(origins[ray_idx] + dirs[ray_idx] * t[:, None]), edges)

    for step in range(150):
        o, d, _ = _sphere_rays(256, gen)
        edges, level_edges, level_weights = propose(nets, config, points01(o, d), near, far, config.anneal(step), gen)
        loss = interlevel_loss(edges, field_weights(o, d, edges), level_edges, level_weights)
        opt.zero_grad()
        loss.backward()
        opt.step()
    o, d, hit = _sphere_rays(256, gen)
    with torch.no_grad():
        edges, _, _ = propose(nets, config, points01(o, d), near, far, 1.0, None)
    uniform = uniform_edges(near, far, config.field_samples, None)

    def rendered_distance(e):
        w = field_weights(o, d, e)
        return (w * 0.5 * (e[:, 1:] + e[:, :-1])).sum(-1) / w.sum(-1).clamp(min=1e-6)

    err = (rendered_distance(edges) - hit).abs().median()
    err_uniform = (rendered_distance(uniform) - hit).abs().median()
    assert err < 0.003 and err_uniform > 0.008, (err, err_uniform)
    mids = 0.5 * (edges[:, 1:] + edges[:, :-1])
    assert ((mids - hit[:, None]).abs() < 0.02).float().mean() > 0.5


def test_the_proposal_sampler_trains_the_nerf(tmp_path):
    """Stage 1 with ``sampler="proposal"`` (small proposal networks) fits the synthetic scan: held-out PSNR
    2 dB above the untrained field's after 40 steps."""
    from f3rm_drake.fields import train_field
    from f3rm_drake.fields.components.heads import HeadConfig
    from f3rm_drake.fields.nerf import NerfConfig
    from f3rm_drake.fields.synthetic import write_synthetic_scan

    scan = write_synthetic_scan(tmp_path / "scan", views=12, width=80, height=45)
    proposal = ProposalConfig(grids=(HashEncodingConfig(4, 2, 12, 8, 32), HashEncodingConfig(4, 2, 12, 8, 64)),
                              samples=(48, 24), field_samples=16)
    cfg = NerfConfig(density_grid=HashEncodingConfig(8, 2, 14, 8, 128), hidden_dim=32, feature_head=HeadConfig(),
                     rays_per_batch=256, render_samples=64, occupancy_resolution=16, warmup_steps=16,
                     occupancy_every=8, max_image_width=40, background="learned", box_margin=0.0,
                     sampler="proposal", proposal=proposal, feature_steps=0)
    untrained = train_field(scan, "density", "nerf", config=NerfConfig(**{**cfg.__dict__, "steps": 0}),
                            progress=False)
    trained = train_field(scan, "density", "nerf", config=NerfConfig(**{**cfg.__dict__, "steps": 40}),
                          progress=False)
    assert trained.metrics["psnr"] >= untrained.metrics["psnr"] + 2.0, (trained.metrics, untrained.metrics)
