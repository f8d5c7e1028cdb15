"""Domain randomisation of the burned-skin scene: the sheet's mesh (burn shapes) and a whole
:class:`SkinState` drawn from one ``numpy.random.Generator`` in a fixed order.

Independent frames pose the sheet kinematically: a smooth lifted fold where the grasper holds
it (a Gaussian bump whose surroundings are drawn in towards it) plus faint undulation, zero at
the pinned edge. That is a plausible shape, not a simulated one; sequences
(:mod:`synthetic.skin_sequence`) simulate the deformation instead.
"""

from __future__ import annotations

import numpy as np

from synthetic.randomization import sample_camera, sample_lights, tool_rotation
from synthetic.skin_config import SkinConfig
from synthetic.skin_mesh import SheetMesh, build_sheet, sample_burns
from synthetic.skin_texture import paint_bed, paint_sheet
from synthetic.state import SkinState, ToolState


def sample_mesh(rng: np.random.Generator, cfg: SkinConfig) -> SheetMesh:
    """The unit's sheet: three random burns, triangulated and cut into pieces."""
    s, b = cfg.sheet, cfg.burns
    burns = sample_burns(rng, s.size, b.count, b.radius, b.corners, b.margin)
    return build_sheet(s.size, burns, s.mesh_spacing)


def _tool_colour(rng: np.random.Generator) -> np.ndarray:
    grey = rng.uniform(0.45, 0.8)
    return np.array([grey, grey, grey * rng.uniform(0.95, 1.05), 1.0])


def sample_tool_pose(rng: np.random.Generator, cfg: SkinConfig, tip: np.ndarray, jaw_open: float) -> ToolState:
    """A tool with its tip at ``tip`` and a random shaft direction within the configured elevation."""
    R = tool_rotation(rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(*cfg.tools.shaft_elevation_deg)),
                      rng.uniform(0, 2 * np.pi))
    return ToolState(present=True, tip=np.asarray(tip, float), rotation=R, jaw_open=float(jaw_open),
                     rgba=_tool_colour(rng))


def sample_look(rng: np.random.Generator, cfg: SkinConfig, mesh: SheetMesh, blood: float) -> dict:
    """Everything about the frame's appearance: camera, lights, textures (SkinState fields)."""
    T_world_cam = sample_camera(rng, cfg)
    light_pos, light_diffuse = sample_lights(rng, cfg.lights)
    n = cfg.sheet.texture_size
    sheet = paint_sheet(rng, mesh, n, cfg.burns.rim_width, blood, cfg.blood.max_smears)
    bed = paint_bed(rng, n // 2, pool=bool(rng.random() < cfg.blood.p_pool * blood))
    return dict(T_world_cam=T_world_cam, fovy_deg=cfg.camera.fovy_deg, light_pos=light_pos,
                light_diffuse=light_diffuse, headlight=float(rng.uniform(*cfg.lights.headlight)),
                sheet_texture=sheet, bed_texture=bed, sheet_specular=float(rng.uniform(0.15, 0.6)))


def fold_field(rest_xy: np.ndarray, size: tuple[float, float], centre: np.ndarray, height: float,
               sigma: float) -> np.ndarray:
    """(N, 3) displacement (m) of rest points (N, 2) by a lifted fold at ``centre``.

    z rises as a Gaussian of ``sigma``; the sheet around it is drawn in towards the centre
    (roughly the length the bump takes up), and both fade to zero at the pinned edge.
    """
    d = rest_xy - centre
    g = np.exp(-(d ** 2).sum(axis=1) / (2 * sigma ** 2))
    half = np.asarray(size) / 2
    edge = np.min(half - np.abs(rest_xy), axis=1)
    window = np.clip(edge / 0.012, 0.0, 1.0)
    window = window * window * (3 - 2 * window)
    pull = min(0.5, 0.25 * (height / sigma) ** 2)
    out = np.zeros((len(rest_xy), 3))
    out[:, :2] = -d * (pull * g * window)[:, None]
    out[:, 2] = height * g * window
    return out


def sample_skin_frame(rng: np.random.Generator, cfg: SkinConfig, mesh: SheetMesh, blood: float) -> SkinState:
    """One independent frame of ``mesh``: appearance, tools, a possibly lifted fold, cut burns."""
    look = sample_look(rng, cfg, mesh, blood)
    tc = cfg.tools
    z0 = cfg.sheet.thickness / 2
    burns = mesh.burns
    removed = tuple(bool(rng.random() < tc.p_removed) for _ in burns)
    if all(removed):
        removed = (False, *removed[1:])
    lifted = rng.random() < tc.p_lifted
    target = int(rng.choice([k for k, gone in enumerate(removed) if not gone]))
    b = burns[target]
    # the grasper takes the burn near its middle or just inside its outline
    ang = rng.uniform(0, 2 * np.pi)
    grip_xy = b.centre + rng.uniform(0.0, 0.7) * (b.radius_at(np.array([ang]))[0]) * np.array([np.cos(ang), np.sin(ang)])
    height = rng.uniform(*tc.lift_height) if lifted else 0.0
    sigma = rng.uniform(*tc.lift_width)
    wobble = rng.normal(0, 1, (3, 4))        # faint undulation: 3 low sinusoids
    vertices = []
    for piece in mesh.pieces:
        xy = piece.rest[:, :2]
        disp = fold_field(xy, mesh.size, grip_xy, height, sigma) if lifted else np.zeros((len(xy), 3))
        undulate = sum(0.0002 * w[0] * np.sin(w[1] * 60 * xy[:, 0] + w[2] * 60 * xy[:, 1] + w[3]) for w in wobble)
        edge = np.clip(np.min(np.asarray(mesh.size) / 2 - np.abs(xy), axis=1) / 0.012, 0, 1)
        disp[:, 2] += undulate * edge
        vertices.append(piece.rest + disp + np.array([0.0, 0.0, z0]))
    grip = np.array([*grip_xy, z0 + height])
    if lifted:
        grasper = sample_tool_pose(rng, cfg, grip + [0, 0, 0.001], np.radians(3.0))
    else:
        hover = np.array([*rng.uniform(-0.8, 0.8, 2) * np.asarray(mesh.size) / 2, rng.uniform(0.005, 0.05)])
        grasper = sample_tool_pose(rng, cfg, hover, np.radians(rng.uniform(0.0, 35.0)))
    grasper.present = bool(lifted or rng.random() < tc.p_grasper)
    # the blade near an outline point of a burn, touching or just above the skin
    cut_burn = burns[int(rng.integers(len(burns)))]
    k = int(rng.integers(len(cut_burn.outline)))
    blade_xy = cut_burn.outline[k] + rng.normal(0, 0.002, 2)
    blade = sample_tool_pose(rng, cfg, np.array([*blade_xy, z0 + rng.uniform(0.0, 0.012)]), 0.0)
    blade.present = bool(rng.random() < tc.p_blade)
    return SkinState(**look, tools=[grasper, blade], removed=removed, vertices=vertices, blood=float(blood),
                     time=0.0)
