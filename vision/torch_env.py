"""Importing torch next to MuJoCo's headless renderer.

Mesa's llvmpipe (the CPU OpenGL that renders our frames) and triton each carry their own LLVM;
loading triton's library after llvmpipe segfaults in LLVM's static initialisers. torch imports
triton lazily (when ultralytics trains or fuses a model), so a process that rendered a frame
and then runs a model would crash. Triton only provides GPU kernels, so on a machine without
CUDA we make ``import triton`` fail and torch treats it as absent. Call :func:`import_torch`
instead of ``import torch`` in vision code; nothing happens at import of this module.
"""

from __future__ import annotations

import sys
from types import ModuleType


def import_torch() -> ModuleType:
    import torch

    if "triton" not in sys.modules and not torch.cuda.is_available():
        sys.modules["triton"] = None  # `import triton` now raises ImportError
    return torch
