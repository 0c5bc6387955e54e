"""Decoded frame files kept in memory up to a byte budget (the ``ScanDataset`` cache)."""

from __future__ import annotations

import threading
from typing import Callable

import numpy as np


def read_only(arr: np.ndarray) -> np.ndarray:
    """``arr``, no longer writeable (arrays a ``ScanDataset`` hands out may be shared)."""
    arr.flags.writeable = False
    return arr


class DecodedFiles:
    """Decoded frame files (images, depth, masks, labels) kept in memory up to ``budget_bytes``.

    Training reads each file several times (checks, fusion, ray sampling, evaluation); decoding a
    1920x1080 PNG takes about 30 ms. Files are kept in the order they are first read until the
    budget is full, then read again every time (never evicted: repeated passes over a scan larger
    than the budget still find its first frames). Arrays handed out are read-only, cached or not.
    """

    def __init__(self, budget_bytes: int) -> None:
        self.budget_bytes = int(budget_bytes)
        self.used_bytes = 0
        self._arrays: dict[tuple[str, int], np.ndarray] = {}
        self._lock = threading.Lock()  # ``validate_images`` reads frames in threads

    def clear(self) -> None:
        """Lets go of every kept file (a stage that reads no more of them frees their memory for the next)."""
        with self._lock:
            self._arrays.clear()
            self.used_bytes = 0

    def get(self, kind: str, i: int, read: Callable[[], np.ndarray]) -> np.ndarray:
        """File ``kind`` of frame ``i``: kept, or ``read()`` (and kept if it fits)."""
        arr = self._arrays.get((kind, i))
        if arr is None:
            arr = read_only(read())
            with self._lock:
                if (kind, i) not in self._arrays and self.used_bytes + arr.nbytes <= self.budget_bytes:
                    self._arrays[(kind, i)] = arr
                    self.used_bytes += arr.nbytes
        return arr
