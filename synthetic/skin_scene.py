"""The burned-skin world: one compiled MuJoCo model per sheet mesh, named accessors, state
writes, and the physics of grasping and cutting.

Instances (stable ids, the MOT track ids): 1 the skin, 2-4 the burns, 5 the grasper (its jaws
and wrist, as in the peg scene), 6 the blade (its edge and holder). Tool shafts are occluders
(``SHAFT``). Frames of independent images pose the sheet kinematically (``SkinState.vertices``);
sequences leave it to physics (:meth:`SkinScene.step`).
"""

from __future__ import annotations

import numpy as np

from calibration.camera import PinholeCamera
from calibration.transforms import make_transform, matrix_to_quat
from synthetic import mjcf
from synthetic.gl import load_mujoco
from synthetic.peg_scene import BOX_SIGNS, SHAFT, InstanceSpec, geom_box_corners, open_jaws, write_camera_and_lights
from synthetic.skin_config import SkinConfig
from synthetic.skin_mesh import SheetMesh, piece_area_centroid
from synthetic.skin_mjcf import GRASP_POINTS, build_skin_mjcf, piece_name, vertex_body
from synthetic.state import SkinState

SKIN_ID, GRASPER_ID, BLADE_ID = 1, 5, 6


def burn_id(k: int) -> int:
    """Instance id of burn ``k`` (0-based)."""
    return 2 + k


