"""Shared fixtures: tiny rendered datasets, made once per test session."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

TINY = (96, 72)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """6 independent frames at 96x72, seed 3, turbulence drawn in [0, 1], split by ratio."""
    from synthetic.generate import GenerateRequest, generate

    out = tmp_path_factory.mktemp("ds") / "tiny"
    generate(GenerateRequest(out=out, frames=6, seed=3, size=TINY, progress=False, preview=True))
    return out


@pytest.fixture(scope="session")
def tiny_sequence(tmp_path_factory) -> Path:
    """One pick-and-place sequence of 12 frames at 128x96, turbulence 0.5."""
    from synthetic.generate import GenerateRequest, generate

    out = tmp_path_factory.mktemp("seq") / "seq"
    generate(GenerateRequest(out=out, frames=12, seed=5, size=(128, 96), turbulence=(0.5, 0.5),
                             sequence=True, sequences=1, split="test", progress=False))
    return out
