"""Teachers: MaskCLIP and DINO against independent computations, grids, the
sim-oracle, weights errors and the feature cache (random weights, tiny inputs)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from f3rm_drake.data.camera import CameraIntrinsics
from f3rm_drake.data.scan import ScanWriter
from f3rm_drake.teachers import (TEACHERS, CorruptCacheError, MissingWeightsError, extract_features,
                                 get_teacher, get_text_encoder, load_features)
from f3rm_drake.teachers.cache import cache_dir
from f3rm_drake.teachers.clip import MaskCLIPResNet, MaskCLIPViT, load_open_clip
from f3rm_drake.teachers.dino import DINOKeys, load_timm_vit
from f3rm_drake.teachers.preprocess import interpolate_pos_embed
from f3rm_drake.teachers.weights import Weights

RANDOM = Weights("random", None, "random-init:seed0")
LABELS = {
    "0": {"object": "background", "part": "background", "description": "background", "category": "background"},
    "50": {"object": "table", "part": "table", "description": "a wooden table", "category": "table"},
    "100": {"object": "mug_0", "part": "body", "description": "a red ceramic mug", "category": "mug"},
    "101": {"object": "mug_0", "part": "handle", "description": "the handle of a red ceramic mug",
            "category": "mug handle"},
}


def write_scan(out, n=2, width=64, height=48, seed=0):
    """A small scan: background on top, table below, a mug (body + handle) on 8-px cells."""
    rng = np.random.default_rng(seed)
    labels = np.zeros((height, width), np.uint16)
    labels[height // 2:] = 50
    labels[16:40, 16:40] = 100
    labels[24:32, 40:48] = 101
    intr = CameraIntrinsics.from_fov(width, height, 1.0)
    with ScanWriter(out, intr) as w:
        for i in range(n):
            X = np.eye(4)
            X[:3, 3] = [0.1 * i, 0.0, 0.5]
            w.add_frame(rng.integers(0, 255, (height, width, 3), dtype=np.uint8), X, labels=labels)
        w.ground_truth = {"format": "f3rm-drake-ground-truth", "version": 1, "labels": LABELS}
    return out


@pytest.fixture
def scan(tmp_path):
    return write_scan(tmp_path / "scan")


def layer_norm(x, ln):
    """LayerNorm written out per token."""
    mu = x.mean(-1, keepdim=True)
    var = ((x - mu) ** 2).mean(-1, keepdim=True)
    return (x - mu) / torch.sqrt(var + ln.eps) * ln.weight + ln.bias


def capture_input(module):
    """Registers a pre-hook storing the first positional input of ``module``."""
    store = {}
    handle = module.register_forward_pre_hook(lambda m, args: store.__setitem__("x", args[0].detach()))
    return store, handle


# ---------------------------------------------------------------- pure functions

def test_grid_sizes_match_paper_table3_without_building_models():
    assert TEACHERS["dino-vits8"].grid_size(1280, 720) == (98, 55)
    assert TEACHERS["clip-vit-l14-336"].grid_size(1280, 720) == (42, 24)
    assert TEACHERS["clip-rn50x64"].grid_size(1280, 720) == (24, 14)


def test_cell_to_pixel_is_the_patch_centre():
    prep = TEACHERS["clip-vit-l14-336"].preprocessing
    a = prep.cell_to_pixel(1280, 720)
    # 1280x720 -> 597x336; cell (i=0, j=41) covers resized x in [574, 588).
    assert a[0, 0] * 41 + a[0, 1] == pytest.approx((41 * 14 + 7) * 1280 / 597)
    assert a[1, 0] * 23 + a[1, 1] == pytest.approx((23 * 14 + 7) * 720 / 336)
    dino = TEACHERS["dino-vits8"].preprocessing.cell_to_pixel(1280, 720)
    assert dino[0, 0] * 97 + dino[0, 1] == pytest.approx((97 * 4 + 4) * 1280 / 398)


def test_pos_embed_interpolation_is_identity_at_native_size_and_keeps_cls():
    pos = torch.randn(1 + 14 * 14, 32)
    assert torch.allclose(interpolate_pos_embed(pos, (14, 14), (14, 14)), pos, atol=1e-6)
    resized = interpolate_pos_embed(pos, (14, 14), (5, 9))
    assert resized.shape == (1 + 45, 32)
    assert torch.equal(resized[0], pos[0])
    # A constant grid stays constant at any size.
    const = torch.cat([pos[:1], torch.ones(196, 32)])
    assert torch.allclose(interpolate_pos_embed(const, (14, 14), (7, 20))[1:], torch.ones(140, 32), atol=1e-5)


# ---------------------------------------------------------------- MaskCLIP ViT / ResNet

def maskclip_vit_reference(visual, last_input):
    """MaskCLIP's last block from explicit matmuls with the in_proj / out_proj weights."""
    last = visual.transformer.resblocks[-1]
    c = last_input.shape[-1]
    w_v = last.attn.in_proj_weight.chunk(3, dim=0)[2]
    b_v = last.attn.in_proj_bias.chunk(3)[2]
    tokens = last_input[:, 1:]                               # drop CLS
    y = layer_norm(tokens, last.ln_1)
    y = torch.einsum("oc,btc->bto", w_v, y) + b_v
    y = torch.einsum("oc,btc->bto", last.attn.out_proj.weight, y) + last.attn.out_proj.bias
    y = layer_norm(y, visual.ln_post)
    assert y.shape[-1] == c
    return torch.einsum("btc,cd->btd", y, visual.proj)


