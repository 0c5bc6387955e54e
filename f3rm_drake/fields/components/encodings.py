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


class _Interpolate(torch.autograd.Function):
    """Sum over each row of ``w * table[idx]`` ((M, 8) rows and weights -> (M, F)): the forward is one
    ``embedding_bag`` (no (M, 8, F) gather), the backward one ``index_add_`` into the table, and a
    gather for the weights' gradient only when the points need one."""

    @staticmethod
    def forward(ctx, table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(table, idx, w)
        return torch.nn.functional.embedding_bag(idx, table, per_sample_weights=w.to(table.dtype), mode="sum")

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        table, idx, w = ctx.saved_tensors
        grad_table = grad_w = None
        if ctx.needs_input_grad[0]:
            rows = (w.to(grad.dtype)[:, :, None] * grad[:, None, :]).reshape(-1, grad.shape[1])
            # int64 rows: index_add_ with int32 ones takes a path 5x slower on the CPU
            grad_table = torch.zeros_like(table, dtype=grad.dtype).index_add_(0, idx.reshape(-1).long(), rows)
        if ctx.needs_input_grad[2]:
            feats = table.index_select(0, idx.reshape(-1)).reshape(*idx.shape, table.shape[1])
            grad_w = torch.bmm(feats.to(grad.dtype), grad[:, :, None])[..., 0].to(w.dtype)
        return grad_table, None, grad_w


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
        self._num_dense = sum(dense)  # resolutions grow, so the dense levels are the first ones
        assert all(dense[:self._num_dense]) and not any(dense[self._num_dense:])
        self._table_size = table
        # Indices in int32 where nothing can overflow (half the memory traffic of int64): a hashed
        # corner's coordinate (<= res) times its prime reduced modulo the table size keeps the hash's
        # low bits exact, since the table size is a power of two.
        small = (max(resolutions) + 1) * table < 2**31 and offsets[-1] < 2**31
        itype = torch.int32 if small else torch.int64
        primes = [p % table for p in _PRIMES] if small else list(_PRIMES)
        self.register_buffer("_offsets", torch.tensor(offsets[:-1], dtype=itype), persistent=False)
        # Dense levels: a vertex's index is base + cx + s cy + s^2 cz, s = res + 1.
        strides = torch.tensor([[1, r + 1, (r + 1) ** 2] for r in resolutions], dtype=torch.int64)
        corners = torch.tensor([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.int64)
        self.register_buffer("_strides", strides.to(itype), persistent=False)
        self.register_buffer("_corner_rows", (strides @ corners.T + self._offsets[:, None]).to(itype),
                             persistent=False)  # (L, 8): each corner's row offset at base 0, level offset included
        self.register_buffer("_primes", torch.tensor(primes, dtype=itype), persistent=False)
        self.register_buffer("_bits", torch.arange(2, dtype=itype), persistent=False)
        self.table = torch.nn.Parameter(
            (torch.rand(offsets[-1], cfg.features_per_level) * 2 - 1) * cfg.init_scale)
        #: When set, ``forward(x)`` returns ``replay(self, x)`` instead (see ``fields.distill``: compact tables).
        self.replay: Callable[["HashEncoding", torch.Tensor], torch.Tensor] | None = None

    @property
    def output_dim(self) -> int:
        return self.config.num_levels * self.config.features_per_level

    def corners(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows (N, L, 8) of each point's cell corners per level (int32, or int64 for tables too big
        for it), and their trilinear weights (N, L, 8) (corner c = cx + 2 cy + 4 cz; differentiable in ``x``)."""
        n, cfg = x.shape[0], self.config
        res = self.resolutions[None, :, None]
        pos = x.clamp(0.0, 1.0).unsqueeze(1) * res  # (N, L, 3)
        base = pos.detach().floor().clamp(max=res - 1)
        frac = pos - base  # gradients reach x through the trilinear weights
        w1 = torch.stack([1 - frac, frac], dim=-1)  # (N, L, 3, 2)
        w = (w1[:, :, 0, None, None, :] * w1[:, :, 1, None, :, None] * w1[:, :, 2, :, None, None])
        w = w.reshape(n, cfg.num_levels, 8)
        b = base.to(self._offsets.dtype)
        parts = []
        nd = self._num_dense
        if nd:
            s = self._strides[:nd]
            flat = b[:, :nd, 0] * s[:, 0] + b[:, :nd, 1] * s[:, 1] + b[:, :nd, 2] * s[:, 2]  # (N, Ld)
            parts.append(flat[..., None] + self._corner_rows[:nd])
        if nd < cfg.num_levels:
            v = (b[:, nd:, :, None] + self._bits) * self._primes[:, None]  # (N, Lh, 3, 2)
            hashed = v[:, :, 0, None, None, :] ^ v[:, :, 1, None, :, None] ^ v[:, :, 2, :, None, None]
            hashed = (hashed & (self._table_size - 1)).reshape(n, cfg.num_levels - nd, 8)
            parts.append(hashed + self._offsets[nd:, None])
        return (torch.cat(parts, 1) if len(parts) > 1 else parts[0]), w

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
    out = _Interpolate.apply(table, idx.reshape(n * levels, corners), w.reshape(n * levels, corners))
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
