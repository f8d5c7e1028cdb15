"""The physical peg world: rings rest on poles, a grasp holds only with the jaws around the wall,
a ring released within the clearance seats and one 5 mm off does not, tools obey their limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from synthetic import mjcf
from synthetic.peg_world import PegWorld, WorldConfig
from synthetic.randomization import tool_rotation


@pytest.fixture(scope="module")
def world():
    w = PegWorld(world=WorldConfig(width=160, height=120))
    yield w
    w.close()


def _R(w: PegWorld, tool: int) -> np.ndarray:
    t = w._tools[tool]
    return w.T_world_base[:3, :3] @ tool_rotation(t.azimuth, w.world.limits.elevation, 0.0)


def _goto(w: PegWorld, tool: int, pivot_world: np.ndarray, timeout_s: float = 10.0) -> None:
    w.command(tool, tip=w.world_to_base(pivot_world - w.bias_world))   # tests know the bias; a robot does not
    t_end = w.time + timeout_s
    while w.time < t_end and not w.tool_reading(tool)[3]:
        w.step(0.05)


def _vertex_dir(w: PegWorld, i: int) -> np.ndarray:
    """World direction of the ring's first vertex (where the tri wall is widest radially)."""
    return w.truth()[i].T_world_peg[:3, :3] @ np.array([0.0, 1.0, 0.0])


def _grip_radius(w: PegWorld, i: int) -> float:
    _, outer, inner = w.scene._ring(w._shapes[i])
    return (outer + inner) / 2      # along a vertex direction: mid-wall for both shapes


def _pick(w: PegWorld, i: int, radius: float) -> np.ndarray:
    """Grasp peg ``i`` with tool 0 at ``radius`` from its axis along a vertex; returns pivot - peg centre."""
    c = w.truth()[i].T_world_peg[:3, 3]
    grip = c + _vertex_dir(w, i) * radius + np.array([0.0, 0.0, 0.002])
    pivot = grip + _R(w, 0)[:, 2] * w.world.grip_depth
    _goto(w, 0, pivot + np.array([0.0, 0.0, 0.03]))
    _goto(w, 0, pivot)
    w.command(0, jaw=math.radians(2))
    w.step(0.3)
    _goto(w, 0, pivot + np.array([0.0, 0.0, 0.05]))
    return pivot - c


def _drop(w: PegWorld, offset: np.ndarray, xy: np.ndarray, miss: np.ndarray = np.zeros(2)) -> None:
    """Carry the held ring over ``xy`` (+ ``miss``), release it 2 mm above the pole's tip."""
    b = w.config.board
    z = b.peg_height / 2
    for dz in (b.pole_height + 0.015, b.pole_height + 0.002):
        _goto(w, 0, np.array([xy[0] + miss[0], xy[1] + miss[1], z + dz]) + offset)
    w.command(0, jaw=math.radians(25))
    w.step(0.3)
    _goto(w, 0, w.grip_point(0) + np.array([0.0, 0.0, 0.04]))
    w.step(1.0)


def test_reset_seats_six_pegs_at_rest_on_the_source_poles(world):
    world.reset(3, turbulence=0.0)
    world.step(1.0)
    truth = world.truth()
    assert [p.pole for p in truth] == world.pegs_initial
    assert set(world.pegs_initial) <= set(range(6)) and len(set(world.pegs_initial)) == 6
    assert all(p.speed < 1e-3 and not p.held_by for p in truth)


def test_grasp_around_the_wall_holds_and_release_over_the_pole_seats(world):
    world.reset(3, turbulence=0.0)
    offset = _pick(world, 0, _grip_radius(world, 0))
    held = world.truth()[0]
    assert held.held_by == (0,) and held.pole == -1
    assert held.T_world_peg[2, 3] == pytest.approx(world.config.board.peg_height / 2 + 0.05, abs=0.001)
    target = mjcf.pole_positions(world.config)[8]
    _drop(world, offset, target, miss=np.array([0.0005, -0.0005]))      # within the ~1.5 mm clearance
    assert world.truth()[0].pole == 8 and not world.truth()[0].held_by


def test_ring_released_5mm_off_the_pole_does_not_seat(world):
    world.reset(3, turbulence=0.0)
    offset = _pick(world, 1, _grip_radius(world, 1))
    # off along a side's normal, where the clearance is smallest (~1.5 mm for a triangle;
    # towards a vertex the triangular hole reaches 8 mm from the axis)
    sides = world.scene._ring(world._shapes[1])[0]
    phi = math.pi / 2 + math.pi / sides
    normal = (world.truth()[1].T_world_peg[:3, :3] @ np.array([math.cos(phi), math.sin(phi), 0.0]))[:2]
    _drop(world, offset, mjcf.pole_positions(world.config)[9], miss=0.005 * normal / np.linalg.norm(normal))
    assert world.truth()[1].pole == -1


