"""MaskCLIP dense features from open_clip CLIP models, and the CLIP text tower.

ViT (``MaskCLIPViT``): all blocks but the last run as usual (with the
positional embedding's grid part resized bicubically to the image's patch
grid, CLS entry kept); on the last block only ``ln_1``, the value part of the
fused qkv ``in_proj`` and ``out_proj`` are applied (no attention, no residual,
no MLP); the CLS token is dropped and ``ln_post`` and ``proj`` applied. Output
is not normalised.

ResNet (``MaskCLIPResNet``): the trunk runs as usual; in the attention pool
the mean token is prepended, the (resized) positional embedding added, and each
token goes through the value projection then the output projection ``c_proj``
(no attention); the mean token is dropped.
"""

from __future__ import annotations

import functools
import os
from typing import Sequence

import torch
import torch.nn.functional as F

from f3rm_drake.teachers.imports import guard_triton
from f3rm_drake.teachers.preprocess import interpolate_pos_embed
from f3rm_drake.teachers.weights import Weights


@functools.lru_cache(maxsize=4)
def load_open_clip(arch: str, weights: Weights, device: str = "cpu") -> torch.nn.Module:
    """The open_clip model ``arch`` with ``weights`` (OpenAI QuickGELU variant),
    in eval mode on ``device``; built once per process."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    guard_triton()
    import open_clip

    if weights.source == "random":
        with torch.random.fork_rng(devices=[]):  # built on the CPU: only its generator is seeded (and restored)
            torch.default_generator.manual_seed(0)
            model = open_clip.create_model(arch, pretrained=None, force_quick_gelu=True)
    else:
        model = open_clip.create_model(arch, pretrained=None, force_quick_gelu=True)
        try:
            open_clip.load_checkpoint(model, str(weights.path))
        except Exception as e:
            raise RuntimeError(f"cannot load {weights.path} into open_clip {arch}: {e}; is it an "
                               f"open_clip {arch} state dict (e.g. open_clip_pytorch_model.bin)?") from e
    return model.eval().requires_grad_(False).to(device)


class MaskCLIPViT(torch.nn.Module):
    """Dense MaskCLIP features of an open_clip ``VisionTransformer``."""

    def __init__(self, visual: torch.nn.Module) -> None:
        super().__init__()
        self.visual = visual

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised (B, 3, h, w) images -> (B, h // p, w // p, output_dim)."""
        v = self.visual
        x = v.conv1(x)
        b, c, hf, wf = x.shape
        x = x.flatten(2).transpose(1, 2)
        cls = v.class_embedding.to(x.dtype).expand(b, 1, c)
        pos = interpolate_pos_embed(v.positional_embedding, v.grid_size, (hf, wf))
        x = torch.cat([cls, x], dim=1) + pos.to(x.dtype)
        x = v.ln_pre(x)
        for block in v.transformer.resblocks[:-1]:
            x = block(x)
        last = v.transformer.resblocks[-1]
        w_v = last.attn.in_proj_weight[2 * c:]
        b_v = last.attn.in_proj_bias[2 * c:]
        x = last.attn.out_proj(F.linear(last.ln_1(x[:, 1:]), w_v, b_v))
        x = v.ln_post(x) @ v.proj
        return x.reshape(b, hf, wf, -1)


class MaskCLIPResNet(torch.nn.Module):
    """Dense MaskCLIP features of an open_clip ``ModifiedResNet``."""

    def __init__(self, visual: torch.nn.Module) -> None:
        super().__init__()
        self.visual = visual

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised (B, 3, h, w) images -> (B, Hf, Wf, output_dim) (total stride 32)."""
        v = self.visual
        x = v.layer4(v.layer3(v.layer2(v.layer1(v.stem(x)))))
        b, c, hf, wf = x.shape
        x = x.flatten(2).transpose(1, 2)
        x = torch.cat([x.mean(dim=1, keepdim=True), x], dim=1)
        pool = v.attnpool
        x = x + interpolate_pos_embed(pool.positional_embedding, v.grid_size, (hf, wf)).to(x.dtype)
        x = pool.c_proj(pool.v_proj(x))
        return x[:, 1:].reshape(b, hf, wf, -1)


def build_maskclip(spec, weights: Weights, device: str | torch.device) -> torch.nn.Module:
    """The dense network of a ``maskclip-vit`` / ``maskclip-resnet`` teacher."""
    model = load_open_clip(spec.arch, weights, str(device))
    net = MaskCLIPViT(model.visual) if spec.family == "maskclip-vit" else MaskCLIPResNet(model.visual)
    return net.to(memory_format=torch.channels_last)


class CLIPTextEncoder:
    """texts -> (n, D) L2-normalised CLIP text embeddings on ``device``."""

    def __init__(self, arch: str, weights: Weights, device: str | torch.device = "cpu") -> None:
        guard_triton()
        import open_clip

        self.device = torch.device(device)
        self.model = load_open_clip(arch, weights, str(self.device))
        self.tokenizer = open_clip.get_tokenizer(arch)
        self.feature_dim = int(self.model.visual.output_dim)

    def __call__(self, texts: Sequence[str]) -> torch.Tensor:
        if isinstance(texts, str):
            raise TypeError("pass a list of strings, not a single string")
        tokens = self.tokenizer(list(texts)).to(self.device)
        with torch.inference_mode():
            emb = self.model.encode_text(tokens).float()
        return F.normalize(emb, dim=-1).clone()
