"""Field components: the hash encoding (against a direct reference), its tiny-cuda-nn backend, heads, and
distillation with compact tables."""

from __future__ import annotations

import sys
import types

import pytest
import torch

from f3rm_drake.fields import load_field
from f3rm_drake.fields.components.encodings import HashEncoding, HashEncodingConfig, resolve_hash_backend
from f3rm_drake.fields.components.heads import FieldHead, HeadConfig, color_head_config
from f3rm_drake.fields.distill import DistillTerm, distill
from f3rm_drake.fields.fusion import FusionField
from f3rm_drake.fields.scene import save_field


def _reference_hash_encoding(enc: HashEncoding, x: torch.Tensor) -> torch.Tensor:
    """Direct per-level, per-corner Instant-NGP encoding (independent of the vectorised code)."""
    cfg, primes, table = enc.config, (1, 2654435761, 805459861), 2 ** enc.config.log2_table_size
    out = []
    for level in range(cfg.num_levels):
        r = int(enc.resolutions[level])
        pos = x * r
        base = pos.detach().floor().clamp(max=r - 1)
        frac = pos - base
        acc = 0
        for corner in range(8):
            c = torch.tensor([(corner >> k) & 1 for k in range(3)])
            v = base.long() + c
            if (r + 1) ** 3 <= table:
                i = v[:, 0] + (r + 1) * v[:, 1] + (r + 1) ** 2 * v[:, 2]
            else:
                i = ((v[:, 0] * primes[0]) ^ (v[:, 1] * primes[1]) ^ (v[:, 2] * primes[2])) % table
            weight = torch.where(c.bool(), frac, 1 - frac).prod(-1)
            acc = acc + weight[:, None] * enc.table[i + enc._offsets[level]]
        out.append(acc)
    return torch.cat(out, -1)


@pytest.mark.parametrize("config, index_dtype", [
    (HashEncodingConfig(6, 2, 12, 4, 64, init_scale=1.0), torch.int32),  # dense and hashed levels
    (HashEncodingConfig(2, 2, 21, 1024, 2048, init_scale=1.0), torch.int64)])  # too big for int32 hashing
