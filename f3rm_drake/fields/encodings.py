"""Input encodings for field MLPs (pure PyTorch, differentiable w.r.t. the points).

- :class:`HashEncoding`: the Instant-NGP multi-resolution hash encoding
  (trilinear interpolation of per-level feature tables; a level whose grid fits
  its table is indexed densely, larger levels through the spatial hash).
- :class:`TcnnHashEncoding`: the same grid (levels, features, table size, resolutions) through
  tiny-cuda-nn's fused CUDA kernels, where ``tinycudann`` is importable (``backend="tcnn"``;
  ``resolve_hash_backend("auto", device)`` picks it on CUDA). It keeps tiny-cuda-nn's own vertex
  layout and hash, so its weights do not load into :class:`HashEncoding` or back.
- :class:`FrequencyEncoding`: NeRF positional encoding sin/cos(2^k pi x).

All take points normalised to the unit cube [0, 1]^3, shape (N, 3).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import torch

#: Instant-NGP's spatial-hash primes (the first is 1 for memory coherence).
_PRIMES = (1, 2654435761, 805459861)

#: Implementations of the hash grid: "torch" (:class:`HashEncoding`), "tcnn" (:class:`TcnnHashEncoding`).
HASH_BACKENDS = ("torch", "tcnn")


@dataclasses.dataclass
class HashEncodingConfig:
    """Multi-resolution hash grid. Defaults: the F3RM feature grid."""

    num_levels: int = 12
    features_per_level: int = 8
    log2_table_size: int = 19
    min_resolution: int = 16
    max_resolution: int = 128
    init_scale: float = 1e-4
    backend: str = "torch"  # one of HASH_BACKENDS ("tcnn": tiny-cuda-nn, CUDA only)

    def __post_init__(self) -> None:
        if self.backend not in HASH_BACKENDS:
            raise ValueError(f"hash grid backend must be one of {HASH_BACKENDS}, not {self.backend!r}")

    @property
    def growth(self) -> float:
        """Resolution factor between consecutive levels."""
        return math.exp(math.log(self.max_resolution / self.min_resolution) / max(self.num_levels - 1, 1))


class _GatherRows(torch.autograd.Function):
    """``table[idx]`` whose backward is one ``index_add_`` (much faster on CPU)."""

    @staticmethod
    def forward(ctx, table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(idx)
        ctx.table_shape = table.shape
        return table.index_select(0, idx)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (idx,) = ctx.saved_tensors
        out = torch.zeros(ctx.table_shape, dtype=grad.dtype, device=grad.device)
        return out.index_add_(0, idx, grad), None


class HashEncoding(torch.nn.Module):
    """(N, 3) points in [0, 1]^3 -> (N, num_levels * features_per_level)."""

    def __init__(self, config: HashEncodingConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or HashEncodingConfig()
        if cfg.num_levels < 1 or cfg.min_resolution < 1 or cfg.max_resolution < cfg.min_resolution:
            raise ValueError(f"invalid hash encoding config {cfg}")
        growth = cfg.growth
        table = 2 ** cfg.log2_table_size
        resolutions, sizes, dense = [], [], []
        for level in range(cfg.num_levels):
            res = int(math.floor(cfg.min_resolution * growth**level + 1e-6))
            verts = (res + 1) ** 3
            resolutions.append(res)
            dense.append(verts <= table)
            sizes.append(min(verts, table))
        offsets = [0]
        for s in sizes:
            offsets.append(offsets[-1] + s)
        self.register_buffer("resolutions", torch.tensor(resolutions, dtype=torch.float32), persistent=False)
        self.register_buffer("_offsets", torch.tensor(offsets[:-1], dtype=torch.int64), persistent=False)
        self._dense_levels = [i for i, d in enumerate(dense) if d]
        self._hashed_levels = [i for i, d in enumerate(dense) if not d]
        self._table_size = table
        # Dense levels: a vertex's index is base + cx + s cy + s^2 cz, s = res + 1.
        strides = torch.tensor([[1, r + 1, (r + 1) ** 2] for r in resolutions], dtype=torch.int64)
        corners = torch.tensor([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.int64)
        self.register_buffer("_strides", strides, persistent=False)
        self.register_buffer("_corner_offsets", strides @ corners.T, persistent=False)  # (L, 8)
        self.register_buffer("_primes", torch.tensor(_PRIMES, dtype=torch.int64), persistent=False)
        self.table = torch.nn.Parameter(
            (torch.rand(offsets[-1], cfg.features_per_level) * 2 - 1) * cfg.init_scale)
        #: When set, ``forward(x)`` returns ``replay(self, x)`` instead (see ``distill.CompactHashTraining``).
        self.replay: Callable[["HashEncoding", torch.Tensor], torch.Tensor] | None = None

    @property
    def output_dim(self) -> int:
        return self.config.num_levels * self.config.features_per_level

    def corners(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows (N, L, 8) int64 of each point's cell corners per level, and their trilinear weights
        (N, L, 8) (corner c = cx + 2 cy + 4 cz; differentiable in ``x``)."""
        n, cfg = x.shape[0], self.config
        res = self.resolutions[None, :, None]
        pos = x.clamp(0.0, 1.0).unsqueeze(1) * res  # (N, L, 3)
        base = pos.detach().floor().clamp(max=res - 1)
        frac = pos - base  # gradients reach x through the trilinear weights
        w1 = torch.stack([1 - frac, frac], dim=-1)  # (N, L, 3, 2)
        w = (w1[:, :, 0, None, None, :] * w1[:, :, 1, None, :, None] * w1[:, :, 2, :, None, None])
        w = w.reshape(n, cfg.num_levels, 8)
        b = base.long()
        idx = torch.empty(n, cfg.num_levels, 8, dtype=torch.int64, device=x.device)
        if self._dense_levels:
            d = self._dense_levels
            flat = (b[:, d] * self._strides[d]).sum(-1)  # (N, Ld)
            idx[:, d] = flat[..., None] + self._corner_offsets[d]
        if self._hashed_levels:
            h = self._hashed_levels
            v = b[:, h, :, None] + torch.arange(2, device=x.device)  # (N, Lh, 3, 2)
            v = v * self._primes[:, None]
            hashed = v[:, :, 0, None, None, :] ^ v[:, :, 1, None, :, None] ^ v[:, :, 2, :, None, None]
            idx[:, h] = (hashed & (self._table_size - 1)).reshape(n, len(h), 8)
        return idx + self._offsets[:, None], w

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.replay is not None:
            return self.replay(self, x)
        idx, w = self.corners(x)
        return interpolate(self.table, idx, w)


