"""The per-frame scene parameters: everything random about one frame, as plain arrays.

A :class:`SceneState` fully determines a rendered frame; :mod:`synthetic.randomization`
samples it from an RNG and :mod:`synthetic.peg_scene` writes it into the MuJoCo model.
Positions are metres in the world frame (board top at z = 0, +z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PegState:
    present: bool
    shape: int                 # index into mjcf.PEG_SHAPES: 0 triangular, 1 hexagonal
    position: np.ndarray       # (3,) centre of the peg (m)
    rotation: np.ndarray       # (3, 3) world from peg
    rgba: np.ndarray           # (4,) float in [0, 1]
    pole: int = -1             # pole the peg sits on, -1 if none


@dataclass
class ToolState:
    present: bool
    tip: np.ndarray            # (3,) jaw pivot (m)
    rotation: np.ndarray       # (3, 3) world from tool; tool +z runs up the shaft
    jaw_open: float            # opening half-angle (rad)
    rgba: np.ndarray           # (4,) the wrist's and jaws' metal
    shaft_rgba: np.ndarray | None = None   # (4,) an insulated shaft; None: the shaft is metal too


@dataclass
class BloodState:
    level: float               # mean surface height above the board (m)
    rgba: np.ndarray           # (4,) colour and opacity of the liquid
    specular: float
    heights: np.ndarray        # (R, R) float64 surface offset from level (m); row = y, col = x
    texture: np.ndarray        # (n, n, 3) uint8 surface texture
    clots: np.ndarray          # (K, 5) x, y, z (centre), radius (m), yaw (rad)


@dataclass
class SceneState:
    T_world_cam: np.ndarray    # (4, 4) OpenCV camera pose
    fovy_deg: float
    light_pos: np.ndarray      # (L, 3)
    light_diffuse: np.ndarray  # (L, 3)
    headlight: float
    board_material: int
    board_rgba: np.ndarray     # (4,)
    pole_rgba: np.ndarray      # (4,)
    pegs: list[PegState]
    tools: list[ToolState]
    blood: BloodState
    turbulence: float
    time: float = 0.0


@dataclass
class SkinState:
    """One frame of the burned-skin scene (see :mod:`synthetic.skin_scene`).

    The sheet's mesh (burn shapes) is fixed per unit and lives in the scene; this holds what
    varies per frame. Positions are metres in the world frame (bed top at z = 0, +z up).
    """

    T_world_cam: np.ndarray    # (4, 4) OpenCV camera pose
    fovy_deg: float
    light_pos: np.ndarray      # (L, 3)
    light_diffuse: np.ndarray  # (L, 3)
    headlight: float
    sheet_texture: np.ndarray  # (n, n, 3) uint8, the skin and burns in rest (u, v) coordinates
    bed_texture: np.ndarray    # (n/2, n/2, 3) uint8, the tissue bed (wound bed under a cut burn)
    sheet_specular: float
    tools: list[ToolState]     # [grasper, blade]
    removed: tuple[bool, ...]  # per burn: cut away and gone (independent frames only)
    vertices: list[np.ndarray] | None = None   # per piece (V, 3) kinematic positions; None = physics
    blood: float = 0.0         # amount of blood on the skin in [0, 1] (the peg scene's turbulence slot)
    time: float = 0.0
