"""Teacher throughput: images/s and peak memory at 1280x720, fp32 and bf16, random weights.

``python -m f3rm_drake.bench teachers [--teachers clip-vit-b16,dino-vits8] [--dtypes fp32,bf16]
[--images 4] [--batch-size 1] [--device cpu] [--threads N]``

``--dtypes`` defaults to fp32 plus the dtype teachers autocast to on the device (bf16 on CPUs with
native bf16, fp16 on CUDA). The img/s targets are for bf16 on a CPU with native bf16 (AMX); elsewhere
bf16 is emulated (far slower than fp32), and the header says so.

Each row times ``--images`` 1280x720 uint8 images after one warm-up batch,
preprocessing included (resize, normalise, network, fp32 output); ``peak MiB``
is the process RSS peak during the timed part (CPU) or the CUDA allocator's
peak (GPU). Models are random-init (speed does not depend on the weights).

``GFLOP/img`` counts the network's matrix products and attention (torch's
``FlopCounterMode``); ``TFLOPS`` is what the row achieved. The header prints
this machine's dense GEMM rate at each dtype, and ``bound img/s`` is the rate
the network would reach if all of its FLOPs ran at that GEMM rate: a target
above it cannot be met by scheduling alone.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch

from f3rm_drake.bench.common import PeakMemory, print_table

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}

DEFAULT_TEACHERS = ["clip-vit-b16", "clip-vit-l14-336", "dino-vits8", "clip-rn50", "clip-rn50x64"]
TARGETS_BF16_CPU = {"clip-vit-b16": 5.0, "clip-vit-l14-336": 1.0, "dino-vits8": 2.0}


def _register_cpu_attention_flops() -> None:
    """Teaches ``FlopCounterMode`` the CPU flash-attention kernel (4 * B * H * Nq * Nk * d)."""
    from torch.utils.flop_counter import register_flop_formula

    op = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
    try:
        @register_flop_formula(op)
        def _attention_flops(q, k, v, *args, out_shape=None, **kwargs) -> int:
            b, h, n, d = q
            return 4 * b * h * n * k[-2] * d
    except RuntimeError:  # registered already in this process
        pass


def gemm_tflops(dtype: str, device: str, n: int = 2048, repeats: int = 10) -> float:
    """Dense (n x n) @ (n x 2n) matrix-product rate at ``dtype`` on ``device``, TFLOPS."""
    a = torch.randn(n, n, device=device).to(DTYPES[dtype])
    b = torch.randn(n, 2 * n, device=device).to(DTYPES[dtype])
    for _ in range(2):
        a @ b
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(repeats):
        a @ b
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return 2 * n * n * 2 * n * repeats / (time.perf_counter() - t0) / 1e12


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _native_bf16() -> bool:
    """Whether teachers compute in bf16 on this CPU (it has native bf16)."""
    from f3rm_drake.teachers.teacher import resolve_compute_dtype

    return resolve_compute_dtype("cpu", None) == torch.bfloat16


def default_dtypes(device: str) -> str:
    """fp32 and the dtype teachers autocast to on ``device`` (none more where that is fp32)."""
    from f3rm_drake.teachers.teacher import resolve_compute_dtype

    auto = {v: k for k, v in DTYPES.items()}[resolve_compute_dtype(device, None)]
    return "fp32" if auto == "fp32" else f"fp32,{auto}"


def count_gflop(teacher, batch: np.ndarray) -> float:
    """GFLOP of one ``teacher.encode`` per image of ``batch`` (matrix products + attention)."""
    from torch.utils.flop_counter import FlopCounterMode

    _register_cpu_attention_flops()
    with FlopCounterMode(display=False) as counter:
        teacher.encode(batch)
    return counter.get_total_flops() / len(batch) / 1e9


def bench_teacher(name: str, dtype: str, images: int, batch_size: int, device: str,
                  width: int = 1280, height: int = 720, gemm: float | None = None) -> dict:
    """One row: throughput and peak memory of teacher ``name`` at ``dtype``."""
    from f3rm_drake.teachers import get_teacher

    t0 = time.perf_counter()
    teacher = get_teacher(name, device=device, dtype=dtype, random_init=True)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    batch = rng.integers(0, 255, (batch_size, height, width, 3), dtype=np.uint8)
    out = teacher.encode(batch)  # warm-up (also checks the grid)
    gflop = count_gflop(teacher, batch)
    assert tuple(out.shape[1:3][::-1]) == teacher.grid_size(width, height)
    n_batches = max(1, images // batch_size)
    with PeakMemory(device) as mem:
        t0 = time.perf_counter()
        for _ in range(n_batches):
            out = teacher.encode(batch)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
    peak = mem.peak_gpu_mb if mem.peak_gpu_mb is not None else mem.peak_mb
    ips = n_batches * batch_size / dt
    native = dtype == "bf16" and device == "cpu" and _native_bf16()
    target = TARGETS_BF16_CPU.get(name) if native else None  # the targets are for native bf16
    return {"teacher": name, "dtype": dtype, "grid": f"{out.shape[2]}x{out.shape[1]}",
            "batch": batch_size, "images": n_batches * batch_size, "img/s": ips, "s/img": 1.0 / ips,
            "GFLOP/img": gflop, "TFLOPS": gflop * ips / 1e3,
            "bound img/s": gemm * 1e3 / gflop if gemm else "-",
            "peak MiB": peak, "build s": build_s,
            "target img/s": target if target is not None else "-",
            "ok": ("yes" if ips >= target else "NO") if target is not None else "-"}


def free_models() -> None:
    """Drops the per-process model caches (one teacher's models at a time in memory)."""
    import gc

    from f3rm_drake.teachers.clip import load_open_clip
    from f3rm_drake.teachers.dino import load_timm_vit
    from f3rm_drake.teachers.factory import build_network

    for cached in (build_network, load_open_clip, load_timm_vit):
        cached.cache_clear()
    gc.collect()


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m f3rm_drake.bench teachers", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teachers", default=",".join(DEFAULT_TEACHERS))
    p.add_argument("--dtypes", default=None,
                   help="comma list of fp32, bf16, fp16 (default: fp32 and the device's autocast dtype)")
    p.add_argument("--images", type=int, default=4, help="timed images per row (fp32 rows use half)")
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.dtypes = args.dtypes or default_dtypes(args.device)
    load = os.getloadavg()
    native_bf16 = _native_bf16()
    print(f"device {args.device}, torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} on {os.cpu_count()} CPUs", flush=True)
    print(f"CPU {cpu_name()}, native bf16: {'yes' if native_bf16 else 'no'}", flush=True)
    if args.device == "cpu" and "bf16" in args.dtypes.split(",") and not native_bf16:
        print("note: this CPU has no native bf16 (AMX / AVX512-BF16): bf16 is emulated, slower than fp32, "
              "and the bf16 targets do not apply; teachers use fp32 here", flush=True)
    gemm = {d: gemm_tflops(d, args.device) for d in args.dtypes.split(",")}
    print("dense GEMM rate: " + ", ".join(f"{d} {v:.2f} TFLOPS" for d, v in gemm.items()), flush=True)
    rows = []
    for name in args.teachers.split(","):
        for dtype in args.dtypes.split(","):
            n = max(args.batch_size, args.images // 2 if dtype == "fp32" else args.images)
            rows.append(bench_teacher(name, dtype, n, args.batch_size, args.device, gemm=gemm[dtype]))
            print_table(rows[-1:])
        free_models()
    print_table(rows, title="\nteachers at 1280x720 (random weights)")
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    return 0
