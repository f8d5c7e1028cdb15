"""MJCF of the burned-skin scene: a tissue bed, the skin sheet and its burn pieces as flexes,
a grasper and a blade.

Unlike the peg board, the skin's mesh changes with every unit of work (the burns' shapes are
drawn per frame or per sequence), so a model is compiled per unit; everything else that varies
(lights, camera, colours, the sheet's texture, tool poses) is written into the compiled arrays
by :mod:`synthetic.skin_scene`.

Physics: the skin and each burn are 2D flexes (``flexcomp type="direct"``) with membrane and
bending elasticity, integrated with MuJoCo's ``discrete`` integrator (MuJoCo 4 integrates flex
elasticity only with ``discrete`` or ``Euler``). The sheet's outer edge is pinned (a skin pad
clamped to its board); the rest lies on the bed under gravity (flex-plane contacts). Burn and
skin share their boundary vertices through ``connect`` equalities (active until cut). Up to
:data:`GRASP_POINTS` ``connect`` equalities tie grasped vertices to the grasper (off until the
jaws close). The tools themselves do not collide with the tissue (kinematic, scripted).
"""

from __future__ import annotations

import numpy as np

from synthetic.mjcf import GROUP_SCENE, _fmt, grasper_body, lights_and_camera, render_settings
from synthetic.skin_config import SkinConfig
from synthetic.skin_mesh import SheetMesh, edge_vertices

GRASP_POINTS = 4


def piece_name(k: int) -> str:
    """Flex name of piece ``k`` (0 skin, 1 + j burn j)."""
    return "skin" if k == 0 else f"burn{k - 1}"


def vertex_body(piece: int, vertex: int) -> str:
    """Body name MuJoCo's flexcomp gives a free vertex: ``<flex name>_<index>``."""
    return f"{piece_name(piece)}_{vertex}"


def build_skin_mjcf(cfg: SkinConfig, mesh: SheetMesh, width: int, height: int) -> str:
    """MJCF XML of the scene with ``mesh`` for images of ``width`` x ``height`` pixels."""
    s, r = cfg.sheet, cfg.render
    n = cfg.sheet.texture_size
    bx, by = cfg.bed.size[0] / 2, cfg.bed.size[1] / 2
    assets = [
        f'<texture name="sheet_tex" type="2d" builtin="flat" rgb1="1 1 1" width="{n}" height="{n}"/>'
        '<material name="sheet_mat" texture="sheet_tex" specular="0.3" shininess="0.3" rgba="1 1 1 1"/>',
        f'<texture name="bed_tex" type="2d" builtin="flat" rgb1="1 1 1" width="{n // 2}" height="{n // 2}"/>'
        '<material name="bed_mat" texture="bed_tex" texrepeat="1 1" specular="0.4" shininess="0.5" rgba="1 1 1 1"/>',
        '<material name="table_mat" specular="0.1" rgba="0.25 0.3 0.35 1"/>',
        '<material name="metal0" specular="0.9" shininess="0.8" rgba="0.6 0.6 0.62 1"/>',
        '<material name="metal1" specular="0.95" shininess="0.9" rgba="0.7 0.7 0.72 1"/>',
    ]
    flexes = []
    thickness = s.thickness
    z0 = thickness / 2
    for k, piece in enumerate(mesh.pieces):
        pts = piece.rest + np.array([0.0, 0.0, z0])
        pin = ""
        if k == 0:
            edge = edge_vertices(piece, s.size)
            pin = f'<pin id="{_fmt(edge)}"/>'
        flexes.append(
            f'<flexcomp name="{piece_name(k)}" type="direct" dim="2" dof="full" point="{_fmt(pts)}" '
            f'element="{_fmt(piece.triangles)}" texcoord="{_fmt(piece.uv)}" radius="{z0:.6g}" '
            f'mass="{s.density * s.size[0] * s.size[1] * thickness * len(piece.rest) / _n_vertices(mesh):.6g}" '
            f'material="sheet_mat" group="{GROUP_SCENE}">'
            f'<elasticity young="{s.young:.6g}" poisson="{s.poisson:.6g}" thickness="{thickness:.6g}" '
            f'damping="{s.damping:.6g}" elastic2d="both"/>'
            f'<contact condim="3" selfcollide="none" friction="{s.friction:.6g}" '
            f'solref="{s.contact_timeconst:.6g} 1"/>'
            f'<edge equality="false"/>{pin}</flexcomp>')
    equalities = []
    for j, pairs in enumerate(mesh.joints):
        for a, b in pairs:
            equalities.append(f'<connect name="cut{j}_{a}" body1="{vertex_body(1 + j, a)}" body2="{vertex_body(0, b)}" '
                              f'anchor="0 0 0" solref="{s.joint_timeconst:.6g} 1"/>')
    any_body = vertex_body(1, 0)
    for g in range(GRASP_POINTS):
        equalities.append(f'<connect name="grasp{g}" body1="grasper" body2="{any_body}" anchor="0 0 0" '
                          f'active="false" solref="{s.joint_timeconst:.6g} 1"/>')
    # the blade's body origin is the point of its cutting edge (what touches the skin)
    tools = grasper_body("grasper", "metal0") + (
        '<body name="blade" mocap="true" pos="0 0 -1">'
        f'<geom name="blade_shaft" type="cylinder" size="0.003 0.15" pos="0 0 0.169" material="metal1" group="{GROUP_SCENE}"/>'
        f'<geom name="blade_holder" type="cylinder" size="0.0024 0.005" pos="0 0 0.014" material="metal1" group="{GROUP_SCENE}"/>'
        f'<geom name="blade_edge" type="box" size="0.0004 0.003 0.0045" pos="0 0.0015 0.0045" material="metal1" group="{GROUP_SCENE}"/>'
        '</body>')
    return f"""<mujoco model="asap_burned_skin">
  <compiler angle="radian"/>
  <option timestep="{s.timestep:.6g}" integrator="discrete" gravity="0 0 -9.81"/>
  <size memory="32M"/>
{render_settings(width, height, r)}
  <asset>{''.join(assets)}</asset>
  <worldbody>
    {lights_and_camera(r, cfg.camera.fovy_deg)}
    <geom name="bed" type="plane" size="{bx:.6g} {by:.6g} 0.01" material="bed_mat" contype="1" conaffinity="1"
          friction="{s.friction:.6g}" group="{GROUP_SCENE}"/>
    <geom name="bed_side" type="box" size="{bx:.6g} {by:.6g} 0.01" pos="0 0 -0.0101" material="bed_mat" group="{GROUP_SCENE}"/>
    <geom name="table" type="plane" size="1 1 0.01" pos="0 0 -0.0202" material="table_mat" group="{GROUP_SCENE}"/>
    {''.join(flexes)}
    {tools}
  </worldbody>
  <equality>{''.join(equalities)}</equality>
</mujoco>"""


def _n_vertices(mesh: SheetMesh) -> int:
    return sum(len(p.rest) for p in mesh.pieces)