@pytest.mark.parametrize("size", [(96, 160)])
def test_maskclip_vit_equals_independent_computation(size):
    visual = load_open_clip("ViT-B-16", RANDOM).visual
    h, w = size
    x = torch.randn(1, 3, h, w)
    grid = (h // 16, w // 16)
    # Reference front end: open_clip's own forward with the positional embedding
    # swapped for the resized one; capture the input of the last block.
    pos = interpolate_pos_embed(visual.positional_embedding, visual.grid_size, grid)
    store, handle = capture_input(visual.transformer.resblocks[-1])
    with torch.no_grad():
        torch.func.functional_call(visual, {"positional_embedding": pos}, (x,))
        handle.remove()
        expected = maskclip_vit_reference(visual, store["x"]).reshape(1, *grid, -1)
        got = MaskCLIPViT(visual)(x)
    assert got.shape == (1, *grid, 512)
    assert torch.allclose(got, expected, atol=1e-4, rtol=1e-4), (got - expected).abs().max()
    # The MaskCLIP output is not the plain last-block output (residual/MLP excluded).
    assert not torch.allclose(got[:, 0, 0], expected[:, 0, 1])


@pytest.mark.parametrize("size", [(224, 224), (128, 192)])
def test_maskclip_resnet_equals_independent_computation(size):
    visual = load_open_clip("RN50", RANDOM).visual
    x = torch.randn(1, 3, *size)
    hf, wf = size[0] // 32, size[1] // 32
    pool = visual.attnpool
    pos = interpolate_pos_embed(pool.positional_embedding, visual.grid_size, (hf, wf))
    # Reference trunk: open_clip's own forward (pool embedding swapped), captured at the pool.
    store, handle = capture_input(pool)
    with torch.no_grad():
        torch.func.functional_call(visual, {"attnpool.positional_embedding": pos}, (x,))
        handle.remove()
        got = MaskCLIPResNet(visual)(x)
    trunk = store["x"]
    expected = torch.empty(hf, wf, pool.c_proj.out_features)
    for i in range(hf):
        for j in range(wf):
            t = trunk[0, :, i, j] + pos[1 + i * wf + j]
            v = pool.v_proj.weight @ t + pool.v_proj.bias
            expected[i, j] = pool.c_proj.weight @ v + pool.c_proj.bias
    assert got.shape == (1, hf, wf, 1024)
    assert torch.allclose(got[0], expected, atol=1e-4, rtol=1e-4), (got[0] - expected).abs().max()


# ---------------------------------------------------------------- DINO

def dino_keys_reference(vit, last_input):
    """Key facet of the last block from the qkv weights, heads concatenated."""
    blk = vit.blocks[-1]
    b, n, c = last_input.shape
    heads = blk.attn.num_heads
    qkv = layer_norm(last_input, blk.norm1) @ blk.attn.qkv.weight.T + blk.attn.qkv.bias
    k = qkv.reshape(b, n, 3, heads, c // heads)[:, :, 1]     # (B, N, heads, head_dim)
    return k.reshape(b, n, c)[:, 1:]


def test_dino_keys_equal_independent_computation_at_native_stride():
    vit = load_timm_vit("vit_small_patch8_224.dino", RANDOM)
    x = torch.randn(1, 3, 224, 224)
    store, handle = capture_input(vit.blocks[-1])
    with torch.no_grad():
        vit(x)
        handle.remove()
        expected = dino_keys_reference(vit, store["x"]).reshape(1, 28, 28, 384)
        got = DINOKeys(vit, stride=8)(x)
    assert torch.allclose(got, expected, atol=1e-4, rtol=1e-4)


def test_dino_stride4_patches_equal_explicit_unfold():
    vit = load_timm_vit("vit_small_patch8_224.dino", RANDOM)
    h, w = 40, 56
    x = torch.randn(1, 3, h, w)
    hf, wf = (h - 8) // 4 + 1, (w - 8) // 4 + 1
    with torch.no_grad():
        patches = F.unfold(x, kernel_size=8, stride=4)[0].T   # (hf * wf, 3 * 64)
        proj = vit.patch_embed.proj
        tokens = patches @ proj.weight.reshape(384, -1).T + proj.bias
        pos = interpolate_pos_embed(vit.pos_embed[0], (28, 28), (hf, wf))
        t = torch.cat([vit.cls_token[0], tokens]) + pos
        t = t[None]
        for blk in vit.blocks[:-1]:
            t = blk(t)
        expected = dino_keys_reference(vit, t).reshape(1, hf, wf, 384)
        got = DINOKeys(vit, stride=4)(x)
    assert got.shape == (1, hf, wf, 384)
    assert torch.allclose(got, expected, atol=1e-4, rtol=1e-4)


def test_dino_checkpoint_file_loads_through_timm(tmp_path):
    random_vit = load_timm_vit("vit_small_patch8_224.dino", RANDOM)
    torch.save(random_vit.state_dict(), tmp_path / "dino.pth")
    teacher = get_teacher("dino-vits8", checkpoint=tmp_path / "dino.pth", dtype="fp32")
    assert teacher.weights.source == "file" and teacher.weights.identity != RANDOM.identity
    loaded = teacher.network.vit.state_dict()
    assert loaded.keys() == random_vit.state_dict().keys()
    assert all(torch.equal(v, loaded[k]) for k, v in random_vit.state_dict().items())
    assert teacher.network.vit is not random_vit


# ---------------------------------------------------------------- sim-oracle and text

def test_oracle_parts_share_one_embedding_and_mug_query_is_closest_to_mug(scan):
    fm = extract_features(scan, "sim-oracle", progress=False)
    assert fm.features.shape == (2, 6, 8, 384) and fm.features.dtype == np.float16
    assert fm.feature_dim == 384 and fm.image_size == (64, 48)
    f = torch.from_numpy(np.asarray(fm.features[0], dtype=np.float32))
    text = get_text_encoder("sim-oracle")
    desc = text(["a red ceramic mug", "a wooden table", "a mug"])
    # Cells (8 px) fully inside the mug body: rows 2..4, cols 2..4; table: rows 3..5, cols 0..1.
    body = f[2:5, 2:5].reshape(-1, 384)
    assert torch.allclose(body, desc[0].expand_as(body), atol=2e-3)
    table = f[3:6, 0:2].reshape(-1, 384)
    assert torch.allclose(table, desc[1].expand_as(table), atol=2e-3)
    q = desc[2]
    assert F.cosine_similarity(body, q[None]).min() > F.cosine_similarity(table, q[None]).max() + 0.1
    # The handle cell (rows 3, col 5) mixes nothing: its 8x8 block is all handle.
    assert F.cosine_similarity(f[3, 5][None], text(["the handle of a red ceramic mug"])).item() > 0.999


def test_text_encoders():
    with pytest.raises(ValueError, match="no text encoder"):
        get_text_encoder("dino-vits8")
    with pytest.raises(ValueError, match="no text encoder"):
        get_text_encoder("density")
    oracle = get_text_encoder("sim-oracle")
    e = oracle(["a mug", "coffee cup", "screwdriver"])
    assert e.shape == (3, 384) and torch.allclose(e.norm(dim=-1), torch.ones(3), atol=1e-5)
    assert e[0] @ e[1] > e[0] @ e[2]
    clip = get_text_encoder("clip-vit-b16", random_init=True)
    c = clip(["a mug", "a red mug"])
    assert c.shape == (2, 512) and clip.feature_dim == 512
    assert torch.allclose(c.norm(dim=-1), torch.ones(2), atol=1e-5)


# ---------------------------------------------------------------- weights and cache

def test_missing_weights_fail_before_any_work_with_a_clear_message(scan, tmp_path, monkeypatch, capsys):
    import huggingface_hub.constants

    from f3rm_drake.cli import main

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "empty-hf-cache"))
    monkeypatch.delenv("F3RM_CLIP_VIT_B16_CHECKPOINT", raising=False)
    monkeypatch.delenv("F3RM_WEIGHTS_DIR", raising=False)
    monkeypatch.delenv("F3RM_DOWNLOAD_WEIGHTS", raising=False)
    with pytest.raises(MissingWeightsError) as err:
        extract_features(scan, "clip-vit-b16", progress=False)
    msg = str(err.value)
    for needed in ("clip-vit-b16", "F3RM_CLIP_VIT_B16_CHECKPOINT", "F3RM_WEIGHTS_DIR",
                   "timm/vit_base_patch16_clip_224.openai", "--checkpoint", "--random-init"):
        assert needed in msg
    assert main(["features", "--data", str(scan), "--teacher", "clip-vit-b16"]) == 2
    assert "no weights for teacher 'clip-vit-b16'" in capsys.readouterr().err
    with pytest.raises(MissingWeightsError, match="does not exist"):
        get_teacher("clip-vit-b16", checkpoint=tmp_path / "nope.bin")
    assert not (scan / "features").exists()