def test_a_ring_lying_upside_down_on_its_pole_is_seated(world):
    # a prism ring is the same either way up; a fall or a bad grasp can flip one
    world.reset(3, turbulence=0.0)
    world.step(0.5)
    poses = [t.T_world_peg.copy() for t in world.truth()]
    flip = np.diag([1.0, -1.0, -1.0])                       # half a turn about the ring's x axis
    poses[0][:3, :3] = poses[0][:3, :3] @ flip
    world.place_pegs(tuple(world.shapes), poses)
    world.step(0.5)
    ring = world.truth()[0]
    assert ring.T_world_peg[2, 2] < -0.99                   # it stayed upside down
    assert ring.pole == world.pegs_initial[0]


@pytest.mark.parametrize("where", ["hole", "outside"])
def test_closing_the_jaws_off_the_wall_grasps_nothing(world, where):
    world.reset(3, turbulence=0.0)
    _, outer, _ = world.scene._ring(world._shapes[2])
    radius = 0.0 if where == "hole" else outer + 0.004
    _pick(world, 2, radius)
    truth = world.truth()[2]
    assert truth.held_by == () and truth.pole == world.pegs_initial[2]


def test_tools_obey_speed_and_acceleration_limits_and_carry_a_hidden_bias(world):
    world.reset(4, turbulence=0.0)
    start = world.tool_reading(0)[0]
    world.command(0, tip=start + np.array([0.1, 0.0, 0.0]))
    positions = []
    for _ in range(300):
        world.step(0.01)
        positions.append(world.tool_reading(0)[0])
        if world.tool_reading(0)[3]:
            break
    v = np.linalg.norm(np.diff(np.array(positions), axis=0), axis=1) / 0.01
    assert world.tool_reading(0)[3] and v.max() <= 0.1 + 1e-6 and world.time >= 1.0
    assert 0.001 - 1e-9 <= np.linalg.norm(world.bias_world) <= 0.002 + 1e-9
    true_tip = world.scene.data.mocap_pos[world.scene._tool_mocap[0]]
    assert np.linalg.norm(true_tip - world.base_to_world(world.tool_reading(0)[0])) == pytest.approx(
        np.linalg.norm(world.bias_world))


def test_same_seed_same_world_and_frames_come_at_the_camera_rate(world):
    world.reset(5, turbulence=0.5)
    a = ([p.T_world_peg.copy() for p in world.truth()], world.bias_world.copy())
    f0 = world.render()
    world.reset(5, turbulence=0.5)
    b = ([p.T_world_peg.copy() for p in world.truth()], world.bias_world.copy())
    assert all(np.array_equal(x, y) for x, y in zip(a[0], b[0])) and np.array_equal(a[1], b[1])
    assert f0.rgb.shape == (120, 160, 3) and f0.depth.dtype == np.float32 and (f0.depth > 0).mean() > 0.5
    assert not world.frame_due() or world.time == 0.0
    world.render()
    world.step(0.1)
    assert not world.frame_due()
    world.step(0.1)
    assert world.frame_due()                           # 5 Hz: every 0.2 s of world time


def test_bad_commands_are_refused(world):
    world.reset(3, turbulence=0.0)
    with pytest.raises(ValueError, match="tool must be 0 or 1"):
        world.command(2, jaw=0.1)
    with pytest.raises(ValueError, match="finite"):
        world.command(0, tip=np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match="jaw"):
        world.command(0, jaw=2.0)
    with pytest.raises(ValueError, match="turbulence"):
        world.reset(3, turbulence=2.0)


def test_a_world_never_rendered_holds_no_gl_context_and_a_closed_one_renders_again(world):
    # the operator's replica is a world of its own, one per trial: were it to hold a GL context
    # left to the garbage collector, that context would be freed in the robot camera's and take
    # its buffers (a sweep worker's next trial then rendered a wrong first frame)
    replica = PegWorld(world=WorldConfig(width=160, height=120))
    replica.reset(3, turbulence=0.0)
    replica.step(0.1)
    assert replica._renderer is None
    world.reset(5, turbulence=0.5)
    before = world.render().rgb
    replica.render()                                   # made on demand ...
    replica.close()                                    # ... and freed in its own context
    assert replica._renderer is None
    world.reset(5, turbulence=0.5)
    assert np.array_equal(world.render().rgb, before)
    assert replica.render().rgb.shape == (120, 160, 3)  # closed, it renders again on demand
    replica.close()
