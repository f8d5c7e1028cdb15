"""Domain randomisation: a whole :class:`SceneState` drawn from one ``numpy.random.Generator``.

Nothing here touches MuJoCo; the draw order is fixed, so (seed, frame index) gives the same
state on any machine and in any worker.
"""

from __future__ import annotations

import colorsys

import numpy as np

from calibration.transforms import look_at, rotation_about_z
from synthetic import mjcf
from synthetic.blood import BloodParams, blood_at, sample_blood
from synthetic.config import GeneratorConfig
from synthetic.state import PegState, SceneState, ToolState


def unit_rng(seed: int, *keys: int) -> np.random.Generator:
    """The RNG of one unit of work of a run seeded with ``seed``, e.g. ``(FRAME, i)``.

    Derived from (seed, keys) alone through SeedSequence, so the output does not depend on
    which worker renders which unit, nor in which order.
    """
    return np.random.default_rng(np.random.SeedSequence([int(seed), *(int(k) for k in keys)]))


# First key of unit_rng: what the stream is for.
FRAME, SEQUENCE, SPLIT = 0, 1, 2


def _hsv(h: float, s: float, v: float, a: float = 1.0) -> np.ndarray:
    return np.array([*colorsys.hsv_to_rgb(h % 1.0, s, v), a])


def sample_camera(rng: np.random.Generator, cfg: GeneratorConfig) -> np.ndarray:
    """T_world_cam (4, 4), OpenCV convention: above the board, tilted towards the operator side."""
    c = cfg.camera
    target = np.array([*rng.uniform(-c.target_jitter, c.target_jitter, 2), 0.0])
    height = rng.uniform(*c.distance)
    tilt = np.radians(rng.uniform(*c.tilt_deg))
    azimuth = np.radians(rng.uniform(-20.0, 20.0))
    offset = np.array([np.sin(tilt) * np.sin(azimuth), -np.sin(tilt) * np.cos(azimuth), np.cos(tilt)])
    eye = target + offset * height / np.cos(tilt)
    T = look_at(eye, target, up=(0.0, 1.0, 0.0))
    roll = np.radians(rng.uniform(*c.yaw_deg))
    T[:3, :3] = T[:3, :3] @ rotation_about_z(roll)
    return T


def sample_lights(rng: np.random.Generator, L, n_lights: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) m and diffuse colours (n, 3) of the scene's lights (a LightConfig ``L``)."""
    light_pos = np.column_stack([rng.uniform(-L.spread, L.spread, (n_lights, 2)), rng.uniform(*L.height, n_lights)])
    light_diffuse = rng.uniform(*L.diffuse, (n_lights, 1)) * rng.uniform(0.9, 1.0, (n_lights, 3))
    return light_pos, light_diffuse


def tool_rotation(azimuth: float, elevation: float, roll: float) -> np.ndarray:
    """World-from-tool rotation (3, 3): tool +z up the shaft, pointing at ``azimuth``/``elevation``."""
    z = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    return R @ rotation_about_z(roll)


def sample_tool(rng: np.random.Generator, cfg: GeneratorConfig, present: bool) -> ToolState:
    tc = cfg.tools
    half = np.array(cfg.board.size) / 2
    tip = np.array([*rng.uniform(-0.8, 0.8, 2) * half, rng.uniform(*tc.tip_height)])
    R = tool_rotation(rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(*tc.shaft_elevation_deg)),
                      rng.uniform(0, 2 * np.pi))
    grey = rng.uniform(0.45, 0.8)
    return ToolState(present=present, tip=tip, rotation=R,
                     jaw_open=float(np.radians(rng.uniform(*tc.jaw_open_deg))),
                     rgba=np.array([grey, grey, grey * rng.uniform(0.95, 1.05), 1.0]))


def _peg_colour(rng: np.random.Generator) -> np.ndarray:
    # Hues next to blood red are left out: real FLS rings are not blood-coloured.
    hue = rng.uniform(0.07, 0.93)
    return _hsv(hue, rng.uniform(0.5, 1.0), rng.uniform(0.55, 1.0))