def test_cache_is_reused_then_invalidated_by_weights_or_preprocessing(scan, monkeypatch):
    teacher = get_teacher("sim-oracle")
    first = extract_features(scan, teacher, progress=False)
    mtime = (cache_dir(scan, "sim-oracle") / "features.npy").stat().st_mtime_ns

    def boom(*a, **k):
        raise AssertionError("cache should have been reused")

    monkeypatch.setattr(teacher, "encode_frames", boom)
    again = extract_features(scan, teacher, progress=False)
    assert np.array_equal(first.features, again.features)
    monkeypatch.undo()

    changed = get_teacher("sim-oracle")
    changed.spec = dataclasses.replace(changed.spec, preprocessing=dataclasses.replace(
        changed.spec.preprocessing, patch=4, stride=4))
    assert extract_features(scan, changed, progress=False).features.shape == (2, 12, 16, 384)
    other_weights = get_teacher("sim-oracle")
    other_weights.weights = dataclasses.replace(other_weights.weights, identity="other")
    rebuilt = extract_features(scan, other_weights, progress=False)
    assert rebuilt.features.shape == (2, 6, 8, 384)
    assert (cache_dir(scan, "sim-oracle") / "features.npy").stat().st_mtime_ns != mtime
    assert np.array_equal(load_features(scan, "sim-oracle").features, first.features)
    # New label content: load_features refuses the stale cache, extract_features recomputes.
    import cv2
    label_path = scan / "labels" / "frame_00000.png"
    cv2.imwrite(str(label_path), np.full((48, 64), 50, np.uint16))
    with pytest.raises(CorruptCacheError, match="different scan content"):
        load_features(scan, "sim-oracle")
    table = np.asarray(extract_features(scan, "sim-oracle", progress=False).features[0], np.float32)
    assert np.allclose(table, table[0, 0], atol=1e-3)


