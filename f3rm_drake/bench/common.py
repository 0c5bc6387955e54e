"""Timing and peak-memory helpers shared by the benchmarks."""

from __future__ import annotations

import contextlib
import resource
import threading
import time
from typing import Iterator

import psutil


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class PeakMemory:
    """Samples RSS in a thread to measure the peak of one block (MiB); on a CUDA ``device`` also the
    allocator's peak of GPU memory (``peak_gpu_mb``, else None)."""

    def __init__(self, device: str | None = None, interval: float = 0.02) -> None:
        self.interval = interval
        self.peak_mb = 0.0
        self.peak_gpu_mb: float | None = None
        self._cuda = device is not None and str(device).startswith("cuda")
        self._device = device
        self._stop = threading.Event()

    def _run(self) -> None:
        proc = psutil.Process()
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, proc.memory_info().rss / 2**20)
            time.sleep(self.interval)

    def __enter__(self) -> "PeakMemory":
        if self._cuda:
            import torch

            torch.cuda.synchronize(self._device)
            torch.cuda.reset_peak_memory_stats(self._device)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._cuda:
            import torch

            torch.cuda.synchronize(self._device)
            self.peak_gpu_mb = torch.cuda.max_memory_allocated(self._device) / 2**20
        self._stop.set()
        self._thread.join()


@contextlib.contextmanager
def timed(results: dict, key: str) -> Iterator[None]:
    """Adds the wall time of the block, in seconds, to ``results[key]``."""
    t0 = time.perf_counter()
    yield
    results[key] = results.get(key, 0.0) + time.perf_counter() - t0


def print_table(rows: list[dict], title: str | None = None) -> None:
    """Prints a list of dicts as an aligned Markdown table."""
    if title:
        print(title)
    if not rows:
        print("(no rows)")
        return
    cols = list(dict.fromkeys(k for r in rows for k in r))
    fmt = lambda v: f"{v:.3g}" if isinstance(v, float) else str(v)  # noqa: E731
    cells = [[fmt(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    print("| " + " | ".join(c.ljust(w) for c, w in zip(cols, widths)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in cells:
        print("| " + " | ".join(v.ljust(w) for v, w in zip(row, widths)) + " |", flush=True)
