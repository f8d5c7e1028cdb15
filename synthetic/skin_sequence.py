"""Sequences of the burned-skin scene: debridement of one burn, simulated.

The grasper comes down on the burn, closes on it (the nearest vertices are tied to its jaws),
and lifts it, stretching the skin around it (the flex's elasticity, not a drawn shape); the
blade then runs along the burn's outline just outside it, and each joint between burn and skin
is released as the blade passes it; last, the grasper carries the freed burn aside.

What is physical: the sheet's deformation under the grasp, gravity, contact with the bed, the
burn coming free joint by joint. What is not: the tools are kinematic (scripted, no contact
with the tissue), the blade does not press the skin, and a cut happens where the blade passes
a joint, not where force would tear the tissue.

Unlike the peg sequences, frame k depends on the simulation before it, so a sequence is
rendered in order by one worker (it is one shard); the same seed still gives the same bytes.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator

import numpy as np

from synthetic.skin_config import SkinConfig
from synthetic.skin_mesh import SheetMesh
from synthetic.skin_randomization import sample_look, sample_tool_pose
from synthetic.skin_scene import SkinScene
from synthetic.state import SkinState

# Phase boundaries as fractions of the sequence: approach, descend, close jaws, lift, cut
# along the outline, carry the burn away.
_KEYS = np.array([0.0, 0.12, 0.2, 0.25, 0.35, 0.82, 1.0])
SETTLE_S = 0.3          # physics before frame 0: the sheet comes to rest on the bed


def _smooth(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


class Debridement:
    """A debridement sequence of ``n_frames`` frames at ``fps`` on ``mesh`` (drawn from ``rng``)."""

    def __init__(self, rng: np.random.Generator, cfg: SkinConfig, mesh: SheetMesh, blood: float,
                 n_frames: int, fps: float) -> None:
        self.cfg, self.mesh, self.n_frames, self.fps = cfg, mesh, int(n_frames), float(fps)
        look = sample_look(rng, cfg, mesh, blood)
        self.target = int(rng.integers(len(mesh.burns)))
        burn = mesh.burns[self.target]
        z0 = cfg.sheet.thickness / 2
        ang = rng.uniform(0, 2 * np.pi)
        r = burn.radius_at(np.array([ang]))[0]
        self.grip_xy = burn.centre + rng.uniform(0.0, 0.4) * r * np.array([np.cos(ang), np.sin(ang)])
        self.lift = float(rng.uniform(0.010, 0.020))
        half = np.asarray(mesh.size) / 2
        start = np.array([*rng.uniform(-0.7, 0.7, 2) * half, rng.uniform(0.03, 0.06)])
        # carry the burn off the sheet, beyond its nearest long edge
        side = np.sign(burn.centre[1]) or 1.0
        self.drop = np.array([burn.centre[0], side * (half[1] + 0.02), 0.03])
        grasper = sample_tool_pose(rng, cfg, start, np.radians(30.0))
        blade_start = np.array([*rng.uniform(-0.7, 0.7, 2) * half, rng.uniform(0.03, 0.06)])
        blade = sample_tool_pose(rng, cfg, blade_start, 0.0)
        self.base = SkinState(**look, tools=[grasper, blade], removed=(False,) * len(mesh.burns),
                              vertices=None, blood=float(blood))
        self.grasper_start, self.blade_start = start, blade_start
        self.z0 = z0
        self.blade_lead = float(rng.uniform(0.001, 0.002))   # outside the outline (m)

    # ------------------------------------------------------------------ schedule
    def _phase(self, u: float) -> tuple[int, float]:
        seg = int(np.clip(np.searchsorted(_KEYS, u, side="right") - 1, 0, len(_KEYS) - 2))
        return seg, (u - _KEYS[seg]) / (_KEYS[seg + 1] - _KEYS[seg])

    def _grasper_tip(self, seg: int, a: float) -> np.ndarray:
        grip = np.array([*self.grip_xy, self.z0 + 0.0005])
        above = grip + [0.0, 0.0, 0.02]
        lifted = grip + [0.0, 0.0, self.lift]
        path = [(self.grasper_start, above), (above, grip), (grip, grip), (grip, lifted), (lifted, lifted),
                (lifted, self.drop)]
        p0, p1 = path[seg]
        return p0 + _smooth(a) * (p1 - p0)

    def _blade_target(self, scene: SkinScene, progress: float) -> tuple[np.ndarray, int]:
        """Where the blade's edge is on the outline at ``progress`` in [0, 1] of the cut, and how
        many joints it has passed. Follows the skin's side of the outline as it is now."""
        skin = scene.piece_vertices(0)
        joints = self.mesh.joints[self.target]
        ring = skin[joints[:, 1]]
        centre = ring.mean(axis=0)
        out = ring - centre
        out[:, 2] = 0.0
        out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)
        ring = ring + self.blade_lead * out
        n = len(ring)
        x = progress * n                    # one lap, back to the first joint
        i = int(min(math.floor(x), n))
        f = x - i
        p = ring[i % n] * (1 - f) + ring[(i + 1) % n] * f
        return p, i

    # ------------------------------------------------------------------ run
    def frames(self, scene: SkinScene) -> Iterator[SkinState]:
        """Simulate on ``scene`` (compiled for this sequence's mesh) and yield each frame's state
        after the physics has reached its time; ``scene`` holds the matching physics state."""
        m = scene.model
        frame_dt = 1.0 / self.fps
        steps = max(1, math.ceil(frame_dt / self.cfg.sheet.timestep))
        m.opt.timestep = frame_dt / steps
        state = copy.copy(self.base)
        scene.apply(state)
        g0, b0 = self.base.tools
        scene.place_tool(0, self.grasper_start, g0.rotation)
        scene.place_tool(1, self.blade_start, b0.rotation)
        scene.step(max(1, round(SETTLE_S / m.opt.timestep)))
        grasped = False
        cut = 0
        blade_prev = self.blade_start.copy()
        total = max(self.n_frames - 1, 1) * steps
        for k in range(self.n_frames):
            for s in range(steps if k else 0):
                u = ((k - 1) * steps + s + 1) / total
                seg, a = self._phase(u)
                tip = self._grasper_tip(seg, a)
                scene.place_tool(0, tip, g0.rotation)
                if seg >= 2 and not grasped:
                    scene.grasp(1 + self.target, tip)
                    grasped = True
                if seg == 4:
                    target, passed = self._blade_target(scene, a)
                    while cut < min(passed, len(self.mesh.joints[self.target])):
                        scene.cut(self.target, cut)
                        cut += 1
                    blade = target
                elif seg < 4:
                    start_cut, _ = self._blade_target(scene, 0.0)
                    hover = start_cut + [0.0, 0.0, 0.015]
                    w = _smooth(u / _KEYS[4])
                    blade = self.blade_start + w * (hover - self.blade_start)
                    if seg == 3:
                        blade = hover + _smooth(a) * (start_cut - hover)
                else:
                    while cut < len(self.mesh.joints[self.target]):   # the lap closes the cut
                        scene.cut(self.target, cut)
                        cut += 1
                    blade = blade_prev + [0.0, 0.0, 0.0004]
                blade_prev = blade
                scene.place_tool(1, blade, b0.rotation)
                scene.step()
            seg, a = self._phase(k / max(self.n_frames - 1, 1))
            jaw = np.radians(30.0) if seg < 2 else (np.radians(30.0 - 27.0 * _smooth(a)) if seg == 2 else np.radians(3.0))
            g = copy.copy(g0)
            g.tip = scene.tool_tip(0)
            g.jaw_open = float(jaw)
            b = copy.copy(b0)
            b.tip = scene.tool_tip(1)
            state = copy.copy(self.base)
            state.tools = [g, b]
            state.time = k / self.fps
            scene.apply(state)
            yield state
