"""Tool and ring geometry shared by the robot's executor and the operator's replica.

Both sides grasp a ring the same way: at the vertex that faces the tool, the jaws closing
radially across the wall, the shaft a quarter turn from the vertex direction. The tool model
is the world's (``synthetic/peg_world.py``): the shaft rises at a fixed elevation above the
board plane, the jaw pivot sits ``grip_depth`` up the shaft from the grip point.

Units: metres and radians; all points in one frame (the caller's), ``up`` the board normal in it.
"""

from __future__ import annotations

import math

import numpy as np

# (sides, outer radius, inner radius) of the board's rings (m), as the generator builds them
RING_GEOMETRY = {"hex": (6, 0.011, 0.005), "tri": (3, 0.01375, 0.008)}
PEG_HEIGHT = 0.012
POLE_HEIGHT = 0.035
POLE_RADIUS = 0.0025


def nearest_off_pole(shape: str) -> float:
    """The least distance (m) from a pole's axis of the centre of a ring lying flat on the board
    *beside* the pole (not on it): its outer apothem, where the pole touches a side's middle,
    plus the pole's radius: 9.4 mm for a triangle, 12.0 for a hexagon. A flat ring at rest whose
    centre lies nearer can only be on the pole."""
    sides, outer, _ = RING_GEOMETRY[shape]
    return outer * math.cos(math.pi / sides) + POLE_RADIUS


def shaft_direction(azimuth: float, elevation: float) -> np.ndarray:
    """Unit vector (3,) up the tool's shaft at ``azimuth`` (about the frame's z) and ``elevation``."""
    return np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                     math.sin(elevation)])


def robust_grip_radius(shape: str) -> float:
    """Distance (m) from a ring's centre, along a vertex's axis, of the grip point with the most
    room for error in the ring's plane: the least of its margins, inward to the hole's vertex
    (``d - inner``) and outward to the outer sides (along the axis ``outer - d``, sideways
    ``(outer - d) cot(pi / sides)``), is largest there. A hexagon's is its mid-wall, 8 mm (3 mm
    each way; 2.6 mm of room in every direction of the plane); a triangle's 10.1 mm (2.1 mm each
    way; 1.9 in every direction), where its mid-wall, 10.9 mm, leaves 1.7 mm sideways (1.4 in
    every direction): the vertex narrows at 30 deg each side."""
    sides, outer, inner = RING_GEOMETRY[shape]
    c = min(1.0, 1.0 / math.tan(math.pi / sides))
    return (inner + c * outer) / (1.0 + c)


def ring_grip(centre: np.ndarray, R_peg: np.ndarray, shape: str, toward: np.ndarray, *, elevation: float,
              grip_depth: float, grip_below_top: float = 0.002, peg_height: float = PEG_HEIGHT,
              radius: float | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """(pivot (3,), azimuth, grip point (3,)) to grasp a ring at the vertex nearest ``toward``.

    Args:
        centre: ring centre (3,); R_peg: its rotation (3, 3), z along the ring's axis.
        shape: ``"hex"`` or ``"tri"`` (:data:`RING_GEOMETRY`).
        toward: a direction (3,) from the ring towards the tool (only x-y counts).
        radius: the grip point's distance (m) from the centre along the vertex's axis; None: the
            wall's middle, ``(outer + inner) / 2`` (see :func:`robust_grip_radius`).
    """
    sides, outer, inner = RING_GEOMETRY[shape]
    r = (outer + inner) / 2 if radius is None else radius
    best = None
    for k in range(sides):
        a = math.pi / 2 + 2 * math.pi * k / sides
        v = R_peg @ np.array([math.cos(a), math.sin(a), 0.0])
        score = float(np.dot(v[:2], np.asarray(toward)[:2]))
        if best is None or score > best[0]:
            best = (score, v)
    v = best[1]
    grip = np.asarray(centre) + v * r + R_peg[:, 2] * (peg_height / 2 - grip_below_top)
    # tool x = z x shaft = (-sin az, cos az, 0): equal to v when az = angle(v) - pi/2
    az = math.atan2(v[1], v[0]) - math.pi / 2
    pivot = grip + shaft_direction(az, elevation) * grip_depth
    return pivot, az, grip
