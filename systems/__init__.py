"""Drake LeafSystems and Diagram assembly (installed as ``f3rm_drake.systems``).

On a machine without a GPU, Drake's VTK renderer draws through Mesa's software
rasteriser, which loads its own libLLVM. ``torch._dynamo`` (imported by torch
optimisers, open_clip, timm, transformers) imports ``triton``, whose bundled
LLVM then segfaults the process if it is loaded after Mesa's. Loaded before,
both coexist, so every Drake module of this package imports it first, here.
"""

import torch._dynamo  # noqa: F401  (must precede any VTK render; see above)
