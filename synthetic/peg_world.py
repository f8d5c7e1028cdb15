"""A physical peg-transfer world: the generator's board, poles, pegs, blood and camera, with physics.

The look is the generator's (``PegBoardScene``, the same renderer and depth-sensor model), so the
robot's vision sees frames like its training data. What this adds:

- **Pegs are free bodies.** MuJoCo collides a mesh as its convex hull, which would fill the
  ring's hole, so each ring collides as one box per side (group 4, never drawn) while its mesh
  is only drawn. Poles, board and table collide; the liquid, clots and tools do not (nothing
  but a grasp moves a peg with a tool).
- **Two tools as a robot drives them**: mocap bodies moved at the physics rate toward the
  commanded tip position (robot base frame), shaft azimuth and jaw opening, with speed and
  acceleration limits, and an actuation bias of 1-2 mm per trial that the robot is not told
  (cable-driven arms are off by that much), so placing by calibration alone is not enough.
- **A grasp that holds only when the closed jaws straddle the peg wall**: when a jaw closes
  below ``close_below`` with its grip point inside a ring's wall, a weld between tool and peg
  is switched on with their relative pose at that moment; opening above ``open_above``
  releases it. Two tools may hold one peg (the hand-over).
- **Truth for scoring only**: peg poses, which pole a peg sits on, which tool holds it.

What is not physical: the jaws do not touch the peg (the weld stands in for friction between
jaw and wall), the tools pass through everything, and the liquid exerts no force.

Units: metres, seconds, radians. The world frame has the board top at z = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from calibration.frame import RGBDFrame
from calibration.transforms import make_transform, matrix_to_quat, quat_to_matrix, rotation_about_z
from synthetic import mjcf
from synthetic.blood import blood_at
from synthetic.config import GeneratorConfig
from synthetic.depth_sensor import simulate_depth
from synthetic.peg_scene import CLOT, LIQUID, PegBoardScene
from synthetic.randomization import sample_frame_state, tool_rotation
from synthetic.state import PegState, SceneState

GROUP_COLLIDER = 4            # ring walls: collide, never drawn (the renderer draws groups 0-2)
LEFT_POLES = tuple(range(6))  # x < 0
RIGHT_POLES = tuple(range(6, 12))


@dataclass(frozen=True)
class ToolLimits:
    """How a tool may move (a cable-driven arm's, roughly)."""

    max_speed: float = 0.1           # m/s
    max_accel: float = 1.0           # m/s^2
    jaw_speed: float = 3.0           # rad/s of jaw half-angle
    azimuth_speed: float = 3.0       # rad/s of shaft azimuth
    close_below: float = math.radians(6.0)   # a jaw closing past this grasps (if it straddles a wall)
    open_above: float = math.radians(12.0)   # ... and opening past this releases
    elevation: float = math.radians(60.0)    # shaft elevation above the board plane


@dataclass(frozen=True)
class WorldConfig:
    width: int = 640
    height: int = 480
    physics_dt: float = 0.002        # s; rings seat reliably on 2.5 mm poles at 2 ms (LOOP-ANCHORS)
    camera_hz: float = 5.0           # frames per second of world time
    bias_mm: tuple[float, float] = (1.0, 2.0)   # per-trial actuation bias magnitude, uniform in this range
    grip_depth: float = 0.004        # grip point below the jaw pivot (m), inside the 13 mm jaws
    wall_tolerance: float = 0.0005   # the grip point may sit this far outside the wall and still grasp
    limits: ToolLimits = field(default_factory=ToolLimits)
    # The robot's base frame in the world: beside the board, rotated, so a frame mix-up shows.
    base_xyz: tuple[float, float, float] = (0.0, -0.20, 0.05)
    base_yaw: float = math.pi / 2


@dataclass
class _Tool:
    pos: np.ndarray           # believed tip (base frame): what the robot commanded and integrated
    vel: np.ndarray
    azimuth: float
    jaw: float
    target: np.ndarray
    target_azimuth: float
    target_jaw: float
    holding: set = field(default_factory=set)
    rotation_cache: tuple | None = None     # (key, R, quaternion): see PegWorld._tool_rotation_world


@dataclass(frozen=True)
class PegTruth:
    index: int
    shape: str                # "tri" / "hex"
    T_world_peg: np.ndarray   # (4, 4)
    pole: int                 # the pole it is seated on, -1 if none
    held_by: tuple[int, ...]  # tools whose weld holds it
    speed: float              # m/s of its centre


def _regular_polygon_normals(sides: int) -> np.ndarray:
    """(sides, 2) unit normals of a ring's sides (first vertex at angle pi/2, as ``mjcf.ring_mesh``)."""
    phi = math.pi / 2 + 2 * math.pi * (np.arange(sides) + 0.5) / sides
    return np.stack([np.cos(phi), np.sin(phi)], axis=1)


class PhysicalPegScene(PegBoardScene):
    """``PegBoardScene`` with free-body pegs colliding as box walls, colliding poles and board,
    weld constraints (inactive) for every tool-peg pair, and gravity."""

    def __init__(self, config: GeneratorConfig, width: int, height: int, shapes: tuple[int, ...], dt: float) -> None:
        self._shapes, self._dt = shapes, dt
        super().__init__(config, width, height)
        mj, m = self._mj, self.model
        body = lambda name: mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, name)  # noqa: E731
        self.peg_bodies = [body(f"peg{i}") for i in range(config.board.n_pegs)]
        self.peg_qpos = [int(m.jnt_qposadr[m.body_jntadr[b]]) for b in self.peg_bodies]
        self.peg_dof = [int(m.jnt_dofadr[m.body_jntadr[b]]) for b in self.peg_bodies]
        self.weld = {(t, i): mj.mj_name2id(m, mj.mjtObj.mjOBJ_EQUALITY, f"grasp{t}_{i}")
                     for t in range(mjcf.N_TOOLS) for i in range(config.board.n_pegs)}

    def _compile(self, xml: str):
        mj = self._mj
        spec = mj.MjSpec.from_string(xml)
        spec.option.timestep = self._dt
        b = self.config.board
        for name in ("board", "table", *(f"pole{i}" for i in range(mjcf.N_POLES))):
            g = spec.geom(name)
            g.contype, g.conaffinity = 1, 1
        for i, shape in enumerate(self._shapes):
            peg = spec.body(f"peg{i}")
            peg.mocap = False
            peg.add_freejoint()
            for s in mjcf.PEG_SHAPES:   # the drawn meshes carry no mass and collide with nothing
                spec.geom(f"peg{i}_{s}").mass = 0.0
            sides, outer, inner = self._ring(shape)
            a_out, a_in = outer * math.cos(math.pi / sides), inner * math.cos(math.pi / sides)
            half_len = outer * math.sin(math.pi / sides)
            for k, (nx, ny) in enumerate(_regular_polygon_normals(sides)):
                rc, yaw = (a_out + a_in) / 2, math.atan2(ny, nx)
                peg.add_geom(name=f"peg{i}_wall{k}", type=mj.mjtGeom.mjGEOM_BOX,
                             size=[(a_out - a_in) / 2, half_len, b.peg_height / 2],
                             pos=[rc * nx, rc * ny, 0.0], quat=[math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)],
                             group=GROUP_COLLIDER, contype=1, conaffinity=1, density=1150.0,
                             friction=[0.6, 0.01, 0.001], rgba=[0, 0, 0, 0])
            for t in range(mjcf.N_TOOLS):
                # stiff (time constant 2 physics steps): the default 20 ms lets a held ring sag ~1.3 mm
                spec.add_equality(name=f"grasp{t}_{i}", type=mj.mjtEq.mjEQ_WELD, name1=f"tool{t}", name2=f"peg{i}",
                                  objtype=mj.mjtObj.mjOBJ_BODY, active=False, solref=[2 * self._dt, 1.0])
        return spec.compile()

    def _ring(self, shape: int) -> tuple[int, float, float]:
        """(sides, outer circumradius, inner circumradius) of shape 0 (tri) or 1 (hex), as mjcf builds them."""
        b = self.config.board
        if mjcf.PEG_SHAPES[shape] == "hex":
            return 6, b.peg_outer_radius, b.peg_inner_radius
        return 3, b.peg_outer_radius * 1.25, b.peg_inner_radius * 1.6

    def _place_pegs(self, s: SceneState) -> None:
        """Pegs move by physics; :meth:`PegWorld.reset` sets their initial pose."""


