"""Importing torch next to MuJoCo's headless renderer.

Mesa's llvmpipe (the CPU OpenGL that renders our frames) and triton each carry their own LLVM;
loading triton's library after llvmpipe segfaults in LLVM's static initialisers. torch imports
triton lazily (when ultralytics trains or fuses a model), so a process that rendered a frame
and then runs a model would crash. Triton only provides GPU kernels, so on a machine without
CUDA we make ``import triton`` fail and torch treats it as absent. Call :func:`import_torch`
instead of ``import torch`` in vision code; nothing happens at import of this module.

OpenMP threads that sleep when idle: torch's OpenMP (GNU libgomp) lets its threads spin
between parallel regions by default. On a machine whose cores are shared (2 sweep workers,
the renderer, anything else), spinning threads steal the cores the working ones need: the
detector's layers in torch took 244-440 ms per 640x480 frame with spinning and 129-136 ms
without, beside a 2-worker loop sweep; the robot's whole vision step 1.49 -> 0.80 s per frame
(``benchmarks/bench_vision.py`` measures it). :func:`passive_openmp` sets
``OMP_WAIT_POLICY=PASSIVE`` unless the user chose a policy; libgomp reads it once, when torch
is first imported, so it is called before that (the CLI's first line, :func:`import_torch`).
"""

from __future__ import annotations

import os
import sys
from types import ModuleType


def passive_openmp() -> None:
    """``OMP_WAIT_POLICY=PASSIVE`` unless already set (no effect once torch is imported)."""
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def import_torch() -> ModuleType:
    passive_openmp()
    import torch

    if "triton" not in sys.modules and not torch.cuda.is_available():
        sys.modules["triton"] = None  # `import triton` now raises ImportError
    return torch