def test_corrupt_or_truncated_cache_is_detected_and_rebuilt(scan, capsys):
    good = np.array(extract_features(scan, "sim-oracle", progress=False).features)
    path = cache_dir(scan, "sim-oracle") / "features.npy"
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptCacheError, match="checksum"):
        load_features(scan, "sim-oracle")
    assert np.array_equal(extract_features(scan, "sim-oracle").features, good)
    assert "rebuilding" in capsys.readouterr().out
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CorruptCacheError, match="truncated"):
        load_features(scan, "sim-oracle")
    assert np.array_equal(extract_features(scan, "sim-oracle", progress=False).features, good)
    assert np.array_equal(load_features(scan, "sim-oracle").features, good)


def test_image_teacher_end_to_end_random_init(scan, monkeypatch):
    fm = extract_features(scan, "clip-vit-b16", random_init=True, progress=False)
    teacher = get_teacher("clip-vit-b16", random_init=True)
    monkeypatch.setattr(teacher, "encode_frames", lambda *a: pytest.fail("cache not reused"))
    assert np.array_equal(extract_features(scan, teacher, progress=False).features, fm.features)
    # 64x48 -> 298x224 -> 18x14 patches.
    assert fm.features.shape == (2, 14, 18, 512)
    assert fm.features.shape[1:3][::-1] == TEACHERS["clip-vit-b16"].grid_size(64, 48)
    u, v = fm.pixel_centres()
    assert u[0, 0] == pytest.approx(8 * 64 / 298) and v[-1, 0] == pytest.approx((13 * 16 + 8) * 48 / 224)
    assert np.isfinite(np.asarray(fm.features, dtype=np.float32)).all()
    with pytest.raises(ValueError, match="field baseline"):
        extract_features(scan, "density")


