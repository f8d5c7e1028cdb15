"""Configuration of the burned-skin generator: frozen dataclasses, strict YAML
(``synthetic/skin.yaml`` holds these defaults).

Lengths are metres, angles degrees (``*_deg``), times seconds, ranges (low, high) drawn from
the unit's RNG. The camera, lights, depth sensor, renderer and dataset sections are the peg
scene's own dataclasses, so both scenes are seen through the same camera model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.config import ConfigError
from synthetic.config import CameraConfig, DatasetConfig, LightConfig, RenderConfig, SensorConfig, _check_values

DEFAULT_SKIN_CONFIG = Path(__file__).with_name("skin.yaml")


@dataclass(frozen=True)
class SheetConfig:
    """The skin pad: a 2D flex pinned at its edge, lying on the tissue bed."""

    size: tuple[float, float] = (0.14, 0.10)       # x by y (m)
    thickness: float = 0.002                       # skin thickness; also the flex's radius x 2
    mesh_spacing: float = 0.009                    # grid step of the triangulation (m)
    density: float = 1100.0                        # kg/m^3 (soft tissue)
    young: float = 3.0e4                           # Pa; a soft silicone skin pad
    poisson: float = 0.3
    damping: float = 0.002                         # elastic damping (s)
    friction: float = 0.8                          # skin on the wet bed
    contact_timeconst: float = 0.01                # solref of flex-bed contacts (s)
    joint_timeconst: float = 0.008                 # solref of burn-skin and grasp joints (s)
    timestep: float = 0.006                        # physics step (s); sequences only (1.5x real time here)
    texture_size: int = 512                        # the sheet's texture, pixels per side


@dataclass(frozen=True)
class BurnConfig:
    """Three burned patches (necrotic eschar with a red inflamed rim)."""

    count: int = 3
    radius: tuple[float, float] = (0.009, 0.015)   # mean outline radius (m) before elongation
    corners: int = 16                              # outline polygon corners (= boundary joints)
    margin: float = 0.008                          # from the sheet's edge and between burns (m)
    rim_width: tuple[float, float] = (0.0015, 0.004)   # inflamed rim outside the outline (m)


@dataclass(frozen=True)
class BedConfig:
    size: tuple[float, float] = (0.20, 0.15)       # tissue bed under the sheet, x by y (m)


@dataclass(frozen=True)
class SkinToolConfig:
    p_grasper: float = 0.7                         # single frames: the grasper is in view
    p_blade: float = 0.5                           # single frames: the blade is in view
    p_lifted: float = 0.5                          # single frames: the grasper lifts the skin
    lift_height: tuple[float, float] = (0.004, 0.025)   # lifted fold's apex above the bed (m)
    lift_width: tuple[float, float] = (0.008, 0.02)     # fold's Gaussian sigma (m)
    p_removed: float = 0.15                        # single frames: a burn has been cut away
    shaft_elevation_deg: tuple[float, float] = (40.0, 70.0)


@dataclass(frozen=True)
class SmearConfig:
    max_smears: int = 6                            # blood smears on the skin
    p_pool: float = 0.4                            # a wound bed (removed burn) holds pooled blood


@dataclass(frozen=True)
class SkinConfig:
    sheet: SheetConfig = field(default_factory=SheetConfig)
    burns: BurnConfig = field(default_factory=BurnConfig)
    bed: BedConfig = field(default_factory=BedConfig)
    tools: SkinToolConfig = field(default_factory=SkinToolConfig)
    blood: SmearConfig = field(default_factory=SmearConfig)
    camera: CameraConfig = field(default_factory=lambda: CameraConfig(distance=(0.18, 0.30), target_jitter=0.01))
    lights: LightConfig = field(default_factory=LightConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)

    def __post_init__(self) -> None:
        s, b = self.sheet, self.burns
        if not b.count == 3:
            # the class list, the scene's instance ids and the MJCF names assume three burns
            raise ConfigError(f"burns.count must be 3 (the debridement task has three burns), got {b.count}")
        if b.corners < 6:
            raise ConfigError(f"burns.corners must be at least 6, got {b.corners}")
        if not all(v > 0 for v in s.size) or not all(v > 0 for v in self.bed.size):
            raise ConfigError("sheet.size and bed.size must be > 0 m each way")
        if any(bs < ss for bs, ss in zip(self.bed.size, s.size)):
            raise ConfigError(f"bed.size {self.bed.size} must hold the sheet {s.size}")
        for name in ("thickness", "mesh_spacing", "density", "young", "timestep", "contact_timeconst",
                     "joint_timeconst"):
            if not getattr(s, name) > 0:
                raise ConfigError(f"sheet.{name} must be > 0, got {getattr(s, name)}")
        if not 0 <= s.poisson < 0.5:
            raise ConfigError(f"sheet.poisson must lie in [0, 0.5), got {s.poisson}")
        if b.radius[0] <= s.mesh_spacing / 2:
            raise ConfigError(f"burns.radius {b.radius} is too small for sheet.mesh_spacing {s.mesh_spacing}")
        if s.texture_size < 32:
            raise ConfigError("sheet.texture_size must be at least 32")
        _check_values(self, not_ranges={("sheet", "size"), ("bed", "size")})
