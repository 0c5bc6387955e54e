"""DINO ViT-S/8 dense features through timm: stride 4, last-layer keys.

The 8x8 patch-embedding convolution runs with stride 4 (overlapping patches),
the positional embedding's grid part is resized bicubically to the resulting
grid (CLS entry kept), blocks 0..10 run as usual, and the output is the key
facet of block 11: ``norm1`` then the key part of the fused ``qkv`` linear,
heads concatenated (384-d), CLS dropped (as dino-vit-features, used by F3RM).
"""

from __future__ import annotations

import functools
import os

import torch
import torch.nn.functional as F

from f3rm_drake.teachers.imports import guard_triton
from f3rm_drake.teachers.preprocess import interpolate_pos_embed
from f3rm_drake.teachers.weights import Weights


@functools.lru_cache(maxsize=2)
def load_timm_vit(arch: str, weights: Weights, device: str = "cpu") -> torch.nn.Module:
    """The timm model ``arch`` with ``weights``, eval mode, built once per process."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    guard_triton()
    import timm

    if weights.source == "random":
        with torch.random.fork_rng(devices=[]):  # built on the CPU: only its generator is seeded (and restored)
            torch.default_generator.manual_seed(0)
            model = timm.create_model(arch, pretrained=False, num_classes=0)
    else:
        try:
            model = timm.create_model(arch, pretrained=True, num_classes=0,
                                      pretrained_cfg_overlay={"file": str(weights.path)})
        except Exception as e:
            raise RuntimeError(f"cannot load {weights.path} into timm {arch}: {e}") from e
    return model.eval().requires_grad_(False).to(device)


class DINOKeys(torch.nn.Module):
    """Dense key-facet features of a timm DINO ``VisionTransformer``."""

    def __init__(self, vit: torch.nn.Module, stride: int = 4, layer: int = 11) -> None:
        super().__init__()
        self.vit = vit
        self.stride = stride
        self.layer = layer
        size = vit.patch_embed.img_size
        patch = vit.patch_embed.patch_size
        self.native_grid = (size[0] // patch[0], size[1] // patch[1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised (B, 3, h, w) -> (B, (h - 8) // s + 1, (w - 8) // s + 1, 384)."""
        vit = self.vit
        proj = vit.patch_embed.proj
        x = F.conv2d(x, proj.weight, proj.bias, stride=self.stride)
        b, c, hf, wf = x.shape
        x = x.flatten(2).transpose(1, 2)
        pos = interpolate_pos_embed(vit.pos_embed[0], self.native_grid, (hf, wf))
        x = torch.cat([vit.cls_token.to(x.dtype).expand(b, 1, c), x], dim=1) + pos.to(x.dtype)
        x = vit.norm_pre(vit.pos_drop(x))
        for block in vit.blocks[: self.layer]:
            x = block(x)
        qkv = vit.blocks[self.layer].attn.qkv
        keys = F.linear(vit.blocks[self.layer].norm1(x[:, 1:]), qkv.weight[c: 2 * c],
                        None if qkv.bias is None else qkv.bias[c: 2 * c])
        return keys.reshape(b, hf, wf, c)


def build_dino(spec, weights: Weights, device: str | torch.device) -> torch.nn.Module:
    """The dense network of the ``dino-vits8`` teacher."""
    vit = load_timm_vit(spec.arch, weights, str(device))
    prep = spec.preprocessing
    return DINOKeys(vit, stride=prep.stride, layer=len(vit.blocks) - 1).to(memory_format=torch.channels_last)
