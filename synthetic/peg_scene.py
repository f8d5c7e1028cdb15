"""The peg-transfer world: one compiled MuJoCo model, named accessors, per-frame state writes.

This is the Physics role (dm_control's split): it knows the model's structure and how to pose
it, not how frames are sampled (:mod:`synthetic.randomization`) or drawn (:mod:`synthetic.render`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.camera import PinholeCamera
from calibration.transforms import make_transform, matrix_to_quat, opengl_to_opencv_camera, quat_to_matrix
from synthetic import mjcf
from synthetic.blood import surface_normals
from synthetic.config import CATEGORIES, GeneratorConfig
from synthetic.gl import load_mujoco
from synthetic.state import SceneState

# Segmentation codes beside instance ids (which are >= 1) in the label image. A tool's
# instance is its tip (jaws and wrist, what the robot tracks); the long shaft is an occluder.
LIQUID, CLOT, SHAFT = -1, -2, -3


@dataclass(frozen=True)
class InstanceSpec:
    """One annotatable object slot. ``instance_id`` is stable across frames (the MOT track id)."""

    instance_id: int
    category: str
    name: str
    geom_ids: tuple[int, ...]
    symmetry: int              # rotational symmetry order about the object's z (0 = continuous)
    flex_ids: tuple[int, ...] = ()   # flexes that draw the object (the skin scene's sheet pieces)


def write_camera_and_lights(m, s, *, specular: float) -> None:
    """Pose the camera (``s.T_world_cam`` OpenCV, ``s.fovy_deg``) and the lights (aimed at the
    origin; specular = ``specular`` x diffuse) and set the headlight, from a scene state ``s``."""
    T_gl = opengl_to_opencv_camera(s.T_world_cam)   # MuJoCo stores the OpenGL-convention pose
    m.cam_pos[0] = T_gl[:3, 3]
    m.cam_quat[0] = matrix_to_quat(T_gl[:3, :3])
    m.cam_fovy[0] = s.fovy_deg
    for k in range(m.nlight):
        m.light_pos[k] = s.light_pos[k]
        m.light_dir[k] = -s.light_pos[k] / np.linalg.norm(s.light_pos[k])
        m.light_diffuse[k] = s.light_diffuse[k]
        m.light_specular[k] = specular * s.light_diffuse[k]
    m.vis.headlight.diffuse[:] = s.headlight
    m.vis.headlight.ambient[:] = 0.5 * s.headlight


BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
"""(8, 3) the corners of a unit box, as signs of its half sizes."""


def geom_box_corners(m, d, geom_ids) -> np.ndarray:
    """(8 * G, 3) world corners of the oriented bounding boxes of the shown geoms of ``geom_ids``."""
    out = []
    for g in geom_ids:
        if m.geom_group[g] == mjcf.GROUP_HIDDEN:
            continue
        centre, half = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
        out.append((centre + BOX_SIGNS * half) @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
    return np.concatenate(out) if out else np.zeros((0, 3))


def open_jaws(m, jaws: tuple[int, int], rest_pos: dict, angle: float) -> None:
    """Swing a grasper's two jaw geoms ``jaws`` (rest positions ``rest_pos``) open by ``angle``
    (rad, each side) about the jaw pivot."""
    for side, g in zip((1.0, -1.0), jaws):
        half_len = -rest_pos[g][2]
        a = side * angle
        m.geom_pos[g] = (rest_pos[g][0] + half_len * np.sin(a), 0.0, -half_len * np.cos(a))
        m.geom_quat[g] = (np.cos(-a / 2), 0.0, np.sin(-a / 2), 0.0)


class PegBoardScene:
    """The compiled scene for images of ``width`` x ``height``.

    Attributes:
        model, data: the MuJoCo model and data (kinematics only; no dynamics are stepped).
        instances: annotatable objects: pegs 1..n, poles, then tools, in this order.
        geom_label: int32 (ngeom + 1,) maps geom id to instance id, LIQUID, CLOT, SHAFT or 0;
            index ``-1`` (the last entry) is the background.
    """

    def __init__(self, config: GeneratorConfig, width: int, height: int) -> None:
        mujoco = load_mujoco()
        self._mj = mujoco
        self.config = config
        self.width, self.height = width, height
        self.model = self._compile(mjcf.build_mjcf(config, width, height))
        self.data = mujoco.MjData(self.model)
        m = self.model
        gid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
        self._gid = gid
        self._mat = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MATERIAL, name)  # noqa: E731
        b = config.board
        inst: list[InstanceSpec] = []
        for i in range(b.n_pegs):
            inst.append(InstanceSpec(len(inst) + 1, "peg", f"peg{i}",
                                     tuple(gid(f"peg{i}_{s}") for s in mjcf.PEG_SHAPES), 3))
        for i in range(mjcf.N_POLES):
            inst.append(InstanceSpec(len(inst) + 1, "pole", f"pole{i}", (gid(f"pole{i}"),), 0))
        for t in range(mjcf.N_TOOLS):
            inst.append(InstanceSpec(len(inst) + 1, "tool", f"tool{t}",
                                     tuple(gid(f"tool{t}_{p}") for p in ("wrist", "jaw0", "jaw1")), 1))
        assert all(s.category in CATEGORIES for s in inst)
        self.instances = inst
        self.geom_label = np.zeros(m.ngeom + 1, dtype=np.int32)
        for s in inst:
            self.geom_label[list(s.geom_ids)] = s.instance_id
        self.blood_geom = gid("blood")
        self.blood_mocap = m.body_mocapid[m.geom_bodyid[self.blood_geom]]
        body = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)  # noqa: E731
        self._peg_mocap = [int(m.body_mocapid[body(f"peg{i}")]) for i in range(b.n_pegs)]
        self._tool_mocap = [int(m.body_mocapid[body(f"tool{t}")]) for t in range(mjcf.N_TOOLS)]
        self.clot_geoms = np.array([gid(f"clot{k}") for k in range(config.blood.max_clots)], dtype=int)
        self.geom_label[self.blood_geom] = LIQUID
        self.geom_label[self.clot_geoms] = CLOT
        self.shaft_geoms = [gid(f"tool{t}_shaft") for t in range(mjcf.N_TOOLS)]
        self.geom_label[self.shaft_geoms] = SHAFT
        self.board_geom = gid("board")
        self.blood_mesh = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MESH, "blood_surface")
        # MuJoCo stores a mesh in its inertial frame and poses the geom to match: the surface's
        # vertices and normals, written in the blood body's frame, go through that pose
        self._blood_mesh_pos = m.geom_pos[self.blood_geom].copy()
        self._blood_mesh_R = quat_to_matrix(m.geom_quat[self.blood_geom])
        self._blood_half = np.array(b.size, dtype=np.float64) / 2
        self._blood_grid = mjcf.liquid_surface_mesh(*self._blood_half, config.blood.hfield_resolution)[0]
        self.blood_texture = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TEXTURE, "blood_tex")
        self.blood_material = self._mat("blood_mat")
        self.pole_xy = mjcf.pole_positions(config)
        self._jaw_geoms = [(gid(f"tool{t}_jaw0"), gid(f"tool{t}_jaw1")) for t in range(mjcf.N_TOOLS)]
        self._jaw_pos0 = {g: m.geom_pos[g].copy() for pair in self._jaw_geoms for g in pair}
        self._default_group = m.geom_group.copy()
        self.flex_label = np.zeros(m.nflex, dtype=np.int32)   # no flexes here (see skin_scene)
        self.state: SceneState | None = None

    def dynamic_assets(self) -> tuple[list[int], list[int]]:
        """(mesh ids, texture ids) that change every frame and must be re-uploaded."""
        return [self.blood_mesh], [self.blood_texture]

    def _compile(self, xml: str):
        """The MjModel of the scene's MJCF (a physical world edits the spec first)."""
        return self._mj.MjModel.from_xml_string(xml)

    # ------------------------------------------------------------------ camera
    def camera_model(self, fovy_deg: float) -> PinholeCamera:
        return PinholeCamera.from_fovy(fovy_deg, self.width, self.height)

    # ------------------------------------------------------------------ state
    def apply(self, s: SceneState) -> None:
        """Write every per-frame parameter of ``s`` into the model and run the kinematics.

        Every varying field is overwritten, so no state carries over from the previous frame.
        """
        mj, m, d = self._mj, self.model, self.data
        cfg = self.config
        m.geom_group[:] = self._default_group
        # strong specular so the wavy liquid throws glints, as under an endoscope light
        write_camera_and_lights(m, s, specular=0.9)
        # board and poles
        m.geom_matid[self.board_geom] = self._mat(f"board_mat{s.board_material}")
        m.mat_rgba[self._mat(f"board_mat{s.board_material}")] = s.board_rgba
        m.mat_rgba[self._mat("pole_mat")] = s.pole_rgba
        # pegs: one body per slot, the unused shape parked in the hidden group
        for i, (peg, spec) in enumerate(zip(s.pegs, self.instances)):
            for k, g in enumerate(spec.geom_ids):
                m.geom_group[g] = mjcf.GROUP_SCENE if (peg.present and k == peg.shape) else mjcf.GROUP_HIDDEN
            m.mat_rgba[self._mat(f"peg_mat{i}")] = peg.rgba
        self._place_pegs(s)
        # tools
        n_pegs = cfg.board.n_pegs
        for t, tool in enumerate(s.tools):
            spec = self.instances[n_pegs + mjcf.N_POLES + t]
            for g in (*spec.geom_ids, self.shaft_geoms[t]):
                m.geom_group[g] = mjcf.GROUP_SCENE if tool.present else mjcf.GROUP_HIDDEN
            d.mocap_pos[self._tool_mocap[t]] = tool.tip if tool.present else (0.0, 0.0, -1.0)
            d.mocap_quat[self._tool_mocap[t]] = matrix_to_quat(tool.rotation)
            m.mat_rgba[self._mat(f"metal{t}")] = tool.rgba
            shaft, insulated = self._mat(f"shaft{t}"), tool.shaft_rgba is not None
            m.mat_rgba[shaft] = tool.shaft_rgba if insulated else tool.rgba
            # the metal's gloss, or a matte polymer's faint sheen
            m.mat_specular[shaft], m.mat_shininess[shaft] = (0.25, 0.3) if insulated else (0.9, 0.8)
            open_jaws(m, self._jaw_geoms[t], self._jaw_pos0, tool.jaw_open)
        self._apply_blood(s)
        mj.mj_forward(m, d)
        self.state = s

    def _place_pegs(self, s: SceneState) -> None:
        """Pose the pegs of ``s`` (here: mocap bodies; a physical world leaves them to physics)."""
        for i, peg in enumerate(s.pegs):
            self.data.mocap_pos[self._peg_mocap[i]] = peg.position if peg.present else (0.0, 0.0, -1.0)
            self.data.mocap_quat[self._peg_mocap[i]] = matrix_to_quat(peg.rotation)

    def _apply_blood(self, s: SceneState) -> None:
        m, bl = self.model, s.blood
        amp = self.config.blood.max_wave_amplitude
        self.data.mocap_pos[self.blood_mocap] = (0.0, 0.0, bl.level)
        heights = np.clip(bl.heights, -amp, amp)        # the waves' designed range (as the height field had)
        verts = self._blood_grid.copy()
        verts[:, 2] = heights.ravel()
        normals = surface_normals(heights, self._blood_half).reshape(-1, 3)
        R, adr, n = self._blood_mesh_R, m.mesh_vertadr[self.blood_mesh], len(verts)
        m.mesh_vert[adr:adr + n] = (verts - self._blood_mesh_pos) @ R      # R^T (v - p), row vectors
        nadr = m.mesh_normaladr[self.blood_mesh]
        m.mesh_normal[nadr:nadr + n] = normals @ R
        m.mat_rgba[self.blood_material] = bl.rgba
        m.mat_specular[self.blood_material] = bl.specular
        tex_adr = m.tex_adr[self.blood_texture]
        m.tex_data[tex_adr:tex_adr + bl.texture.size] = bl.texture.ravel()
        clot_mat = self._mat("clot_mat")
        m.mat_rgba[clot_mat] = (0.22, 0.02, 0.02, 1.0)
        for k, g in enumerate(self.clot_geoms):
            if k < len(bl.clots):
                x, y, z, r, yaw = bl.clots[k]
                m.geom_pos[g] = (x, y, z)
                m.geom_size[g] = (r, 0.7 * r, 0.35 * r)
                m.geom_quat[g] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
                m.geom_group[g] = mjcf.GROUP_BLOOD
            else:
                m.geom_pos[g] = (0.0, 0.0, -1.0)
                m.geom_group[g] = mjcf.GROUP_HIDDEN

    # ------------------------------------------------------------------ ground-truth geometry
    def instance_present(self, spec: InstanceSpec) -> bool:
        return any(self.model.geom_group[g] != mjcf.GROUP_HIDDEN for g in spec.geom_ids)

    def instance_pose(self, spec: InstanceSpec) -> np.ndarray:
        """T_world_obj (4, 4): peg centre, pole centre, or tool jaw pivot (z up the shaft)."""
        m, d = self.model, self.data
        body = m.geom_bodyid[spec.geom_ids[0]]
        if body == 0:  # static geom (pole)
            g = spec.geom_ids[0]
            return make_transform(d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g])
        return make_transform(d.xmat[body].reshape(3, 3), d.xpos[body])

    def instance_box_corners(self, spec: InstanceSpec) -> np.ndarray:
        """(8 * G, 3) world corners of the oriented bounding boxes of the instance's shown geoms."""
        return geom_box_corners(self.model, self.data, spec.geom_ids)