def test_cli_lists_teachers_and_writes_oracle_features(scan, capsys):
    from f3rm_drake.cli import main

    assert main(["teachers"]) == 0
    out = capsys.readouterr().out
    for name in TEACHERS:
        assert name in out
    assert "PRIVILEGED" in out and "98x55" in out and "42x24" in out
    assert main(["features", "--data", str(scan), "--teacher", "sim-oracle", "--no-progress"]) == 0
    assert "PRIVILEGED" in capsys.readouterr().out
    assert load_features(scan, "sim-oracle").features.shape == (2, 6, 8, 384)


@pytest.mark.parametrize("native_bf16, device, expected", [
    (True, "cpu", "fp32,bf16"), (False, "cpu", "fp32"), (False, "cuda", "fp32,fp16")])
def test_the_teacher_bench_times_the_dtype_teachers_compute_in(native_bf16, device, expected, monkeypatch):
    from f3rm_drake.bench.teachers import default_dtypes
    from f3rm_drake.teachers.teacher import resolve_compute_dtype

    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: native_bf16)
    assert default_dtypes(device) == expected
    assert resolve_compute_dtype(device, None) == {"fp32": torch.float32, "bf16": torch.bfloat16,
                                                   "fp16": torch.float16}[expected.split(",")[-1]]
