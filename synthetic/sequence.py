"""Sequences: a tool picks a peg off its pole and drops it on a free pole while the blood churns.

The task role (dm_control's split): all randomness is drawn in the constructor from the
sequence's RNG; :meth:`PickAndPlace.state` is then a pure function of the frame number, so
frame k of a sequence can be recomputed alone.
"""

from __future__ import annotations

import copy

import numpy as np

from synthetic import mjcf
from synthetic.blood import blood_at
from synthetic.config import GeneratorConfig
from synthetic.randomization import grasp_offset, sample_frame_state
from synthetic.state import SceneState

# Phase boundaries as fractions of the sequence, and the phases between them
_KEYS = np.array([0.0, 0.18, 0.28, 0.34, 0.48, 0.72, 0.84, 0.90, 1.0])
PHASES = ("approach", "descend", "close jaws", "lift", "transfer", "lower", "open jaws", "retreat")


def phase_index(k: int, n_frames: int) -> int:
    """The phase (index into :data:`PHASES`) that frame ``k`` (0-based) of ``n_frames`` lies in."""
    u = k / max(n_frames - 1, 1)
    return int(np.clip(np.searchsorted(_KEYS, u, side="right") - 1, 0, len(_KEYS) - 2))


def _smooth(u: float) -> float:
    return u * u * (3.0 - 2.0 * u)


class PickAndPlace:
    """A pick-and-place sequence of ``n_frames`` frames at ``fps``."""

    def __init__(self, rng: np.random.Generator, cfg: GeneratorConfig, turbulence: float,
                 n_frames: int, fps: float, pole_xy: np.ndarray) -> None:
        base, blood = sample_frame_state(rng, cfg, turbulence, pole_xy)
        b = cfg.board
        # every peg starts seated on a pole; the tool begins free
        for peg in base.pegs:
            if peg.pole < 0:
                free = sorted(set(range(mjcf.N_POLES)) - {p.pole for p in base.pegs if p.pole >= 0})
                peg.pole = int(rng.choice(free))
                peg.position = np.array([*pole_xy[peg.pole], b.peg_height / 2])
        self.source = int(rng.integers(len(base.pegs)))
        free = sorted(set(range(mjcf.N_POLES)) - {p.pole for p in base.pegs})
        self.target_pole = int(rng.choice(free))
        tool = base.tools[0]
        tool.present = True
        tool.tip = np.array([*rng.uniform(-0.6, 0.6, 2) * np.array(b.size) / 2, 0.07])
        self.offset = grasp_offset(cfg, tool)
        peg0 = base.pegs[self.source].position.copy()
        goal = np.array([*pole_xy[self.target_pole], b.peg_height / 2])
        clear = b.pole_height + 0.012 - b.peg_height / 2  # peg bottom clears the pole tops
        grasp = peg0 - self.offset
        drop = goal - self.offset
        self.waypoints = np.array([
            tool.tip, grasp + [0, 0, 0.03], grasp, grasp, grasp + [0, 0, clear],
            drop + [0, 0, clear], drop, drop, drop + [0, 0, 0.04]])
        self.jaw_open = np.radians(30.0)
        self.jaw_closed = np.radians(3.0)
        self.idle_phase = rng.uniform(0, 2 * np.pi, 3)
        self.base, self.blood = base, blood
        self.cfg, self.n_frames, self.fps = cfg, int(n_frames), float(fps)
        self.t0 = float(rng.uniform(0.0, 100.0))

    def state(self, k: int) -> SceneState:
        """The scene at frame ``k`` (0-based)."""
        u = k / max(self.n_frames - 1, 1)
        seg = phase_index(k, self.n_frames)
        a = _smooth((u - _KEYS[seg]) / (_KEYS[seg + 1] - _KEYS[seg]))
        tip = (1 - a) * self.waypoints[seg] + a * self.waypoints[seg + 1]
        s = copy.deepcopy(self.base)
        t = k / self.fps
        tool = s.tools[0]
        tool.tip = tip
        if seg <= 1:
            tool.jaw_open = self.jaw_open
        elif seg == 2:
            tool.jaw_open = (1 - a) * self.jaw_open + a * self.jaw_closed
        elif seg <= 5:
            tool.jaw_open = self.jaw_closed
        elif seg == 6:
            tool.jaw_open = (1 - a) * self.jaw_closed + a * self.jaw_open
        else:
            tool.jaw_open = self.jaw_open
        peg = s.pegs[self.source]
        if 3 <= seg <= 5:  # carried
            peg.position = tip + self.offset
            peg.pole = -1
        elif seg >= 6:
            peg.position = self.waypoints[6] + self.offset
            peg.pole = self.target_pole
        if s.tools[1].present:  # the assistant tool hovers and sways a little
            p = self.idle_phase
            s.tools[1].tip = s.tools[1].tip + 0.004 * np.array([np.sin(0.7 * t + p[0]), np.sin(0.9 * t + p[1]),
                                                                 0.5 * np.sin(1.1 * t + p[2])])
        s.time = self.t0 + t
        s.blood = blood_at(self.blood, s.time, self.cfg.blood.hfield_resolution)
        return s