def test_hash_encoding_matches_reference_and_is_differentiable_in_points(config, index_dtype):
    enc = HashEncoding(config)
    assert enc.corners(torch.rand(2, 3))[0].dtype == index_dtype
    if index_dtype == torch.int32:
        assert 0 < enc._num_dense < config.num_levels  # both indexing modes exercised
    x = torch.rand(300, 3, dtype=torch.float32, requires_grad=True)
    out, ref = enc(x), _reference_hash_encoding(enc, x)
    torch.testing.assert_close(out, ref)
    g, g_table = torch.autograd.grad(out.square().sum(), [x, enc.table])
    g_ref, g_table_ref = torch.autograd.grad(ref.square().sum(), [x, enc.table])
    torch.testing.assert_close(g, g_ref, rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(g_table, g_table_ref)
    assert g.abs().sum() > 0 and g_table.abs().sum() > 0
    # the gradient is the derivative: central differences inside one cell
    x0 = torch.full((1, 3), 0.3131)
    eps = 1e-4
    for axis in range(3):
        dx = torch.zeros(1, 3)
        dx[0, axis] = eps
        with torch.no_grad():
            fd = (enc(x0 + dx).sum() - enc(x0 - dx).sum()) / (2 * eps)
        xg = x0.clone().requires_grad_(True)
        ag = torch.autograd.grad(enc(xg).sum(), xg)[0][0, axis]
        assert abs(float(fd) - float(ag)) < 1e-2 * max(1.0, abs(float(ag)))


class _FakeTcnnEncoding(torch.nn.Module):
    """``tinycudann.Encoding``'s interface (flat ``params``, ``n_output_dims``), a linear map for its kernels."""

    def __init__(self, n_input_dims, encoding_config, seed=1337, dtype=None) -> None:
        super().__init__()
        self.encoding_config, self.dtype = encoding_config, dtype
        self.n_output_dims = encoding_config["n_levels"] * encoding_config["n_features_per_level"]
        self.params = torch.nn.Parameter(torch.zeros(n_input_dims * self.n_output_dims))

    def forward(self, x):
        return x @ self.params.view(x.shape[1], -1)


@pytest.fixture
def fake_tcnn(monkeypatch):
    module = types.ModuleType("tinycudann")
    module.Encoding = _FakeTcnnEncoding
    monkeypatch.setitem(sys.modules, "tinycudann", module)
    return module


def test_auto_hash_backend_is_tiny_cuda_nn_only_on_cuda_where_it_imports(fake_tcnn, monkeypatch):
    assert resolve_hash_backend("auto", "cuda") == "tcnn"
    assert resolve_hash_backend("auto", "cpu") == "torch"
    assert resolve_hash_backend("torch", "cuda") == "torch"
    with pytest.raises(ValueError, match="CUDA only"):
        resolve_hash_backend("tcnn", "cpu")
    monkeypatch.setitem(sys.modules, "tinycudann", None)  # not installed
    assert resolve_hash_backend("auto", "cuda") == "torch"
    with pytest.raises(ImportError, match="tiny-cuda-nn"):
        resolve_hash_backend("tcnn", "cuda")
    with pytest.raises(ValueError, match="backend"):
        HashEncodingConfig(backend="cutlass")


def test_a_tiny_cuda_nn_head_gets_the_configured_grid_and_its_scene_needs_cuda(fake_tcnn, tmp_path, monkeypatch):
    config = HeadConfig()  # the paper's feature grid: 12 levels x 8, 2^19, 16..128
    head = FieldHead(config.with_hash_backend("tcnn"), 5)
    enc = head.grid.encoding
    assert enc.encoding_config == {"otype": "HashGrid", "n_levels": 12, "n_features_per_level": 8,
                                   "log2_hashmap_size": 19, "base_resolution": 16,
                                   "per_level_scale": pytest.approx(8 ** (1 / 11))}
    assert enc.dtype == torch.float32 and head.grid.output_dim == 96
    assert 0 < float(enc.params.detach().abs().max()) <= 1e-4  # initialised as the torch grid
    assert float(HashEncoding(config.hash_grid).resolutions[-1]) == 128  # the same levels in both backends
    head(torch.rand(7, 3)).sum().backward()
    assert enc.params.grad.abs().sum() > 0
    field = FusionField("rgb", 4, [[0.0, 0.0, 0.0], [0.1, 0.1, 0.1]], (4, 4, 4), 0.016, 2000.0, 0.0015,
                        color_head_config().with_hash_backend("tcnn"), None)
    save_field(field, tmp_path / "scene")
    with pytest.raises(ValueError, match="tiny-cuda-nn.*device='cuda'"):
        load_field(tmp_path / "scene", "cpu")
    monkeypatch.setitem(sys.modules, "tinycudann", None)
    with pytest.raises(ImportError, match="tinycudann"):
        load_field(tmp_path / "scene", "cuda")


class _TwoHeads(torch.nn.Module):
    """A feature head (hashed and dense levels + frequencies) and a sigmoid colour head."""

    def __init__(self) -> None:
        super().__init__()
        self.f = FieldHead(HeadConfig(HashEncodingConfig(4, 2, 10, 4, 32, init_scale=1e-2), num_frequencies=2,
                                      hidden_dim=16), 5)
        self.c = FieldHead(HeadConfig(HashEncodingConfig(3, 2, 9, 8, 64), num_frequencies=0, hidden_dim=8,
                                      num_layers=1), 3)

    def feature(self, x):
        return self.f(x)

    def color(self, x):
        return torch.sigmoid(self.c(x))


def test_compact_table_distillation_equals_dense_adam():
    torch.manual_seed(0)
    dense, compact = _TwoHeads(), _TwoHeads()
    compact.load_state_dict(dense.state_dict())
    init = {k: v.clone() for k, v in dense.state_dict().items()}
    pts_f, pts_c = torch.rand(300, 2, 3) * 0.5, torch.rand(250, 2, 3) * 0.5  # only part of the grid is touched
    tgt_f, tgt_c = torch.randn(300, 5), torch.rand(250, 3)
    for model, compact_tables in ((dense, False), (compact, True)):
        terms = [DistillTerm("f", pts_f, tgt_f, model.feature), DistillTerm("c", pts_c, tgt_c, model.color)]
        distill(list(model.parameters()), terms, 30, 64, 1e-2, "cpu", progress=False, compact_tables=compact_tables)
    for name, value in compact.state_dict().items():
        torch.testing.assert_close(value, dense.state_dict()[name], rtol=1e-5, atol=1e-8, msg=name)
    for head in (compact.f, compact.c):
        assert head.grid.replay is None
        table = head.grid.table.detach()
        changed = (table != init[("f" if head is compact.f else "c") + ".grid.table"]).any(-1)
        assert 0 < int(changed.sum()) < table.shape[0]  # trained rows, and untouched rows left as they were
