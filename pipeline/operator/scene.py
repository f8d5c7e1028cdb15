"""What a human operator sees of a peg board: rings, poles and tool tips, in the master frame.

The operator's hands (the master device) command tool tips in the robot base frame; a
:class:`Scene` gives everything the operator looks at in that frame, so that "move the tool
to the ring" is a difference of two seen points. The ASAP operator sees the local replica
(:func:`scene_of_world` on it, at once); the teleoperator sees the remote world as it was when
a video frame was captured, after the link delay (:func:`scene_of_world` at capture, with the
perception noise a person has reading a 640x480 image).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import POLE_HEIGHT
from synthetic import mjcf


@dataclass(frozen=True)
class SeenPeg:
    index: int                 # the world's ring index (stable: the operator keeps track of rings)
    centre: np.ndarray         # (3,) m, base frame
    R: np.ndarray              # (3, 3) rotation, base frame
    shape: str                 # "hex" / "tri"
    held_by: tuple[int, ...]   # tools holding it
    pole: int                  # pole it sits on (-1: none)
    moving: bool               # visibly moving (not at rest)


@dataclass(frozen=True)
class Scene:
    """One look at the board. ``time`` is when the view was captured (world s)."""

    time: float
    pegs: tuple[SeenPeg, ...]
    pole_tips: np.ndarray      # (12, 3) m, base frame: the top centre of each pole
    tools: np.ndarray          # (2, 3) m, base frame: each tool's jaw pivot as seen
    jaws: np.ndarray           # (2,) rad, jaw opening as seen
    up: np.ndarray             # (3,) the board normal, base frame

    def peg(self, index: int) -> SeenPeg | None:
        return next((p for p in self.pegs if p.index == index), None)

    def held_by(self, tool: int) -> SeenPeg | None:
        return next((p for p in self.pegs if tool in p.held_by), None)

    def free_pole(self, pole: int, *, ignore: int | None = None) -> bool:
        return not any(p.pole == pole and p.index != ignore for p in self.pegs)


def scene_of_world(world, *, noise_m: float = 0.0, rng: np.random.Generator | None = None) -> Scene:
    """What a person sees of ``world`` (a :class:`~synthetic.peg_world.PegWorld`) now.

    Tools are seen where they really are (the robot's actuation bias included: a person
    looking at the video closes the loop on the picture, not on the robot's kinematics).
    ``noise_m`` adds isotropic Gaussian reading error to every seen position (needs ``rng``).
    """
    Rb = world.T_world_base[:3, :3].T                        # world -> base rotation

    def jitter(p: np.ndarray) -> np.ndarray:
        return p + rng.normal(0.0, noise_m, 3) if noise_m > 0 else p

    pegs = []
    for t in world.truth():
        T = t.T_world_peg
        pegs.append(SeenPeg(index=t.index, centre=jitter(world.world_to_base(T[:3, 3])), R=Rb @ T[:3, :3],
                            shape=t.shape, held_by=t.held_by, pole=t.pole, moving=t.speed > 0.01))
    poles_w = np.column_stack([mjcf.pole_positions(world.config), np.full(mjcf.N_POLES, POLE_HEIGHT)])
    pole_tips = np.array([jitter(world.world_to_base(p)) for p in poles_w])
    tools, jaws = [], []
    for k in range(2):
        p_w, _ = world._tool_pose_world(world._tools[k])
        tools.append(jitter(world.world_to_base(p_w)))
        jaws.append(world._tools[k].jaw)
    return Scene(time=world.time, pegs=tuple(pegs), pole_tips=pole_tips, tools=np.array(tools),
                 jaws=np.array(jaws), up=Rb @ np.array([0.0, 0.0, 1.0]))
