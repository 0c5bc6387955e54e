"""The LSeg-style objective of ``sim-lseg``: per-cell contrastive cross-entropy over text embeddings.

Each feature cell (i, j) of a stride-8 grid takes the target of the pixel it is centred on,
(8 j + 4, 8 i + 4); its logits are ``exp(logit_scale) * <feature, text_k>`` over the embeddings
of every description of the data set (those in view and all others as negatives), and the loss
is their cross-entropy, cells without a target left out. With ``balance`` = p > 0 each cell is
weighted by ``n_k ** -p``, ``n_k`` the cells of its description in the batch (p = 1: every
description in the batch weighs the same, however many pixels it covers; p = 0: the plain mean, where
the table and background, most of every image, dominate). The temperature is learned (CLIP's
parametrisation, the scale clamped at ``MAX_LOGIT_SCALE``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from f3rm_drake.teachers.training.data import IGNORE

MAX_LOGIT_SCALE = math.log(100.0)


def cell_targets(targets: torch.Tensor, stride: int = 8) -> torch.Tensor:
    """(B, h, w) per-pixel targets -> (B, h // stride, w // stride) targets of the cells' centre pixels."""
    h, w = targets.shape[-2:]
    half = stride // 2
    return targets[:, half::stride, half::stride][:, : h // stride, : w // stride]


def cell_logits(features: torch.Tensor, text: torch.Tensor, logit_scale: torch.Tensor) -> torch.Tensor:
    """(B, Hc, Wc, D) unit features, (K, D) unit text embeddings -> (B, K, Hc, Wc) scaled cosines."""
    scale = logit_scale.float().clamp(max=MAX_LOGIT_SCALE).exp()
    return scale * torch.einsum("bhwd,kd->bkhw", features.float(), text.float())


def contrastive_loss(features: torch.Tensor, text: torch.Tensor, logit_scale: torch.Tensor,
                     targets: torch.Tensor, balance: float = 0.0) -> torch.Tensor:
    """Weighted mean cross-entropy of the cells with a target (module doc); ``targets`` (B, Hc, Wc)
    vocabulary indices or IGNORE."""
    logits = cell_logits(features, text, logit_scale)
    if balance == 0:
        return F.cross_entropy(logits, targets, ignore_index=IGNORE)
    valid = targets != IGNORE
    losses = F.cross_entropy(logits, targets, ignore_index=IGNORE, reduction="none")[valid]
    counts = torch.bincount(targets[valid], minlength=text.shape[0]).float()
    weights = counts[targets[valid]] ** -balance
    return (losses * weights).sum() / weights.sum().clamp(min=1e-12)


def cell_accuracy(features: torch.Tensor, text: torch.Tensor, targets: torch.Tensor) -> tuple[int, int]:
    """(cells whose most similar description is their target, cells with a target)."""
    predicted = torch.einsum("bhwd,kd->bhwk", features.float(), text.float()).argmax(-1)
    valid = targets != IGNORE
    return int((predicted[valid] == targets[valid]).sum()), int(valid.sum())