class PegWorld:
    """The physical world the robot acts in. Seed it with :meth:`reset`; drive the tools with
    :meth:`command`; advance with :meth:`step`; look with :meth:`render`; score with :meth:`truth`.

    Args:
        config: the generator's config (board, camera, blood, sensor); default the shipped one.
        world: :class:`WorldConfig` (image size, physics rate, camera rate, tool limits, bias).
    """

    def __init__(self, config: GeneratorConfig | None = None, *, world: WorldConfig | None = None) -> None:
        self.config = config or GeneratorConfig()
        self.world = world or WorldConfig()
        self.scene: PhysicalPegScene | None = None
        self._renderer = None
        self._shapes: tuple[int, ...] | None = None
        self.T_world_base = make_transform(rotation_about_z(self.world.base_yaw), np.array(self.world.base_xyz))
        self.time = 0.0

    # ---------------------------------------------------------------------------- set-up
    def reset(self, seed: int, *, turbulence: float = 1.0, source: tuple[int, ...] = LEFT_POLES) -> None:
        """A new trial: layout, camera, lights, blood and the actuation bias from ``seed``.

        Every peg starts seated on a pole of ``source`` (one group of six), at rest.
        """
        if not 0.0 <= turbulence <= 1.0:
            raise ValueError(f"turbulence must be in [0, 1], got {turbulence}")
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7065675F]))   # "peg_" world stream
        self._render_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x72656E64]))
        cfg, b = self.config, self.config.board
        pole_xy = mjcf.pole_positions(cfg)
        state, blood = sample_frame_state(rng, cfg, turbulence, pole_xy)
        poles = rng.permutation(np.array(source))[:b.n_pegs]
        shape = int(rng.random() < b.p_hexagonal)
        pegs = [PegState(present=True, shape=shape, position=np.array([*pole_xy[p], b.peg_height / 2]),
                         rotation=rotation_about_z(float(rng.uniform(0, 2 * math.pi))), rgba=state.pegs[i].rgba,
                         pole=int(p)) for i, p in enumerate(poles)]
        state.pegs = pegs
        self._blood_params, self._blood_t0 = blood, float(rng.uniform(0, 100))
        shapes = tuple(p.shape for p in pegs)
        if self.scene is None or shapes != self._shapes:
            self._build(shapes)
        m, d = self.scene.model, self.scene.data
        self._mj.mj_resetData(m, d)
        for i, peg in enumerate(pegs):
            q = self.scene.peg_qpos[i]
            d.qpos[q:q + 3] = peg.position
            d.qpos[q + 3:q + 7] = matrix_to_quat(peg.rotation)
        m.eq_active0[:] = 0
        d.eq_active[:] = 0
        bias_dir = rng.standard_normal(3)
        self.bias_world = bias_dir / np.linalg.norm(bias_dir) * rng.uniform(*self.world.bias_mm) / 1000.0
        homes = [self.world_to_base((-0.03, 0.0, 0.07)), self.world_to_base((0.03, 0.0, 0.07))]  # above the board
        self._tools = []
        for t in range(mjcf.N_TOOLS):
            az = math.pi / 2 + (0.6 if t == 0 else -0.6)
            self._tools.append(_Tool(pos=homes[t].copy(), vel=np.zeros(3), azimuth=az, jaw=math.radians(30),
                                     target=homes[t].copy(), target_azimuth=az, target_jaw=math.radians(30)))
        for tool in state.tools:
            tool.present = True
        self._state = state
        self.pegs_initial = [p.pole for p in pegs]
        self.shapes = [mjcf.PEG_SHAPES[s] for s in shapes]
        self.time = 0.0
        self._next_frame = 0.0
        self._frame_index = 0
        self._sync_tools()
        self.scene.apply(self._state)

    def place_pegs(self, shapes: tuple[str, ...], poses_world: list[np.ndarray]) -> None:
        """Rings of ``shapes`` (``"hex"``/``"tri"``, one per peg) at ``poses_world`` ((4, 4) each),
        at rest and released; tools, time and blood are kept. For the operator's replica, which
        places the objects the robot reports (call :meth:`reset` once first)."""
        if len(shapes) != self.config.board.n_pegs or len(poses_world) != len(shapes):
            raise ValueError(f"need {self.config.board.n_pegs} shapes and poses, got {len(shapes)} and {len(poses_world)}")
        codes = tuple(mjcf.PEG_SHAPES.index(sh) for sh in shapes)
        if codes != self._shapes:
            self._build(codes)
        m, d = self.scene.model, self.scene.data
        self._mj.mj_resetData(m, d)
        for i, T in enumerate(poses_world):
            self._set_peg_pose(i, T)
            self._state.pegs[i].shape = codes[i]
        m.eq_active0[:] = 0
        d.eq_active[:] = 0
        for t in self._tools:
            t.holding.clear()
        self.shapes = list(shapes)
        self._sync_tools()
        self._mj.mj_forward(m, d)

    def move_peg(self, index: int, pose_world: np.ndarray) -> None:
        """Ring ``index`` to ``pose_world`` ((4, 4)), at rest; every other body, weld and the
        time are kept (the replica's correction of one ring, :meth:`place_pegs` for all).
        Raises ValueError for a ring a tool holds."""
        if self.held_by(index):
            raise ValueError(f"ring {index} is held by a tool; release it before moving it")
        self._set_peg_pose(index, pose_world)
        self._mj.mj_forward(self.scene.model, self.scene.data)

    def _set_peg_pose(self, index: int, pose_world: np.ndarray) -> None:
        """Ring ``index``'s free joint to ``pose_world`` ((4, 4)) at rest (no forward pass)."""
        d = self.scene.data
        q, dof = self.scene.peg_qpos[index], self.scene.peg_dof[index]
        d.qpos[q:q + 3] = pose_world[:3, 3]
        d.qpos[q + 3:q + 7] = matrix_to_quat(pose_world[:3, :3])
        d.qvel[dof:dof + 6] = 0.0
        self._state.pegs[index].position = pose_world[:3, 3].copy()

    def held_by(self, index: int) -> tuple[int, ...]:
        """The tools whose weld holds ring ``index`` now."""
        d = self.scene.data
        return tuple(t for t in range(mjcf.N_TOOLS) if d.eq_active[self.scene.weld[(t, index)]])

    def _build(self, shapes: tuple[int, ...]) -> None:
        self.close()
        w = self.world
        self.scene = PhysicalPegScene(self.config, w.width, w.height, shapes, w.physics_dt)
        self._mj = self.scene._mj
        self._shapes = shapes
        self._normals = {s: _regular_polygon_normals(self.scene._ring(s)[0]) for s in set(shapes)}

    @property
    def renderer(self):
        """The scene's :class:`~synthetic.render.SceneRenderer`, made on first use: a world that
        is never rendered (the operator's replica in a sweep) holds no GL context. Call
        :meth:`close` when done with a world that was rendered: a GL context left to the garbage
        collector is freed in whichever context is current then, and takes that one's buffers
        with it (seen: a sweep worker's robot camera rendering a wrong first frame after the
        previous trial's replica was collected)."""
        if self._renderer is None:
            from synthetic.render import SceneRenderer

            self._renderer = SceneRenderer(self.scene)
        return self._renderer

    def close(self) -> None:
        """Free the GL context (if any); the world stays usable and renders again on demand."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ---------------------------------------------------------------------------- the robot's side
    def command(self, tool: int, *, tip: np.ndarray | None = None, azimuth: float | None = None,
                jaw: float | None = None) -> None:
        """Targets for ``tool`` (0 or 1): jaw-pivot position (m, robot base frame), shaft azimuth
        (rad, base frame), jaw opening half-angle (rad). The tool moves there within its limits."""
        if tool not in (0, 1):
            raise ValueError(f"tool must be 0 or 1, got {tool}")
        t = self._tools[tool]
        if tip is not None:
            tip = np.asarray(tip, dtype=float)
            if tip.shape != (3,) or not np.all(np.isfinite(tip)):
                raise ValueError(f"tip must be a finite (3,) position, got {tip!r}")
            t.target = tip.copy()
        if azimuth is not None:
            t.target_azimuth = float(azimuth)
        if jaw is not None:
            if not 0.0 <= jaw <= math.radians(45):
                raise ValueError(f"jaw must be in [0, 45 deg], got {math.degrees(jaw):.1f} deg")
            t.target_jaw = float(jaw)

    def tool_reading(self, tool: int) -> tuple[np.ndarray, float, float, bool]:
        """What the robot's own kinematics report: (tip (3,) base frame, azimuth, jaw, arrived).
        The tip is where the robot *believes* the tool is; the truth is off by the bias."""
        t = self._tools[tool]
        arrived = (np.linalg.norm(t.target - t.pos) < 1e-4 and np.linalg.norm(t.vel) < 1e-3
                   and abs(t.jaw - t.target_jaw) < 1e-3 and abs(t.azimuth - t.target_azimuth) < 1e-3)
        return t.pos.copy(), t.azimuth, t.jaw, bool(arrived)

    def step(self, duration: float) -> None:
        """Advance the world by ``duration`` seconds (a whole number of physics steps)."""
        if duration < 0:
            raise ValueError(f"duration must be >= 0, got {duration}")
        dt = self.world.physics_dt
        for _ in range(int(round(duration / dt))):
            for k, t in enumerate(self._tools):
                self._move(k, t, dt)
            self._sync_tools()
            self._mj.mj_step(self.scene.model, self.scene.data)
            self.time += dt

    def _move(self, k: int, t: _Tool, dt: float) -> None:
        if (t.jaw == t.target_jaw and t.azimuth == t.target_azimuth and not t.vel.any()
                and np.array_equal(t.pos, t.target)):
            return                      # at rest where it was sent: this step would change nothing
        lim = self.world.limits
        err = t.target - t.pos
        dist = float(np.linalg.norm(err))
        # speed toward the target that can still stop in time, then limited acceleration
        v_want = err / dist * min(lim.max_speed, math.sqrt(2 * lim.max_accel * dist)) if dist > 1e-9 else np.zeros(3)
        dv = v_want - t.vel
        n = float(np.linalg.norm(dv))
        if n > lim.max_accel * dt:
            dv *= lim.max_accel * dt / n
        t.vel = t.vel + dv
        step = t.vel * dt
        t.pos = t.target.copy() if np.linalg.norm(step) >= dist and dist < 1e-4 else t.pos + step
        if dist < 1e-5 and np.linalg.norm(t.vel) < lim.max_accel * dt:
            t.pos, t.vel = t.target.copy(), np.zeros(3)
        t.azimuth += float(np.clip(t.target_azimuth - t.azimuth, -lim.azimuth_speed * dt, lim.azimuth_speed * dt))
        before = t.jaw
        t.jaw += float(np.clip(t.target_jaw - t.jaw, -lim.jaw_speed * dt, lim.jaw_speed * dt))
        if before >= lim.close_below > t.jaw:
            self._grasp(k)
        elif before <= lim.open_above < t.jaw:
            self._release(k)

    def _tool_rotation_world(self, t: _Tool) -> tuple[np.ndarray, np.ndarray]:
        """(R (3, 3), quaternion (4,)) of a tool's shaft in the world. Cached per tool on its
        azimuth and the base pose: a tool turns far less often than the physics steps."""
        key = (t.azimuth, self.T_world_base.tobytes())
        if t.rotation_cache is None or t.rotation_cache[0] != key:
            R = self.T_world_base[:3, :3] @ tool_rotation(t.azimuth, self.world.limits.elevation, 0.0)
            t.rotation_cache = (key, R, matrix_to_quat(R))
        return t.rotation_cache[1], t.rotation_cache[2]

    def _tool_pose_world(self, t: _Tool) -> tuple[np.ndarray, np.ndarray]:
        R = self._tool_rotation_world(t)[0]
        p = self.T_world_base[:3, :3] @ t.pos + self.T_world_base[:3, 3] + self.bias_world
        return p, R.copy()

    def _sync_tools(self) -> None:
        d = self.scene.data
        for k, t in enumerate(self._tools):
            R, quat = self._tool_rotation_world(t)
            p = self.T_world_base[:3, :3] @ t.pos + self.T_world_base[:3, 3] + self.bias_world
            mocap = self.scene._tool_mocap[k]
            d.mocap_pos[mocap] = p
            d.mocap_quat[mocap] = quat
            st = self._state.tools[k]
            st.tip, st.rotation, st.jaw_open = p, R, t.jaw

    # ---------------------------------------------------------------------------- grasping
    def grip_point(self, tool: int) -> np.ndarray:
        """World position between the jaws where a wall must be for a grasp (3,)."""
        p, R = self._tool_pose_world(self._tools[tool])
        return p - R[:, 2] * self.world.grip_depth

    def _in_wall(self, i: int, point: np.ndarray) -> bool:
        d = self.scene.data
        body = self.scene.peg_bodies[i]
        local = d.xmat[body].reshape(3, 3).T @ (point - d.xpos[body])
        shape = self._shapes[i]
        sides, outer, inner = self.scene._ring(shape)
        h = self.config.board.peg_height
        proj = self._normals[shape] @ local[:2]
        tol = self.world.wall_tolerance
        inside_outer = np.all(proj <= outer * math.cos(math.pi / sides) + tol)
        outside_inner = np.any(proj >= inner * math.cos(math.pi / sides) - tol)
        return bool(inside_outer and outside_inner and abs(local[2]) <= h / 2 + tol)

    def _grasp(self, tool: int) -> None:
        g = self.grip_point(tool)
        for i in range(len(self._shapes)):
            if self._in_wall(i, g):
                self._weld(tool, i)
                self._tools[tool].holding.add(i)
                return

    def _weld(self, tool: int, i: int) -> None:
        m, d = self.scene.model, self.scene.data
        k, pb = self.scene.weld[(tool, i)], self.scene.peg_bodies[i]
        # the tool's mocap pose was just written: use it, not the last step's xpos
        p_t = d.mocap_pos[self.scene._tool_mocap[tool]]
        R_t = quat_to_matrix(d.mocap_quat[self.scene._tool_mocap[tool]])
        R_p, p_p = d.xmat[pb].reshape(3, 3), d.xpos[pb]
        rel_R = R_t.T @ R_p                  # peg in the tool's frame: the pose kept while welded
        rel_p = R_t.T @ (p_p - p_t)
        m.eq_data[k, 0:3] = 0.0
        m.eq_data[k, 3:6] = rel_p
        m.eq_data[k, 6:10] = matrix_to_quat(rel_R)
        m.eq_data[k, 10] = 1.0
        d.eq_active[k] = 1

    def _release(self, tool: int) -> None:
        d = self.scene.data
        for i in self._tools[tool].holding:
            d.eq_active[self.scene.weld[(tool, i)]] = 0
        self._tools[tool].holding.clear()

    # ---------------------------------------------------------------------------- sensing
    def frame_due(self) -> bool:
        """True when the camera takes its next frame (every 1 / camera_hz of world time)."""
        return self.time + 1e-9 >= self._next_frame

    def skip_frame(self) -> None:
        """The camera's due frame is not taken (its consumer is busy): move on to the next one."""
        self._next_frame += 1.0 / self.world.camera_hz

    def render(self) -> RGBDFrame:
        """The camera's RGB-D frame now: blood and turbulence animated at the world time, the
        depth-sensor model applied; T_world_cam is the renderer's (the robot must calibrate)."""
        s = self._state
        s.blood = blood_at(self._blood_params, self._blood_t0 + self.time, self.config.blood.hfield_resolution)
        self.scene.apply(s)
        layers = self.renderer.render(amodal=False)
        from synthetic.generate import add_sensor_noise

        rng = self._render_rng
        rgb = add_sensor_noise(layers.rgb, self.config.render.rgb_noise, rng)
        liquid = (layers.labels == LIQUID) | (layers.labels == CLOT)
        depth = simulate_depth(layers.depth, layers.rgb, liquid, s.turbulence, self.config.sensor, rng,
                               image_width=self.world.width)
        frame = RGBDFrame(rgb=rgb, depth=depth, camera=self.scene.camera_model(s.fovy_deg),
                          T_world_cam=s.T_world_cam.copy(), timestamp=self.time, index=self._frame_index)
        self._frame_index += 1
        self._next_frame += 1.0 / self.world.camera_hz
        self.last_labels = layers.labels
        return frame

    # ---------------------------------------------------------------------------- truth (scoring only)
    def truth(self) -> list[PegTruth]:
        """Every peg's pose, seat and holder, from the simulator: for scoring, never for acting."""
        d, b = self.scene.data, self.config.board
        pole_xy = mjcf.pole_positions(self.config)
        out = []
        for i, body in enumerate(self.scene.peg_bodies):
            T = make_transform(d.xmat[body].reshape(3, 3), d.xpos[body])
            held = self.held_by(i)
            dof = self.scene.peg_dof[i]
            speed = float(np.linalg.norm(d.qvel[dof:dof + 3]))
            out.append(PegTruth(index=i, shape=mjcf.PEG_SHAPES[self._shapes[i]], T_world_peg=T,
                                pole=self._seated_on(i, pole_xy, b) if not held else -1, held_by=held, speed=speed))
        return out

    def _seated_on(self, i: int, pole_xy: np.ndarray, b) -> int:
        """The pole whose axis passes inside the ring's inner polygon, with the ring's bottom no
        more than 3 mm above the board; -1 if none.

        A ring is a prism, the same either way up: one lying upside down (its axis down, after a
        fall or a bad grasp flipped it) is as seated as one the right way up (seed 36000 trial 0
        at 0.5 s: a flipped ring on its pole was scored "not on the pole")."""
        d = self.scene.data
        body = self.scene.peg_bodies[i]
        R, p = d.xmat[body].reshape(3, 3), d.xpos[body]
        if p[2] - b.peg_height / 2 > 0.003 or abs(R[2, 2]) < math.cos(math.radians(10)):
            return -1
        sides, _, inner = self.scene._ring(self._shapes[i])
        for k, xy in enumerate(pole_xy):
            local = R.T @ (np.array([xy[0], xy[1], p[2]]) - p)
            if np.all(self._normals[self._shapes[i]] @ local[:2] < inner * math.cos(math.pi / sides)):
                return k
        return -1

    def base_to_world(self, p_base: np.ndarray) -> np.ndarray:
        return self.T_world_base[:3, :3] @ np.asarray(p_base, float) + self.T_world_base[:3, 3]

    def world_to_base(self, p_world: np.ndarray) -> np.ndarray:
        return self.T_world_base[:3, :3].T @ (np.asarray(p_world, float) - self.T_world_base[:3, 3])

