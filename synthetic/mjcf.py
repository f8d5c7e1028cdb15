"""MJCF of the peg-transfer scene, built once per worker with a fixed structure.

Everything that varies per frame (poses, colours, lights, camera, blood surface) is written into
the compiled model's arrays by :mod:`synthetic.peg_scene`, so one model and one GL context
serve every frame. Geom groups: 0 scene objects, 1 blood and clots, 2/3 scratch groups used by
the amodal-mask passes, 5 hidden (the unused shape of each peg slot, absent tools).
"""

from __future__ import annotations

import numpy as np

from synthetic.config import GeneratorConfig

GROUP_SCENE, GROUP_BLOOD, GROUP_LAYER, GROUP_PARKED, GROUP_HIDDEN = 0, 1, 2, 3, 5
N_POLES = 12
N_TOOLS = 2
N_BOARD_MATERIALS = 4
PEG_SHAPES = ("tri", "hex")   # symmetry orders 3 and 6


def ring_mesh(sides: int, outer: float, inner: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """A prism ring (polygon with a polygonal hole), centred on the origin, axis +z.

    Returns vertices (4n, 3) float64 metres and triangles (8n, 3) int, counter-clockwise seen
    from outside. Vertex blocks: outer bottom, outer top, inner bottom, inner top.
    """
    ang = np.arange(sides) * 2 * np.pi / sides + np.pi / 2
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    h = height / 2
    verts = np.concatenate([
        np.c_[outer * ring, np.full(sides, -h)], np.c_[outer * ring, np.full(sides, h)],
        np.c_[inner * ring, np.full(sides, -h)], np.c_[inner * ring, np.full(sides, h)],
    ])
    ob, ot, ib, it = (np.arange(sides) + k * sides for k in range(4))
    nxt = lambda a: np.roll(a, -1)  # noqa: E731
    faces = np.concatenate([
        np.c_[ot, nxt(ot), nxt(it)], np.c_[ot, nxt(it), it],          # top, normal +z
        np.c_[ob, nxt(ib), nxt(ob)], np.c_[ob, ib, nxt(ib)],          # bottom, normal -z
        np.c_[ob, nxt(ob), nxt(ot)], np.c_[ob, nxt(ot), ot],          # outer wall
        np.c_[nxt(ib), ib, it], np.c_[nxt(ib), it, nxt(it)],          # inner wall, faces the axis
    ])
    return verts, faces


def liquid_surface_mesh(half_x: float, half_y: float, resolution: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat R x R grid over [-half_x, half_x] x [-half_y, half_y] (m), R = ``resolution``.

    Returns vertices (R*R, 3) float64 (vertex r*R + c at grid column c along +x and row r
    along +y, as ``synthetic.blood.surface_grid`` and MuJoCo's height fields order them),
    triangles (2(R-1)^2, 3) int, counter-clockwise seen from above, each cell split along its
    (r, c)-(r+1, c+1) diagonal as MuJoCo triangulates a height field, and texture coordinates
    (R*R, 2) in [0, 1] (u along +x, v along -y: the mapping MuJoCo gave the height field's
    texture, so a calm surface renders as it did).
    """
    xs, ys = np.linspace(-half_x, half_x, resolution), np.linspace(-half_y, half_y, resolution)
    gx, gy = np.meshgrid(xs, ys)
    verts = np.stack([gx, gy, np.zeros_like(gx)], axis=-1).reshape(-1, 3)
    idx = np.arange(resolution * resolution).reshape(resolution, resolution)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()          # (r, c), (r, c+1)
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()            # (r+1, c+1), (r+1, c)
    faces = np.concatenate([np.stack([a, b, c], axis=1), np.stack([a, c, d], axis=1)])
    t = np.linspace(0.0, 1.0, resolution)
    tu, tv = np.meshgrid(t, t)
    return verts, faces, np.stack([tu.ravel(), 1.0 - tv.ravel()], axis=1)


def pole_positions(cfg: GeneratorConfig) -> np.ndarray:
    """(12, 2) pole centres (m) on the board: two groups of six, each 2 columns x 3 rows.

    The inner column of each group is shifted by half a spacing, like the FLS board's pattern.
    """
    b = cfg.board
    s = b.pole_spacing
    pts = []
    for side in (-1.0, 1.0):
        for col in (0, 1):
            for row in (-1, 0, 1):
                x = side * (b.group_offset_x + (col - 0.5) * s * 0.9)
                y = row * s + (0.5 * s * 0.5 if col == (0 if side < 0 else 1) else 0.0)
                pts.append((x, y))
    return np.asarray(pts)


def grasper_body(name: str, material: str, shaft_material: str | None = None) -> str:
    """A grasper as a mocap body: shaft (an occluder), wrist and two jaws, its origin at the jaw
    pivot with +z up the shaft; geoms ``<name>_shaft|wrist|jaw0|jaw1``. Both scenes use it. The
    shaft takes ``shaft_material`` (an insulated shaft) or, without one, the tip's ``material``."""
    return (f'<body name="{name}" mocap="true" pos="0 0 -1">'
            f'<geom name="{name}_shaft" type="cylinder" size="0.0035 0.15" pos="0 0 0.162" material="{shaft_material or material}" group="{GROUP_SCENE}"/>'
            f'<geom name="{name}_wrist" type="cylinder" size="0.0028 0.006" pos="0 0 0.006" material="{material}" group="{GROUP_SCENE}"/>'
            f'<geom name="{name}_jaw0" type="box" size="0.0011 0.0018 0.0065" pos="0.0013 0 -0.0065" material="{material}" group="{GROUP_SCENE}"/>'
            f'<geom name="{name}_jaw1" type="box" size="0.0011 0.0018 0.0065" pos="-0.0013 0 -0.0065" material="{material}" group="{GROUP_SCENE}"/>'
            '</body>')


def render_settings(width: int, height: int, r) -> str:
    """The ``statistic``, ``visual`` and ``default`` elements every scene shares (a
    RenderConfig ``r``): the renderer's depth decoding relies on this near/far and extent."""
    return f"""  <statistic extent="1" center="0 0 0"/>
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <quality shadowsize="{r.shadow_size if r.shadows else 0}" offsamples="{r.msaa_samples}"/>
    <map znear="0.02" zfar="10"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0.1 0.1 0.1"/>
  </visual>
  <default><geom contype="0" conaffinity="0"/></default>"""


def lights_and_camera(r, fovy_deg: float) -> str:
    """The two lights and the RGB-D camera (posed per frame by the scene)."""
    lights = "".join(f'<light name="light{k}" pos="0 0 1" dir="0 0 -1" diffuse="0.5 0.5 0.5" specular="0.3 0.3 0.3" '
                     f'castshadow="{"true" if (k == 0 and r.shadows) else "false"}" cutoff="60"/>' for k in range(2))
    return (f'{lights}\n    <camera name="rgbd" mode="fixed" pos="0 0 0.4" quat="1 0 0 0" '
            f'fovy="{fovy_deg:.6g}"/>')


def _fmt(a) -> str:
    return " ".join(f"{v:.6g}" for v in np.ravel(a))


def build_mjcf(cfg: GeneratorConfig, width: int, height: int) -> str:
    """MJCF XML of the scene for images of ``width`` x ``height`` pixels."""
    b, bl, r = cfg.board, cfg.blood, cfg.render
    bx, by = b.size[0] / 2, b.size[1] / 2
    assets = []
    for k in range(N_BOARD_MATERIALS):
        builtin, mark = [("checker", "none"), ("flat", "random"), ("gradient", "random"), ("flat", "edge")][k]
        assets.append(
            f'<texture name="board_tex{k}" type="2d" builtin="{builtin}" mark="{mark}" random="0.04" '
            f'rgb1="0.85 0.85 0.82" rgb2="0.7 0.72 0.7" markrgb="0.3 0.3 0.3" width="128" height="128"/>'
            f'<material name="board_mat{k}" texture="board_tex{k}" texrepeat="{3 + k} {2 + k}" specular="0.2"/>')
    n = bl.texture_size
    assets.append(f'<texture name="blood_tex" type="2d" builtin="flat" rgb1="1 1 1" width="{n}" height="{n}"/>'
                  f'<material name="blood_mat" texture="blood_tex" texrepeat="1 1" texuniform="false" '
                  f'specular="0.8" shininess="0.95" reflectance="0" rgba="0.5 0.02 0.02 0.85"/>')
    assets.append('<material name="clot_mat" specular="0.6" shininess="0.7" rgba="0.25 0.02 0.02 1"/>'
                  '<material name="pole_mat" specular="0.3" shininess="0.4" rgba="0.9 0.9 0.9 1"/>'
                  '<material name="wall_mat" specular="0.1" rgba="0.8 0.8 0.78 1"/>')
    for t in range(N_TOOLS):
        assets.append(f'<material name="metal{t}" specular="0.9" shininess="0.8" rgba="0.6 0.6 0.62 1"/>'
                      f'<material name="shaft{t}" specular="0.9" shininess="0.8" rgba="0.6 0.6 0.62 1"/>')
    for i in range(b.n_pegs):
        assets.append(f'<material name="peg_mat{i}" specular="0.3" shininess="0.3" rgba="0.9 0.3 0.1 1"/>')
    for name, sides in zip(PEG_SHAPES, (3, 6)):
        # A triangle of the same circumradius is much thinner, so it gets a 1.25x larger one.
        scale = 1.25 if sides == 3 else 1.0
        inner = b.peg_inner_radius * (1.6 if sides == 3 else 1.0)
        v, f = ring_mesh(sides, b.peg_outer_radius * scale, inner, b.peg_height)
        assets.append(f'<mesh name="peg_{name}" vertex="{_fmt(v)}" face="{_fmt(f)}"/>')
    # The liquid's surface: a mesh over the tray on the height field's grid, re-posed every frame
    # (synthetic.peg_scene). A mesh rather than a MuJoCo height field because MuJoCo draws a
    # height field with one normal per triangle, so its lighting and glints showed the grid as
    # blocky facets; a mesh carries our per-vertex normals and shades smoothly. The triangles are
    # the height field's (each grid cell split along the same diagonal), so depth sees the same
    # surface. It collides with nothing, so its shell inertia only has to compile.
    v, f, uv = liquid_surface_mesh(bx, by, bl.hfield_resolution)
    n = np.tile((0.0, 0.0, 1.0), (len(v), 1))
    assets.append(f'<mesh name="blood_surface" vertex="{_fmt(v)}" normal="{_fmt(n)}" texcoord="{_fmt(uv)}" '
                  f'face="{_fmt(f)}" inertia="shell"/>')

    world = [f'<geom name="board" type="box" size="{bx + 0.01:.6g} {by + 0.01:.6g} {b.thickness / 2:.6g}" '
             f'pos="0 0 {-b.thickness / 2:.6g}" material="board_mat0" group="{GROUP_SCENE}"/>',
             '<geom name="table" type="plane" size="1 1 0.01" pos="0 0 -0.0125" rgba="0.25 0.3 0.35 1" '
             f'group="{GROUP_SCENE}"/>']
    wt = 0.004
    for i, (px, py, sx, sy) in enumerate([(0, by + wt, bx + 2 * wt, wt), (0, -by - wt, bx + 2 * wt, wt),
                                          (bx + wt, 0, wt, by), (-bx - wt, 0, wt, by)]):
        world.append(f'<geom name="wall{i}" type="box" size="{sx:.6g} {sy:.6g} {b.wall_height / 2:.6g}" '
                     f'pos="{px:.6g} {py:.6g} {b.wall_height / 2:.6g}" material="wall_mat" group="{GROUP_SCENE}"/>')
    for i, (px, py) in enumerate(pole_positions(cfg)):
        world.append(f'<geom name="pole{i}" type="cylinder" size="{b.pole_radius:.6g} {b.pole_height / 2:.6g}" '
                     f'pos="{px:.6g} {py:.6g} {b.pole_height / 2:.6g}" material="pole_mat" group="{GROUP_SCENE}"/>')
    # a mocap body, so that the scene can move the liquid's level without recompiling; its
    # inertial is given because a flat sheet's own is degenerate (and a mocap body's is unused)
    world.append(f'<body name="blood" mocap="true" pos="0 0 0"><inertial pos="0 0 0" mass="0.001" '
                 f'diaginertia="1e-6 1e-6 1e-6"/><geom name="blood" type="mesh" mesh="blood_surface" '
                 f'material="blood_mat" group="{GROUP_BLOOD}"/></body>')
    for k in range(bl.max_clots):
        world.append(f'<geom name="clot{k}" type="ellipsoid" size="0.004 0.003 0.0015" pos="0 0 -1" '
                     f'material="clot_mat" group="{GROUP_BLOOD}"/>')
    bodies = []
    for i in range(b.n_pegs):
        geoms = "".join(f'<geom name="peg{i}_{s}" type="mesh" mesh="peg_{s}" material="peg_mat{i}" group="{GROUP_SCENE}"/>' for s in PEG_SHAPES)
        bodies.append(f'<body name="peg{i}" mocap="true" pos="0 0 -1">{geoms}</body>')
    for t in range(N_TOOLS):
        bodies.append(grasper_body(f"tool{t}", f"metal{t}", f"shaft{t}"))
    return f"""<mujoco model="asap_peg_transfer">
  <compiler angle="radian"/>
{render_settings(width, height, r)}
  <asset>{''.join(assets)}</asset>
  <worldbody>
    {lights_and_camera(r, cfg.camera.fovy_deg)}
    {''.join(world)}
    {''.join(bodies)}
  </worldbody>
</mujoco>"""