def _import_tcnn():
    try:
        import tinycudann
    except Exception as e:  # ImportError, or its CUDA libraries failing to load
        raise ImportError(f"the 'tcnn' hash grid backend needs tiny-cuda-nn's PyTorch bindings (`import tinycudann` "
                          f"failed: {e}); install them on a CUDA machine (pip install "
                          f"git+https://github.com/NVlabs/tiny-cuda-nn/#subdirectory=bindings/torch) or use the "
                          f"'torch' backend") from e
    return tinycudann


def resolve_hash_backend(backend: str, device: str | torch.device) -> str:
    """The hash grid implementation to train with: ``"auto"`` is tiny-cuda-nn on CUDA where ``tinycudann``
    imports, else torch; ``"tcnn"`` is checked to be usable on ``device``."""
    cuda = torch.device(device).type == "cuda"
    if backend == "auto":
        if not cuda:
            return "torch"
        try:
            _import_tcnn()
        except ImportError:
            return "torch"
        return "tcnn"
    if backend not in HASH_BACKENDS:
        raise ValueError(f"hash grid backend must be 'auto' or one of {HASH_BACKENDS}, not {backend!r}")
    if backend == "tcnn":
        if not cuda:
            raise ValueError(f"the 'tcnn' hash grid backend runs on CUDA only, not on {device!r}")
        _import_tcnn()
    return backend


class TcnnHashEncoding(torch.nn.Module):
    """(N, 3) points in [0, 1]^3 -> (N, num_levels * features_per_level) through tiny-cuda-nn's HashGrid
    (fp32 parameters, initialised uniform in +-``init_scale`` as :class:`HashEncoding`)."""

    def __init__(self, config: HashEncodingConfig) -> None:
        super().__init__()
        tcnn = _import_tcnn()
        self.config = cfg = config
        self.encoding = tcnn.Encoding(3, {
            "otype": "HashGrid", "n_levels": cfg.num_levels, "n_features_per_level": cfg.features_per_level,
            "log2_hashmap_size": cfg.log2_table_size, "base_resolution": cfg.min_resolution,
            "per_level_scale": cfg.growth}, dtype=torch.float32)
        with torch.no_grad():  # drawn on the CPU, so that its seed decides them
            self.encoding.params.copy_((torch.rand(self.encoding.params.shape) * 2 - 1) * cfg.init_scale)

    @property
    def output_dim(self) -> int:
        return self.config.num_levels * self.config.features_per_level

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.encoding(x.clamp(0.0, 1.0).contiguous()).float()


def hash_encoding(config: HashEncodingConfig) -> HashEncoding | TcnnHashEncoding:
    """The hash grid of ``config`` in its backend's implementation."""
    return TcnnHashEncoding(config) if config.backend == "tcnn" else HashEncoding(config)


def interpolate(table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Sum over the last axis of ``w * table[idx]``: (N, L, 8) rows and weights -> (N, L * F)."""
    n, levels, corners = idx.shape
    feats = _GatherRows.apply(table, idx.reshape(-1)).reshape(n * levels, corners, table.shape[1])
    out = torch.bmm(w.reshape(n * levels, 1, corners).to(feats.dtype), feats)
    return out.reshape(n, levels * table.shape[1])


class FrequencyEncoding(torch.nn.Module):
    """x -> [x, sin(2^k pi x), cos(2^k pi x) for k < num_frequencies]."""

    def __init__(self, num_frequencies: int = 6, include_input: bool = True, in_dim: int = 3) -> None:
        super().__init__()
        self.num_frequencies = num_frequencies
        self.include_input = include_input
        self.in_dim = in_dim
        self.register_buffer("_freqs", math.pi * 2.0 ** torch.arange(num_frequencies, dtype=torch.float32),
                             persistent=False)

    @property
    def output_dim(self) -> int:
        return self.in_dim * (2 * self.num_frequencies + int(self.include_input))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scaled = (x.unsqueeze(-1) * self._freqs).flatten(-2)
        parts = [torch.sin(scaled), torch.cos(scaled)]
        if self.include_input:
            parts.insert(0, x)
        return torch.cat(parts, dim=-1)
