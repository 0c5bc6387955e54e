"""Teacher preprocessing as pure functions: resize, normalise, grid size, cell -> pixel.

Everything here is computable without building a model, so the feature-grid
size of any teacher for any image size is known up front (paper Table 3)::

    >>> TEACHERS["clip-vit-l14-336"].preprocessing.grid_size(1280, 720)
    (42, 24)

Cell -> pixel mapping. An image of W x H pixels is resized so that its shorter
side is ``short_side`` (the longer one is ``int(short_side * long / short)``,
as torchvision's ``Resize``), giving w x h pixels; the network then sees
windows of ``patch`` pixels every ``stride`` pixels from the top-left corner
(the right/bottom remainder that fits no whole window is not seen). Feature
cell (i, j) is centred on resized pixel coordinate
(x, y) = (stride * j + patch / 2, stride * i + patch / 2) (pixel centres at
integer + 0.5), i.e. on original pixel coordinate::

    u = (W / w) * stride * j + (W / w) * patch / 2
    v = (H / h) * stride * i + (H / h) * patch / 2

which is ``FeatureMaps.cell_to_pixel = [[sx * stride, sx * patch / 2],
[sy * stride, sy * patch / 2]]`` with sx = W / w, sy = H / h. For ResNets
(``grid_rule="resnet"``) patch = stride = 32 is the total stride of the
network; the cell's centre is then the centre of its 32-px block (its true
receptive field is much larger).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn.functional as F

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class Preprocessing:
    """How a teacher turns a W x H image into a grid of cells.

    ``short_side``: resize target of the shorter side (bicubic, antialiased),
    None for no resize. ``patch``/``stride``: window size and step in resized
    pixels. ``grid_rule``: "conv" (a ``patch`` x ``patch`` convolution with
    stride ``stride``: n = (L - patch) // stride + 1) or "resnet" (the CLIP
    ModifiedResNet: a stride-2 3x3 stem conv with padding 1, then four 2x
    average pools: n = ceil(L / 2) // 16). ``mean``/``std``: per-channel
    normalisation of [0, 1] RGB (None: none).
    """

    short_side: int | None
    patch: int
    stride: int
    grid_rule: str = "conv"
    mean: tuple[float, float, float] | None = None
    std: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.grid_rule not in ("conv", "resnet"):
            raise ValueError(f"unknown grid_rule {self.grid_rule!r} (use 'conv' or 'resnet')")

    def resized_size(self, width: int, height: int) -> tuple[int, int]:
        """(w, h) of the image the network sees."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        if self.short_side is None:
            return width, height
        s = self.short_side
        if width <= height:
            return s, int(s * height / width)
        return int(s * width / height), s

    def grid_size(self, width: int, height: int) -> tuple[int, int]:
        """(Wf, Hf): feature-grid columns and rows for a ``width`` x ``height`` image."""
        w, h = self.resized_size(width, height)

        def cells(n: int) -> int:
            if self.grid_rule == "resnet":
                return math.ceil(n / 2) // 16
            return (n - self.patch) // self.stride + 1 if n >= self.patch else 0

        wf, hf = cells(w), cells(h)
        if wf < 1 or hf < 1:
            raise ValueError(f"a {width}x{height} image is too small for this teacher "
                             f"(resized to {w}x{h}, window {self.patch} px)")
        return wf, hf

    def cell_to_pixel(self, width: int, height: int) -> np.ndarray:
        """(2, 2) affine map from cell (column j, row i) to image pixel (u, v); see module doc."""
        w, h = self.resized_size(width, height)
        sx, sy = width / w, height / h
        return np.array([[sx * self.stride, sx * self.patch / 2.0],
                         [sy * self.stride, sy * self.patch / 2.0]])

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def images_to_tensor(images: np.ndarray | torch.Tensor, device: str | torch.device) -> torch.Tensor:
    """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) uint8 on ``device`` (channels-last memory)."""
    x = torch.as_tensor(images)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"expected (B, H, W, 3) RGB images, got shape {tuple(x.shape)}")
    if x.dtype != torch.uint8:
        raise ValueError(f"expected uint8 images, got {x.dtype}")
    return x.to(device, non_blocking=True).permute(0, 3, 1, 2)


def preprocess(images: torch.Tensor, prep: Preprocessing) -> torch.Tensor:
    """Resizes (shorter side, bicubic, antialiased, no centre crop) and normalises.

    ``images``: (B, 3, H, W) uint8, or float in [0, 1]. On CPU uint8 images
    are resized in uint8 (as PIL does in CLIP's own preprocessing; ~30x faster
    than in float). Returns (B, 3, h, w) float32 in channels-last memory order.
    """
    _, _, height, width = images.shape
    w, h = prep.resized_size(width, height)
    x = images
    if x.dtype == torch.uint8 and x.device.type != "cpu":
        x = x.float().div_(255.0)
    if (w, h) != (width, height):
        x = F.interpolate(x, size=(h, w), mode="bicubic", align_corners=False, antialias=True)
    x = x.float().div_(255.0) if x.dtype == torch.uint8 else x.clamp(0.0, 1.0)
    if prep.mean is not None:
        mean = torch.tensor(prep.mean, device=x.device, dtype=x.dtype).view(1, 3, 1, 1)
        std = torch.tensor(prep.std, device=x.device, dtype=x.dtype).view(1, 3, 1, 1)
        x = (x - mean) / std
    return x.contiguous(memory_format=torch.channels_last)


def interpolate_pos_embed(pos_embed: torch.Tensor, src_grid: tuple[int, int],
                          dst_grid: tuple[int, int]) -> torch.Tensor:
    """Resamples a (1 + h0 * w0, C) positional embedding to (1 + h * w, C).

    ``src_grid``/``dst_grid`` are (rows, columns). The first (CLS) entry is
    kept; the grid part is interpolated bicubically (align_corners=False), so
    at the native size it is returned unchanged.
    """
    h0, w0 = src_grid
    h, w = dst_grid
    if pos_embed.shape[0] != 1 + h0 * w0:
        raise ValueError(f"positional embedding has {pos_embed.shape[0]} entries, expected 1 + {h0}x{w0}")
    cls, grid = pos_embed[:1], pos_embed[1:]
    grid = grid.reshape(1, h0, w0, -1).permute(0, 3, 1, 2).float()
    grid = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False)
    grid = grid.permute(0, 2, 3, 1).reshape(h * w, -1).to(pos_embed.dtype)
    return torch.cat([cls, grid], dim=0)
