"""Safe imports of the model libraries in a process that also renders with Drake.

Drake's VTK renderer, on a machine without a GPU, renders through Mesa's
software rasteriser, which loads ``libLLVM``. ``torch._dynamo`` (imported by
open_clip, timm and transformers) imports ``triton``, whose own bundled LLVM
then crashes the process with a segmentation fault. Importing the model
libraries first is safe; importing them after a render is made safe here by
marking ``triton`` unavailable (torch then behaves as if it were not
installed, which only affects ``torch.compile``'s GPU backend).
"""

from __future__ import annotations

import sys


def mesa_llvm_loaded() -> bool:
    """Whether Mesa's LLVM is mapped into this process (Linux; False elsewhere)."""
    try:
        with open("/proc/self/maps") as f:
            return any("libLLVM" in line or "swrast_dri" in line for line in f)
    except OSError:
        return False


def guard_triton() -> None:
    """Call before importing open_clip / timm / sentence_transformers."""
    if "triton" not in sys.modules and mesa_llvm_loaded():
        sys.modules["triton"] = None  # `import triton` now raises ImportError
