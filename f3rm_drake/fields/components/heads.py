"""Small field heads: an encoding of the (normalised) point followed by an MLP."""

from __future__ import annotations

import dataclasses

import torch

from f3rm_drake.fields.components.encodings import FrequencyEncoding, HashEncodingConfig, hash_encoding


@dataclasses.dataclass
class HeadConfig:
    """Hash grid (``None`` for none) + frequency encoding (0 for none) + ReLU MLP.

    Defaults: the F3RM feature head (12 x 8 hash grid, 2^19, 16..128, 6 frequencies, 64 x 2).
    """

    hash_grid: HashEncodingConfig | None = dataclasses.field(default_factory=HashEncodingConfig)
    num_frequencies: int = 6
    hidden_dim: int = 64
    num_layers: int = 2

    @classmethod
    def from_dict(cls, d: dict) -> "HeadConfig":
        d = dict(d)
        grid = d.pop("hash_grid", None)
        return cls(hash_grid=HashEncodingConfig(**grid) if grid is not None else None, **d)

    def with_hash_backend(self, backend: str) -> "HeadConfig":
        """This head with its hash grid (if any) in ``backend`` (see ``encodings.HASH_BACKENDS``)."""
        if self.hash_grid is None:
            return self
        return dataclasses.replace(self, hash_grid=dataclasses.replace(self.hash_grid, backend=backend))


def color_head_config() -> HeadConfig:
    """A smaller, finer grid for colour: 8 levels x 4 features, 2^18, 16..512, MLP 64 x 1."""
    return HeadConfig(HashEncodingConfig(8, 4, 18, 16, 512), num_frequencies=0, hidden_dim=64, num_layers=1)


def frequency_feature_head() -> HeadConfig:
    """The feature head the authors' release most likely ran: frequency encoding only (no hash grid)."""
    return HeadConfig(hash_grid=None, num_frequencies=6)


def mlp(in_dim: int, hidden_dim: int, num_layers: int, out_dim: int) -> torch.nn.Sequential:
    """``num_layers`` hidden ReLU layers of ``hidden_dim`` then a linear layer to ``out_dim``."""
    layers: list[torch.nn.Module] = []
    d = in_dim
    for _ in range(num_layers):
        layers += [torch.nn.Linear(d, hidden_dim), torch.nn.ReLU()]
        d = hidden_dim
    layers.append(torch.nn.Linear(d, out_dim))
    return torch.nn.Sequential(*layers)


class FieldHead(torch.nn.Module):
    """Maps points in [0, 1]^3 to ``out_dim`` values (no output activation)."""

    def __init__(self, config: HeadConfig, out_dim: int) -> None:
        super().__init__()
        if config.hash_grid is None and config.num_frequencies <= 0:
            raise ValueError("a field head needs a hash grid or a frequency encoding")
        self.config = config
        self.out_dim = out_dim
        self.grid = hash_encoding(config.hash_grid) if config.hash_grid is not None else None
        self.freq = FrequencyEncoding(config.num_frequencies) if config.num_frequencies > 0 else None
        in_dim = (self.grid.output_dim if self.grid else 0) + (self.freq.output_dim if self.freq else 0)
        self.mlp = mlp(in_dim, config.hidden_dim, config.num_layers, out_dim)

    def encode(self, x01: torch.Tensor) -> torch.Tensor:
        parts = []
        if self.grid is not None:
            parts.append(self.grid(x01))
        if self.freq is not None:
            parts.append(self.freq(x01 * 2.0 - 1.0))
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    def forward(self, x01: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.encode(x01))

    def hidden(self, x01: torch.Tensor) -> torch.Tensor:
        """Activations of the last hidden layer (the 'intermediate' baseline feature)."""
        return self.mlp[:-1](self.encode(x01))
