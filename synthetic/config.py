"""Configuration of the synthetic peg-transfer generator: frozen dataclasses, strict YAML.

Lengths are metres, angles degrees (named ``*_deg``), times seconds. Ranges are (low, high)
pairs sampled uniformly from the frame's RNG. ``synthetic/peg.yaml`` holds these defaults.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from common.config import ConfigError

DEFAULT_CONFIG = Path(__file__).with_name("peg.yaml")
from common.classes import CATEGORIES  # noqa: F401  (YOLO class = index; COCO category_id = index + 1)


@dataclass(frozen=True)
class BoardConfig:
    size: tuple[float, float] = (0.30, 0.20)       # board top, x by y (m)
    thickness: float = 0.012
    wall_height: float = 0.016                     # tray rim that holds the blood
    pole_radius: float = 0.0025
    pole_height: float = 0.035
    group_offset_x: float = 0.075                  # centre of each 6-pole group from board centre
    pole_spacing: float = 0.034                    # between neighbouring poles of a group
    peg_height: float = 0.012
    peg_outer_radius: float = 0.011                # circumradius of the peg's outer polygon
    peg_inner_radius: float = 0.0050               # circumradius of the hole (pole goes through)
    n_pegs: int = 6
    p_hexagonal: float = 0.5                       # else triangular
    p_peg_on_board: float = 0.1                    # peg lying on the board off any pole


@dataclass(frozen=True)
class CameraConfig:
    fovy_deg: float = 42.0                         # RealSense D435 colour stream, vertical
    distance: tuple[float, float] = (0.30, 0.50)   # camera height above the board (m)
    tilt_deg: tuple[float, float] = (0.0, 25.0)    # optical axis from vertical
    yaw_deg: tuple[float, float] = (-8.0, 8.0)     # image rotation jitter
    target_jitter: float = 0.015                   # look-at point offset from board centre (m)


@dataclass(frozen=True)
class LightConfig:
    headlight: tuple[float, float] = (0.25, 0.45)
    diffuse: tuple[float, float] = (0.35, 0.75)
    height: tuple[float, float] = (0.4, 0.9)
    spread: float = 0.35                           # horizontal offset range of lights (m)


@dataclass(frozen=True)
class ToolConfig:
    p_second_tool: float = 0.4
    p_holds_peg: float = 0.3                       # single frames: tool 1 holds a lifted peg
    # single frames: else tool 1's jaws at a seated peg's wall, as in a grasp (the test sequences
    # and the robot's views have them there most of the time; 0: off, with no random draw, so
    # images, labels and annotations keep their bytes; meta.json's config records the key)
    p_at_peg: float = 0.0
    # there: how high the jaw pivot is over the grasp's own height (m); a grasp dwells at 0, where
    # the jaws are half hidden in the ring and the liquid
    at_peg_height: tuple[float, float] = (0.0, 0.02)
    # a laparoscopic grasper's shaft is insulated (black or dark grey, matte) and only its wrist
    # and jaws are bare metal, the cue that tells the tip from the shaft; the probability that a
    # tool is drawn so (else all metal). 0: off, with no random draw; datasets made before the
    # forty-ninth session, when the default was 0, keep their bytes with 0 in their config
    p_insulated_shaft: float = 0.9
    shaft_value: tuple[float, float] = (0.03, 0.22)   # the insulated shaft's grey level
    tip_height: tuple[float, float] = (0.01, 0.08) # above the board (m)
    shaft_elevation_deg: tuple[float, float] = (35.0, 70.0)
    jaw_open_deg: tuple[float, float] = (0.0, 35.0)


@dataclass(frozen=True)
class BloodConfig:
    level: tuple[float, float] = (0.25, 0.75)      # surface height as a fraction of peg height
    opacity: tuple[float, float] = (0.72, 0.92)    # material alpha of the liquid
    hfield_resolution: int = 84                    # liquid surface grid samples per side (a mesh)
    max_wave_amplitude: float = 0.0030             # crest height at turbulence 1 (m)
    wavelength: tuple[float, float] = (0.015, 0.06)
    wave_speed: tuple[float, float] = (0.02, 0.08) # phase speed at turbulence 1 (m/s)
    max_clots: int = 14                            # floating clots at turbulence 1
    clot_radius: tuple[float, float] = (0.002, 0.007)
    texture_size: int = 128
    drift_speed: float = 0.03                      # texture drift at turbulence 1 (m/s)
    specular: tuple[float, float] = (0.5, 1.0)


@dataclass(frozen=True)
class SensorConfig:
    """RealSense-like stereo depth: sigma_z = z^2 * subpixel / (f_depth * baseline)."""
    baseline: float = 0.050                        # stereo baseline (m)
    focal_px: float = 385.0                        # depth imager focal length at 640 px width
    subpixel: float = 0.08                         # disparity noise (px, 1 sigma)
    quantization: float = 0.001                    # output step (m)
    min_range: float = 0.11
    max_range: float = 3.0
    edge_threshold: float = 0.004                  # depth jump that marks an edge (m)
    edge_dropout: float = 0.6                      # probability an edge pixel is lost
    random_dropout: float = 0.002
    glint_threshold: int = 235                     # RGB value above which the IR saturates
    liquid_dropout: float = 0.12                   # extra loss over liquid at turbulence 1
    stereo_shadow: bool = True                     # the occlusion band left of near objects


@dataclass(frozen=True)
class RenderConfig:
    shadows: bool = False                          # +25 ms/frame at 640x480 on llvmpipe
    shadow_size: int = 1024
    msaa_samples: int = 0
    rgb_noise: float = 2.0                         # sensor noise, 1 sigma in 8-bit units


@dataclass(frozen=True)
class DatasetConfig:
    split_ratios: tuple[float, float, float] = (0.8, 0.1, 0.1)   # train, val, test
    min_visible_pixels: int = 25                   # smaller instances are not annotated
    sequence_fps: float = 15.0


@dataclass(frozen=True)
class GeneratorConfig:
    board: BoardConfig = field(default_factory=BoardConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    lights: LightConfig = field(default_factory=LightConfig)
    tools: ToolConfig = field(default_factory=ToolConfig)
    blood: BloodConfig = field(default_factory=BloodConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)

    def __post_init__(self) -> None:
        b = self.board
        if not 0 < b.peg_inner_radius < b.peg_outer_radius:
            raise ConfigError("board: need 0 < peg_inner_radius < peg_outer_radius")
        if b.pole_radius >= b.peg_inner_radius * 0.87:
            raise ConfigError("board: pole_radius must fit through the peg hole")
        if not 1 <= b.n_pegs <= 12:
            raise ConfigError(f"board.n_pegs must lie in [1, 12], got {b.n_pegs}")
        r = self.dataset.split_ratios
        if any(v < 0 for v in r) or abs(sum(r) - 1.0) > 1e-6:
            raise ConfigError(f"dataset.split_ratios must be >= 0 and sum to 1, got {r}")
        if self.blood.hfield_resolution < 4:
            raise ConfigError("blood.hfield_resolution must be at least 4")
        if not 0 < self.camera.fovy_deg < 180:
            raise ConfigError(f"camera.fovy_deg must lie in (0, 180), got {self.camera.fovy_deg}")
        if not self.camera.distance[0] > 0:
            raise ConfigError(f"camera.distance must be > 0 m, got {self.camera.distance}")
        for b_field in ("thickness", "pole_radius", "pole_height", "pole_spacing", "peg_height"):
            if not getattr(b, b_field) > 0:
                raise ConfigError(f"board.{b_field} must be > 0, got {getattr(b, b_field)}")
        if not all(v > 0 for v in b.size):
            raise ConfigError(f"board.size must be > 0 m each way, got {b.size}")
        _check_values(self)


# (section, field) pairs that are not (low, high) ranges although they are pairs
_NOT_RANGES = {("board", "size")}


def _check_values(config, not_ranges: set[tuple[str, str]] = _NOT_RANGES) -> None:
    """The rules every section of ``config`` (a generator config) shares: a (low, high) range is not reversed, a probability
    (``p_*``) lies in [0, 1], a count or size (int) and every length, speed or amount (float)
    is not negative (angles ``*_deg`` may be)."""
    from dataclasses import fields

    for section in fields(config):
        sub = getattr(config, section.name)
        for f in fields(sub):
            name, value = f"{section.name}.{f.name}", getattr(sub, f.name)
            if isinstance(value, tuple) and len(value) == 2 and (section.name, f.name) not in not_ranges:
                if value[0] > value[1]:
                    raise ConfigError(f"{name} is a (low, high) range but is reversed: {list(value)}")
                values = value
            elif isinstance(value, tuple):
                continue
            else:
                values = (value,)
            if f.name.startswith("p_") and not all(0.0 <= v <= 1.0 for v in values):
                raise ConfigError(f"{name} is a probability and must lie in [0, 1], got {value}")
            if not f.name.endswith("_deg") and any(isinstance(v, (int, float)) and v < 0 for v in values):
                raise ConfigError(f"{name} must not be negative, got {value}")
