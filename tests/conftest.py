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
def labelled_tiny_dataset(tmp_path_factory) -> Path:
    """6 independent frames at 128x96, seed 3, with every instance of >= 4 visible pixels
    labelled (at 96x72 and the default 25 px, ``tiny_dataset`` has none): for training tests
    whose loss must see boxes."""
    import dataclasses

    from synthetic.config import GeneratorConfig
    from synthetic.generate import GenerateRequest, generate

    cfg = GeneratorConfig()
    cfg = dataclasses.replace(cfg, dataset=dataclasses.replace(cfg.dataset, min_visible_pixels=4))
    out = tmp_path_factory.mktemp("ds") / "labelled"
    generate(GenerateRequest(out=out, frames=6, seed=3, size=(128, 96), progress=False, config=cfg))
    return out


@pytest.fixture(scope="session")
def tiny_sequence(tmp_path_factory) -> Path:
    """One pick-and-place sequence of 12 frames at 128x96, turbulence 0.5."""
    from synthetic.generate import GenerateRequest, generate

    out = tmp_path_factory.mktemp("seq") / "seq"
    generate(GenerateRequest(out=out, frames=12, seed=5, size=(128, 96), turbulence=(0.5, 0.5),
                             sequence=True, sequences=1, split="test", progress=False))
    return out


@pytest.fixture(scope="session")
def tiny_detector(tiny_dataset, tmp_path_factory) -> Path:
    """A detector run trained 1 epoch at 96 px on ``tiny_dataset`` (RUN/weights/best.pt)."""
    from vision.training.detector import TrainRequest, train_detector

    run = tmp_path_factory.mktemp("det") / "run"
    train_detector(TrainRequest(data=tiny_dataset, out=run, epochs=1, imgsz=96, batch=2, workers=0))
    return run