def sample_pegs(rng: np.random.Generator, cfg: GeneratorConfig, pole_xy: np.ndarray,
                allow_off_pole: bool = True) -> list[PegState]:
    """Pegs seated on distinct random poles (or, rarely, lying on the board between them)."""
    b = cfg.board
    poles = rng.choice(mjcf.N_POLES, size=b.n_pegs, replace=False)
    same_shape = rng.random() < 0.7
    shape0 = int(rng.random() < b.p_hexagonal)
    same_colour = rng.random() < 0.5
    colour0 = _peg_colour(rng)
    half = np.array(b.size) / 2
    pegs: list[PegState] = []
    for i in range(b.n_pegs):
        shape = shape0 if same_shape else int(rng.random() < b.p_hexagonal)
        colour = colour0 if same_colour else _peg_colour(rng)
        yaw = rng.uniform(0, 2 * np.pi)
        pole = int(poles[i])
        xy = pole_xy[pole]
        off_pole = allow_off_pole and rng.random() < b.p_peg_on_board
        if off_pole:
            # rejection-sample a spot clear of poles and other pegs; keep the pole if none fits
            taken = np.concatenate([pole_xy, [p.position[:2] for p in pegs]]) if pegs else pole_xy
            for _ in range(30):
                cand = rng.uniform(-0.85, 0.85, 2) * half
                if np.min(np.linalg.norm(taken - cand, axis=1)) > 2.2 * b.peg_outer_radius:
                    xy, pole = cand, -1
                    break
        pegs.append(PegState(present=True, shape=shape, position=np.array([*xy, b.peg_height / 2]),
                             rotation=rotation_about_z(yaw), rgba=colour, pole=pole))
    return pegs


def grasp_offset(cfg: GeneratorConfig, tool: ToolState) -> np.ndarray:
    """Peg centre minus tool tip (3,) when the jaws hold the peg's wall."""
    b = cfg.board
    x_tool = tool.rotation[:, 0]
    return -x_tool * 0.75 * b.peg_outer_radius - np.array([0.0, 0.0, 0.5 * b.peg_height - 0.002])


def place_jaws_at_peg(rng: np.random.Generator, cfg: GeneratorConfig, tool: ToolState,
                      pegs: list[PegState]) -> None:
    """Move ``tool``'s tip to a random seated peg's wall, where a grasp closes on it, or above it
    (arriving or leaving; ``tools.at_peg_height``, up to 2 cm by default), the jaws open 3 deg
    (closed on the wall) to the config's widest.
    Nothing moves when no peg is seated. The spot is :func:`grasp_offset`'s, 0.75 of the outer
    radius from the centre: on a triangle's wall at a vertex, up to ~1.4 mm outside it at the
    middle of an edge, as in the test sequences' grasps."""
    seated = [p for p in pegs if p.pole >= 0]
    if not seated:
        return
    peg = seated[int(rng.integers(len(seated)))]
    tool.tip = peg.position - grasp_offset(cfg, tool) + np.array([0.0, 0.0, rng.uniform(*cfg.tools.at_peg_height)])
    tool.jaw_open = float(np.radians(rng.uniform(3.0, max(3.0, cfg.tools.jaw_open_deg[1]))))


def sample_frame_state(rng: np.random.Generator, cfg: GeneratorConfig, turbulence: float,
                       pole_xy: np.ndarray) -> tuple[SceneState, BloodParams]:
    """One independent frame: everything random, the liquid caught at a random instant."""
    L = cfg.lights
    T_world_cam = sample_camera(rng, cfg)
    light_pos, light_diffuse = sample_lights(rng, L)
    board_tint = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.25), rng.uniform(0.75, 1.0))
    pole_rgba = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.3), rng.uniform(0.8, 1.0))
    pegs = sample_pegs(rng, cfg, pole_xy)
    tools = [sample_tool(rng, cfg, True), sample_tool(rng, cfg, rng.random() < cfg.tools.p_second_tool)]
    if rng.random() < cfg.tools.p_holds_peg:
        # tool 0 carries a peg, lifted out of the liquid
        j = int(rng.integers(len(pegs)))
        tools[0].tip[2] = rng.uniform(0.03, 0.09)
        tools[0].jaw_open = float(np.radians(3.0))
        pegs[j].position = tools[0].tip + grasp_offset(cfg, tools[0])
        pegs[j].pole = -1
    elif cfg.tools.p_at_peg > 0 and rng.random() < cfg.tools.p_at_peg:
        place_jaws_at_peg(rng, cfg, tools[0], pegs)
    blood = sample_blood(rng, cfg.blood, cfg.board, turbulence)
    t = float(rng.uniform(0.0, 100.0))
    if cfg.tools.p_insulated_shaft > 0:
        # drawn after the scene (layout, tools, liquid, clock), so the key keeps it; the draws
        # after these (the headlight, the board's material, the depth sensor's noise) differ
        for tool in tools:
            value = rng.uniform(*cfg.tools.shaft_value)
            if rng.random() < cfg.tools.p_insulated_shaft:
                tool.shaft_rgba = np.array([value, value, value * rng.uniform(0.9, 1.1), 1.0])
    state = SceneState(
        T_world_cam=T_world_cam, fovy_deg=cfg.camera.fovy_deg, light_pos=light_pos,
        light_diffuse=light_diffuse, headlight=float(rng.uniform(*L.headlight)),
        board_material=int(rng.integers(mjcf.N_BOARD_MATERIALS)), board_rgba=board_tint,
        pole_rgba=pole_rgba, pegs=pegs, tools=tools,
        blood=blood_at(blood, t, cfg.blood.hfield_resolution), turbulence=float(turbulence), time=t)
    return state, blood


