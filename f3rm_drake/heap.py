"""Keeping freed memory in the process while a CPU training loop runs (glibc only; elsewhere a no-op).

Each training step allocates and frees tensors of tens to hundreds of MB. glibc serves those with
``mmap`` and unmaps them when freed, so the next step faults every page back in, zero-filled: 11 % of the
process's CPU time in a CPU nerf training went to the kernel. Inside ``retained_heap()`` they come from
the heap and stay there (``M_MMAP_MAX`` 0, ``M_TRIM_THRESHOLD`` 2 GiB); on leaving it glibc's defaults are
back and ``malloc_trim`` gives the free memory to the OS. The price is a higher peak while inside (the
heap fragments: +6 to +14 % in a nerf benchmark); ``F3RM_DRAKE_RETAIN_HEAP=0`` in the environment turns it off.
Measured in ``docs/notes/2026-12-18-retained-heap.md``.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import threading
from typing import Iterator

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # mallopt parameters (malloc.h)
_DEFAULT_TRIM_THRESHOLD, _DEFAULT_MMAP_MAX = 128 * 1024, 65536  # glibc's defaults
_RETAINED_TRIM_THRESHOLD = 2**31 - 1
_lock = threading.Lock()
_depth = 0
_applied = False  # whether the outermost span changed the settings (so its end restores them)


def _glibc():
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


_LIBC = _glibc()


def _active() -> bool:
    return _LIBC is not None and os.environ.get("F3RM_DRAKE_RETAIN_HEAP", "1") != "0"


@contextlib.contextmanager
def retained_heap() -> Iterator[None]:
    """Freed memory stays in the process while inside (nested uses share the outermost's span)."""
    global _depth, _applied
    with _lock:
        _depth += 1
        if _depth == 1 and _active():
            _applied = True
            _LIBC.mallopt(_M_MMAP_MAX, 0)
            _LIBC.mallopt(_M_TRIM_THRESHOLD, _RETAINED_TRIM_THRESHOLD)
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _applied:
                _applied = False
                _LIBC.mallopt(_M_MMAP_MAX, _DEFAULT_MMAP_MAX)
                _LIBC.mallopt(_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD)
                _LIBC.malloc_trim(0)
