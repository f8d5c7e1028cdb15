"""Settings of :class:`vision.pose.PoseEstimator`, loaded from ``vision/pose.yaml`` (whose
comments document every key). Units: metres, radians, pixels."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.config import ConfigError, from_dict, load_yaml

DEFAULT_CONFIG_PATH = Path(__file__).with_name("pose.yaml")
PEG_SHAPES = {"hex": 6, "tri": 3}


@dataclass(frozen=True)
class PrismModel:
    """A regular-polygon ring (or a cylinder when ``sides`` is 0), axis +z, centred."""

    sides: int = 6
    outer_circumradius: float = 0.011
    inner_circumradius: float = 0.005
    height: float = 0.012

    def __post_init__(self) -> None:
        if self.sides not in (0, 3, 4, 5, 6, 8):
            raise ConfigError(f"model sides must be 0 (circle) or 3-8, got {self.sides}")
        if not (self.outer_circumradius > 0 and 0 <= self.inner_circumradius < self.outer_circumradius):
            raise ConfigError("model radii must satisfy 0 <= inner < outer, got "
                              f"{self.inner_circumradius}, {self.outer_circumradius}")
        if not self.height > 0:
            raise ConfigError(f"model height must be > 0, got {self.height}")

    @property
    def symmetry(self) -> int:
        return self.sides


@dataclass(frozen=True)
class FillConfig:
    enabled: bool = True
    kernel: int = 7
    kernel_shape: str = "ellipse"
    method: str = "nearest"
    max_distance_px: float = 0.0


@dataclass(frozen=True)
class FitConfig:
    wall_samples: int = 3
    top_spacing: float = 0.001
    max_top_samples: int = 160
    max_boundary_pixels: int = 150
    yaw_starts: int = 8
    coverage_weight: float = 1.0
    top_weight: float = 0.5
    robust_scale: float = 0.0008
    max_evaluations: int = 120
    occluder_margin: float = 0.003

    def __post_init__(self) -> None:
        if self.wall_samples < 2 or self.yaw_starts < 1 or self.max_evaluations < 4:
            raise ConfigError("fit: wall_samples >= 2, yaw_starts >= 1, max_evaluations >= 4 required")
        if not (self.top_spacing > 0 and self.robust_scale > 0):
            raise ConfigError("fit: top_spacing and robust_scale must be > 0")


@dataclass(frozen=True)
class ToolConfig:
    jaw_length: float = 0.013
    # the jaw tip lies this far beyond the depth cloud's extent along the shaft (the cloud's 1st
    # percentile): the thin jaws' last millimetres give little depth and the mask's edge cuts
    # them. Measured as the median error along the shaft of the pivots the robot's hand-eye
    # calibration observed, 116 stations of dev seeds 9520-9527 (+1.24 mm, the pivot read too far
    # up the shaft; python benchmarks/bench_tool_pivot.py): it went into T_base_cam as a
    # constant offset, ~1.4 mm low and ~0.8 mm aside for everything the robot saw
    tip_offset: float = 0.0012
    shaft_radius: float = 0.0035
    # Following the shaft beyond the mask (``estimate(..., tip_beyond_mask=True)``, the hand-eye
    # sweep's sightings): depth readings within tip_search_radius of the axis, at most
    # tip_search_length past the mask's end, in a run with no gap along the shaft over
    # tip_search_gap, carry the tip on. The segmenter's mask of a dark tool over dark blood can
    # stop millimetres short of the jaws' end (world 39971, fortieth session: 11 of 17 stations
    # read 1.7-8.9 mm up the shaft, the calibrated frame 3 mm off at every ring).
    tip_search_length: float = 0.015
    tip_search_radius: float = 0.005
    tip_search_gap: float = 0.002
    # ... and the jaw tip then lies this far beyond the followed cloud's 1st percentile (its
    # tip_offset: the median error up the shaft of the followed pivots was -0.38 mm with 1.2 mm,
    # 269 stations of dev worlds 39960-39979; python benchmarks/bench_tool_pivot.py --tip-beyond-mask 1)
    followed_tip_offset: float = 0.0008
    min_points: int = 30
    submerged_below: float = 0.012
    outlier_neighbors: int = 16
    outlier_std: float = 2.0
    min_elongation: float = 2.0


@dataclass(frozen=True)
class ConfidenceConfig:
    pixels_scale: float = 150.0
    residual_scale: float = 0.0015
    prior_factor: float = 0.5
    submerged_factor: float = 0.5


@dataclass(frozen=True)
class ModelsConfig:
    peg_hex: PrismModel = field(default_factory=lambda: PrismModel(6, 0.011, 0.005, 0.012))
    peg_tri: PrismModel = field(default_factory=lambda: PrismModel(3, 0.01375, 0.008, 0.012))
    pole: PrismModel = field(default_factory=lambda: PrismModel(0, 0.0025, 0.0, 0.035))


@dataclass(frozen=True)
class PoseConfig:
    """Estimator settings; defaults equal ``vision/pose.yaml`` (see its comments)."""

    board_z: float = 0.0
    snap_to_board: float = 0.003
    axis: str = "world_z"
    min_mask_pixels: int = 12
    min_depth_points: int = 6
    use_board_prior: bool = True
    top_band: float = 0.0025
    shape: str = "auto"
    fill: FillConfig = field(default_factory=FillConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    tool: ToolConfig = field(default_factory=ToolConfig)
    confidence: ConfidenceConfig = field(default_factory=ConfidenceConfig)
    models: ModelsConfig = field(default_factory=ModelsConfig)

    def __post_init__(self) -> None:
        if self.axis not in ("world_z", "fit"):
            raise ConfigError(f"axis must be 'world_z' or 'fit', got {self.axis!r}")
        if self.shape not in ("auto", *PEG_SHAPES):
            raise ConfigError(f"shape must be 'auto', 'hex' or 'tri', got {self.shape!r}")
        from vision.depth_fill import FILL_METHODS

        if self.fill.method not in FILL_METHODS:
            raise ConfigError(f"fill.method must be one of {FILL_METHODS}, got {self.fill.method!r}")
        if self.fill.kernel < 0:
            raise ConfigError(f"fill.kernel must be >= 0, got {self.fill.kernel}")


def load_config(path: str | Path | None = None, **overrides: Any) -> PoseConfig:
    """Read a pose YAML (default ``vision/pose.yaml``); keyword overrides replace top-level keys.

    Raises:
        ConfigError: unreadable file, unknown key (naming the nearest valid one), bad value.
    """
    config = load_yaml(PoseConfig, path or DEFAULT_CONFIG_PATH)
    if overrides:
        config = from_dict(PoseConfig, {**_shallow(config), **overrides})
    return config


def _shallow(config: PoseConfig) -> dict:
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