class SkinScene:
    """The compiled skin scene of ``mesh`` for images of ``width`` x ``height``.

    Attributes:
        model, data: MuJoCo model and data.
        mesh: the sheet's pieces (0 skin, 1 + k burn k) and their joints.
        instances: skin, burns, grasper, blade (see the module docstring).
        geom_label, flex_label: int32 maps of geom / flex id to instance id or SHAFT (0 else).
    """

    def __init__(self, config: SkinConfig, mesh: SheetMesh, width: int, height: int) -> None:
        mj = load_mujoco()
        self._mj = mj
        self.config, self.mesh = config, mesh
        self.width, self.height = width, height
        self.model = mj.MjModel.from_xml_string(build_skin_mjcf(config, mesh, width, height))
        self.data = mj.MjData(self.model)
        m = self.model
        name2id = lambda kind, name: mj.mj_name2id(m, kind, name)  # noqa: E731
        gid = lambda name: name2id(mj.mjtObj.mjOBJ_GEOM, name)  # noqa: E731
        self._mat = lambda name: name2id(mj.mjtObj.mjOBJ_MATERIAL, name)  # noqa: E731
        self.flex_ids = [name2id(mj.mjtObj.mjOBJ_FLEX, piece_name(k)) for k in range(len(mesh.pieces))]
        inst = [InstanceSpec(SKIN_ID, "skin", "skin", (), 0, (self.flex_ids[0],))]
        for k in range(len(mesh.burns)):
            inst.append(InstanceSpec(burn_id(k), "burn", f"burn{k}", (), 0, (self.flex_ids[1 + k],)))
        inst.append(InstanceSpec(GRASPER_ID, "tool", "grasper",
                                 tuple(gid(f"grasper_{p}") for p in ("wrist", "jaw0", "jaw1")), 1))
        inst.append(InstanceSpec(BLADE_ID, "tool", "blade", (gid("blade_edge"), gid("blade_holder")), 1))
        self.instances = inst
        self.geom_label = np.zeros(m.ngeom + 1, dtype=np.int32)
        for s in inst:
            self.geom_label[list(s.geom_ids)] = s.instance_id
        self.shaft_geoms = [gid("grasper_shaft"), gid("blade_shaft")]
        self.geom_label[self.shaft_geoms] = SHAFT
        self.flex_label = np.zeros(m.nflex, dtype=np.int32)
        for s in inst:
            self.flex_label[list(s.flex_ids)] = s.instance_id
        body = lambda name: name2id(mj.mjtObj.mjOBJ_BODY, name)  # noqa: E731
        self._tool_mocap = [int(m.body_mocapid[body(n)]) for n in ("grasper", "blade")]
        self._tool_geoms = [[g for g in range(m.ngeom) if m.geom_bodyid[g] == body(n)] for n in ("grasper", "blade")]
        self._jaw_geoms = (gid("grasper_jaw0"), gid("grasper_jaw1"))
        self._jaw_pos0 = {g: m.geom_pos[g].copy() for g in self._jaw_geoms}
        # per piece and vertex: the vertex's body (-1 where pinned) and its qpos address
        self._vertex_body = []
        for k, piece in enumerate(mesh.pieces):
            ids = np.array([body(vertex_body(k, v)) for v in range(len(piece.rest))], int)
            self._vertex_body.append(ids)
        self._qpos_adr = [np.where(ids >= 0, m.jnt_qposadr[np.maximum(m.body_jntadr[np.maximum(ids, 0)], 0)], -1)
                          for ids in self._vertex_body]
        eq = lambda name: name2id(mj.mjtObj.mjOBJ_EQUALITY, name)  # noqa: E731
        self.cut_equalities = [np.array([eq(f"cut{j}_{a}") for a, _ in pairs], int)
                               for j, pairs in enumerate(mesh.joints)]
        self.grasp_equalities = [eq(f"grasp{g}") for g in range(GRASP_POINTS)]
        self.sheet_texture = name2id(mj.mjtObj.mjOBJ_TEXTURE, "sheet_tex")
        self.bed_texture = name2id(mj.mjtObj.mjOBJ_TEXTURE, "bed_tex")
        self._default_group = m.geom_group.copy()
        self._default_flex_group = m.flex_group.copy()
        self.state: SkinState | None = None

    def dynamic_assets(self) -> tuple[list[int], list[int]]:
        """(mesh ids, texture ids) to re-upload before a frame is drawn."""
        return [], [self.sheet_texture, self.bed_texture]

    def camera_model(self, fovy_deg: float) -> PinholeCamera:
        return PinholeCamera.from_fovy(fovy_deg, self.width, self.height)

    # ------------------------------------------------------------------ state
    def apply(self, s: SkinState) -> None:
        """Write ``s`` into the model (camera, lights, textures, tools, removed burns and, for
        kinematic frames, the sheet's vertices) and run the kinematics. Physics state (the
        vertices of a simulated sheet, the joints) is left as it is when ``s.vertices`` is None.
        """
        mj, m, d = self._mj, self.model, self.data
        m.geom_group[:] = self._default_group
        m.flex_group[:] = self._default_flex_group
        write_camera_and_lights(m, s, specular=0.6)
        for tex, img in ((self.sheet_texture, s.sheet_texture), (self.bed_texture, s.bed_texture)):
            adr = m.tex_adr[tex]
            m.tex_data[adr:adr + img.size] = img.ravel()
        m.mat_specular[self._mat("sheet_mat")] = s.sheet_specular
        for k, gone in enumerate(s.removed):
            if gone:
                m.flex_group[self.flex_ids[1 + k]] = mjcf.GROUP_HIDDEN
        for t, tool in enumerate(s.tools):
            for g in self._tool_geoms[t]:
                m.geom_group[g] = mjcf.GROUP_SCENE if tool.present else mjcf.GROUP_HIDDEN
            self.place_tool(t, tool.tip if tool.present else np.array([0.0, 0.0, -1.0]), tool.rotation)
            m.mat_rgba[self._mat(f"metal{t}")] = tool.rgba
        open_jaws(m, self._jaw_geoms, self._jaw_pos0, s.tools[0].jaw_open)
        if s.vertices is not None:
            self.set_vertices(s.vertices)
        mj.mj_forward(m, d)
        self.state = s

    def place_tool(self, t: int, tip: np.ndarray, rotation: np.ndarray) -> None:
        """Pose tool ``t`` (0 grasper, 1 blade) by its mocap body: jaw pivot / blade edge point."""
        self.data.mocap_pos[self._tool_mocap[t]] = tip
        self.data.mocap_quat[self._tool_mocap[t]] = matrix_to_quat(rotation)

    def tool_tip(self, t: int) -> np.ndarray:
        """(3,) where tool ``t``'s mocap body is now (world, m)."""
        return self.data.mocap_pos[self._tool_mocap[t]].copy()

    def set_vertices(self, vertices: list[np.ndarray]) -> None:
        """Pose every free vertex kinematically (per piece (V, 3) world positions); pinned
        vertices stay where they are. Velocities are zeroed."""
        m, d = self.model, self.data
        for k, v in enumerate(vertices):
            ids, adr = self._vertex_body[k], self._qpos_adr[k]
            free = ids >= 0
            for axis in range(3):
                d.qpos[adr[free] + axis] = v[free, axis] - m.body_pos[ids[free], axis]
        d.qvel[:] = 0.0

    # ------------------------------------------------------------------ physics
    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._mj.mj_step(self.model, self.data)

    def grasp(self, piece: int, point: np.ndarray) -> np.ndarray:
        """Close the grasper on the free vertices of ``piece`` nearest ``point`` (world, m):
        each is tied to the grasper where it is now (a ``connect`` whose anchors are the
        current relative positions). Returns their indices."""
        m, d = self.model, self.data
        verts = self.piece_vertices(piece)
        free = np.flatnonzero(self._vertex_body[piece] >= 0)
        nearest = free[np.argsort(np.linalg.norm(verts[free] - point, axis=1))[:GRASP_POINTS]]
        g_body = m.eq_obj1id[self.grasp_equalities[0]]
        R, p = d.xmat[g_body].reshape(3, 3), d.xpos[g_body]
        for eq, v in zip(self.grasp_equalities, nearest):
            m.eq_obj2id[eq] = self._vertex_body[piece][v]
            m.eq_data[eq, :3] = R.T @ (verts[v] - p)   # anchor in the grasper's frame
            m.eq_data[eq, 3:6] = 0.0                   # ... at the vertex body's origin
            d.eq_active[eq] = 1
        return nearest

    def release(self) -> None:
        for eq in self.grasp_equalities:
            self.data.eq_active[eq] = 0

    def cut(self, burn: int, joint: int) -> None:
        """Release joint ``joint`` (boundary order) between burn ``burn`` and the skin."""
        self.data.eq_active[self.cut_equalities[burn][joint]] = 0

    def attached(self, burn: int) -> np.ndarray:
        """bool (B,): which boundary joints of ``burn`` still hold."""
        return self.data.eq_active[self.cut_equalities[burn]].astype(bool)

    # ------------------------------------------------------------------ geometry
    def piece_vertices(self, piece: int) -> np.ndarray:
        """(V, 3) world positions of ``piece``'s vertices now."""
        m, d = self.model, self.data
        f = self.flex_ids[piece]
        adr, n = m.flex_vertadr[f], m.flex_vertnum[f]
        return d.flexvert_xpos[adr:adr + n].copy()

    def instance_present(self, spec: InstanceSpec) -> bool:
        if spec.flex_ids:
            return any(self.model.flex_group[f] != mjcf.GROUP_HIDDEN for f in spec.flex_ids)
        return any(self.model.geom_group[g] != mjcf.GROUP_HIDDEN for g in spec.geom_ids)

    def _piece_of(self, spec: InstanceSpec) -> int:
        return self.flex_ids.index(spec.flex_ids[0])

    def surface_frame(self, piece: int) -> np.ndarray:
        """T_world_obj (4, 4) of a sheet piece: its area centroid, z along its mean normal,
        x along the rest frame's x projected on the surface (so it turns with the tissue); on
        the upper surface (:meth:`top_surface`)."""
        v = self.top_surface(piece)
        tris = self.mesh.pieces[piece].triangles
        _, centre = piece_area_centroid(v, tris)
        a, b, c = (v[tris[:, k]] for k in range(3))
        normal = np.cross(b - a, c - a).sum(axis=0)
        z = normal / max(np.linalg.norm(normal), 1e-12)
        rest = self.mesh.pieces[piece].rest
        # the piece's own x: the least-squares linear map of rest x onto the current positions
        A = np.c_[rest[:, :2], np.ones(len(rest))]
        coef, *_ = np.linalg.lstsq(A, v, rcond=None)
        x = coef[0] - z * (coef[0] @ z)
        if np.linalg.norm(x) < 1e-9:
            x = np.array([1.0, 0.0, 0.0]) - z * z[0]
        x /= np.linalg.norm(x)
        return make_transform(np.stack([x, np.cross(z, x), z], axis=1), centre)

    def instance_pose(self, spec: InstanceSpec) -> np.ndarray:
        """T_world_obj (4, 4): sheet pieces by :meth:`surface_frame`, tools by their body."""
        if spec.flex_ids:
            return self.surface_frame(self._piece_of(spec))
        m, d = self.model, self.data
        b = m.geom_bodyid[spec.geom_ids[0]]
        return make_transform(d.xmat[b].reshape(3, 3), d.xpos[b])

    def instance_box_corners(self, spec: InstanceSpec) -> np.ndarray:
        """(8 * K, 3) world corners bounding the instance: the axis-aligned box of a piece's
        vertices (grown by the flex radius), the oriented boxes of a tool's shown geoms."""
        if not spec.flex_ids:
            return geom_box_corners(self.model, self.data, spec.geom_ids)
        if not self.instance_present(spec):
            return np.zeros((0, 3))
        v = self.piece_vertices(self._piece_of(spec))
        r = float(self.model.flex_radius[spec.flex_ids[0]])
        lo, hi = v.min(axis=0) - r, v.max(axis=0) + r
        return (lo + hi) / 2 + BOX_SIGNS * (hi - lo) / 2

    def top_surface(self, piece: int) -> np.ndarray:
        """(V, 3) the piece's vertices lifted to its upper surface (what a camera sees): the
        flex's radius (half the skin's thickness) along the area-weighted vertex normals."""
        v = self.piece_vertices(piece)
        tris = self.mesh.pieces[piece].triangles
        a, b, c = (v[tris[:, k]] for k in range(3))
        face = np.cross(b - a, c - a)            # length = 2 x area: area-weighted
        normals = np.zeros_like(v)
        for k in range(3):
            np.add.at(normals, tris[:, k], face)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        return v + float(self.model.flex_radius[self.flex_ids[piece]]) * normals

    def burn_geometry(self, k: int) -> dict:
        """Burn ``k``'s ground-truth geometry now, on its upper surface: area (m^2), area
        centroid (3,), and boundary (B, 3), the outline's vertices in order around it (the cut
        path), world metres."""
        piece = 1 + k
        v = self.top_surface(piece)
        area, centre = piece_area_centroid(v, self.mesh.pieces[piece].triangles)
        return {"area_m2": area, "centroid": centre, "boundary": v[self.mesh.pieces[piece].boundary]}
