"""Headless MuJoCo loading: the GL backend is chosen here, inside a function, never at import.

MuJoCo picks its OpenGL platform from ``MUJOCO_GL`` when it is first imported, so every module
of this package imports mujoco through :func:`load_mujoco`. The errors a machine without the
Mesa/EGL stack produces are turned into one :class:`GLBackendError` that says what to install.
"""

from __future__ import annotations

import os
from types import ModuleType

_HINT = ("MuJoCo could not open a headless OpenGL context (MUJOCO_GL={backend}). Install the "
         "Mesa EGL driver (Debian: apt-get install libegl1 libgl1-mesa-dri) or OSMesa "
         "(apt-get install libosmesa6 and set MUJOCO_GL=osmesa); `make setup` does this. "
         "Original error: {error}")


class GLBackendError(RuntimeError):
    """No usable headless OpenGL backend; the message names the packages to install."""


def load_mujoco() -> ModuleType:
    """Import mujoco with a headless backend (EGL unless ``MUJOCO_GL`` says otherwise)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco
    except (ImportError, AttributeError, OSError, RuntimeError) as exc:  # RuntimeError: bad MUJOCO_GL
        raise GLBackendError(_HINT.format(backend=os.environ["MUJOCO_GL"], error=exc)) from exc
    return mujoco


def _load_llvm_users_first() -> None:
    """Load triton (torch's compiler, which bundles its own LLVM) before Mesa does.

    Mesa's software rasteriser loads the system LLVM when the first context is made; if triton
    is imported after that in the same process (torch imports it on the first optimizer, via
    torch._dynamo), the two LLVMs clash and the process segfaults. Loaded first, both work.
    Costs ~0.4 s once; nothing if triton is not installed.
    """
    try:
        import triton  # noqa: F401
    except Exception:  # noqa: BLE001 - absent or broken: nothing to protect
        pass


def make_gl_context(width: int, height: int):
    """A current offscreen GL context of at least ``width`` x ``height`` pixels."""
    _load_llvm_users_first()
    mujoco = load_mujoco()
    backend = os.environ.get("MUJOCO_GL", "egl")
    if backend not in ("egl", "osmesa", "glfw"):
        raise GLBackendError(_HINT.format(backend=backend, error="unknown backend name; use egl or osmesa"))
    try:
        ctx = mujoco.GLContext(width, height)
        ctx.make_current()
    except Exception as exc:  # noqa: BLE001 - each backend raises its own types
        raise GLBackendError(_HINT.format(backend=backend, error=f"{type(exc).__name__}: {exc}")) from exc
    return ctx
