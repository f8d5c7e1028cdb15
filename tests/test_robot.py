"""The robot side: board plane and hand-eye registration, the executor's refusals, and one seeded
peg transfer end to end (world, calibration, vision, executor) scored on the world's truth."""

from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest

from calibration.registration import RegistrationError, register_points
from calibration.transforms import make_transform, rotation_about_z
from pipeline.link import messages as m
from pipeline.robot.executor import Executor
from pipeline.robot.vision_service import VisionError, VisionService, board_plane_from_tops, fit_board_plane
from vision.pose import ObjectPose


def _tops_in_camera(heights: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(T_cam_board, camera-frame points at ``heights`` above a tilted board)."""
    rng = np.random.default_rng(seed)
    n = np.array([0.1, -0.6, -0.79])
    n /= np.linalg.norm(n)                   # the board's up normal faces the camera (-z_cam)
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    x /= np.linalg.norm(x)
    T_cam_board = make_transform(np.stack([x, np.cross(n, x), n], axis=1), np.array([0.01, -0.02, 0.4]))
    k = len(heights)
    board_pts = np.column_stack([rng.uniform(-0.1, 0.1, k), rng.uniform(-0.07, 0.07, k), heights])
    return T_cam_board, board_pts @ T_cam_board[:3, :3].T + T_cam_board[:3, 3] + rng.normal(0, 0.0003, (k, 3))


def _plane_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(normal error in degrees, origin height error in metres)."""
    return (math.degrees(math.acos(np.clip(T[:3, 2] @ T_true[:3, 2], -1, 1))),
            abs((T[:3, 3] - T_true[:3, 3]) @ T_true[:3, 2]))


def test_board_plane_from_object_tops_at_known_heights():
    heights = np.array([0.012] * 6 + [0.035] * 12)
    T_cam_board, cam_pts = _tops_in_camera(heights)
    deg, dz = _plane_error(fit_board_plane(cam_pts, heights), T_cam_board)
    assert deg < 0.5 and dz < 0.0005


def test_board_plane_ignores_rings_under_the_blood():
    # four of six rings read the liquid's surface 18 mm above their tops; the poles read 1.5 mm low
    heights = np.array([0.012 + 0.018] * 4 + [0.012] * 2 + [0.035 - 0.0015] * 12)
    T_cam_board, cam_pts = _tops_in_camera(heights, seed=1)
    is_peg = np.arange(18) < 6
    with pytest.raises(AssertionError):      # the plain fit trusts the majority of the rings
        deg, dz = _plane_error(fit_board_plane(cam_pts, np.where(is_peg, 0.012, 0.035), reference=is_peg), T_cam_board)
        assert dz < 0.002
    deg, dz = _plane_error(board_plane_from_tops(cam_pts, is_peg), T_cam_board)
    assert deg < 0.5 and dz < 0.001
    with pytest.raises(VisionError, match="under the blood"):
        wet = np.r_[0:4, 6:18]                 # only the submerged rings, and the poles
        board_plane_from_tops(cam_pts[wet], is_peg[wet])


def test_the_board_fit_reads_a_rings_top_clear_of_its_poles_edge():
    # world 39519: the pole masks left out their edge pixels, so the nearest readings of each
    # ring's mask were the pole standing through it; grown 2 px, the masks leave the ring's top
    from calibration.camera import PinholeCamera
    from calibration.frame import RGBDFrame
    from vision.detections import Detections

    camera = PinholeCamera(fx=600.0, fy=600.0, cx=100.0, cy=100.0, width=200, height=200)
    v, u = np.mgrid[0:200, 0:200]
    depth = np.full((200, 200), 0.400, np.float32)              # the board, seen straight down
    ring_masks, pole_masks = [], []
    for cx, cy, ring in ((55, 55, True), (145, 55, True), (55, 145, True), (145, 145, True), (100, 100, False),
                         (100, 20, False), (20, 100, False)):
        r = np.hypot(u - cx, v - cy)
        if ring:
            depth[(r > 7.7) & (r < 16.9)] = 0.400 - 0.012          # the ring's top; its hole shows the board
            ring_masks.append(r < 16.9)
        depth[r < 4.1] = 0.400 - 0.035                           # the pole's top, 4.1 px across at its depth
        pole_masks.append(r < 2.6)                              # its mask misses the edge
    depth += np.random.default_rng(0).normal(0.0, 0.0003, depth.shape).astype(np.float32)   # the sensor's noise
    masks = ring_masks + pole_masks
    classes = np.array([0] * len(ring_masks) + [1] * len(pole_masks))
    dets = Detections(boxes=np.zeros((len(masks), 4), np.float32), scores=np.ones(len(masks), np.float32), classes=classes)
    vision = VisionService(detector=None, segmenter=None)
    vision._detect = lambda rgb, conf=None: (dets, None)
    vision._masks = lambda rgb, d, feats=None: masks
    frame = RGBDFrame(rgb=np.zeros((200, 200, 3), np.uint8), depth=depth, camera=camera, T_world_cam=np.eye(4))
    T = vision.fit_board(frame)
    assert T[:3, 2] @ [0, 0, -1] > math.cos(math.radians(0.5)) and abs(T[2, 3] - 0.400) < 0.001
    vision.config = dataclasses.replace(vision.config, board_pole_dilate_px=0)
    with pytest.raises(VisionError, match="ring tops"):         # every ring read 23 mm high: none is a reference
        vision.fit_board(frame)


def test_the_board_fit_pools_the_tops_of_several_frames():
    # The rings, the plane's reference, stand on one side at the task's start, and the pole
    # tops read low by a shared bias: a plane through both took that step for a tilt (1.1 deg
    # for 3 mm here, with no noise at all). And each pole top's reading changes from frame to
    # frame (world 40017: one frame's fit tilted 6.5 deg): five frames' tops pooled.
    from calibration.camera import PinholeCamera
    from calibration.frame import RGBDFrame
    from vision.detections import Detections

    camera = PinholeCamera(fx=600.0, fy=600.0, cx=100.0, cy=100.0, width=200, height=200)
    v, u = np.mgrid[0:200, 0:200]
    rings = [(30, 40), (30, 100), (30, 160), (60, 70), (60, 130)]            # the source group, one side
    poles = [(cx, cy) for cx in (30, 60, 140, 170) for cy in (40, 100, 160)]
    rng = np.random.default_rng(5)
    shown = {}

    def frame(noise_m: float):
        depth = np.full((200, 200), 0.400, np.float32)
        masks = []
        for cx, cy in rings:
            r = np.hypot(u - cx, v - cy)
            depth[(r > 6) & (r < 12)] = 0.400 - 0.012
            masks.append((r > 6) & (r < 12))
        for cx, cy in poles:
            r = np.hypot(u - cx, v - cy)
            depth[r < 3] = 0.400 - 0.035 + 0.003 + rng.normal(0.0, noise_m)     # a thin top reads ~3 mm low
            masks.append(r < 3)
        f = RGBDFrame(rgb=np.zeros((200, 200, 3), np.uint8), depth=depth, camera=camera, T_world_cam=np.eye(4))
        classes = np.array([0] * len(rings) + [1] * len(poles))
        shown[id(f.rgb)] = (Detections(boxes=np.zeros((len(masks), 4), np.float32),
                                       scores=np.ones(len(masks), np.float32), classes=classes), masks)
        return f

    vision = VisionService(detector=None, segmenter=None)
    vision._detect = lambda rgb, conf=None: (shown[id(rgb)][0], None)
    vision._masks = lambda rgb, d, feats=None: shown[id(rgb)][1]
    vision.config = dataclasses.replace(vision.config, board_pole_dilate_px=0)

    def tilt_deg(T):
        return math.degrees(math.acos(min(1.0, float(T[:3, 2] @ [0, 0, -1]))))

    exact = vision.fit_board(frame(0.0))
    assert tilt_deg(exact) < 0.01 and abs(exact[2, 3] - 0.400) < 1e-4
    one, pooled = [], []
    for _ in range(8):                                          # eight trials' starts, five frames each
        views = [frame(0.0015) for _ in range(5)]
        one += [tilt_deg(vision.fit_board(f)) for f in views]
        pooled.append(tilt_deg(vision.fit_board(views)))
    assert np.mean(pooled) < 0.7 * np.mean(one), (np.mean(one), np.mean(pooled))


def test_registration_recovers_the_transform_and_trims_outliers():
    rng = np.random.default_rng(1)
    T = make_transform(rotation_about_z(1.1), np.array([0.2, -0.1, 0.3]))
    b = rng.uniform(-0.05, 0.05, (18, 3))
    a = b @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0003, (18, 3))
    a[[3, 7]] += np.array([0.0, 0.0, 0.012])       # two mis-detected tips
    reg = register_points(a, b)
    assert not reg.used[3] and not reg.used[7] and reg.used.sum() >= 14
    assert np.abs(reg.T - T).max() < 0.002 and reg.rms_m < 0.001
    with pytest.raises(RegistrationError, match="one line"):
        register_points(np.outer(np.arange(5), [1, 0, 0]) * 0.01, np.outer(np.arange(5), [1, 0, 0]) * 0.01)
    with pytest.raises(RegistrationError, match="at least 4"):
        register_points(a[:3], b[:3])


def test_registration_finds_the_candidates_that_agree_when_most_are_wrong():
    # seed 38723: at most stations the most confident "tool" was something else, 50-190 mm off;
    # the right sightings were second, or alone at a few stations
    from calibration.registration import register_candidates

    rng = np.random.default_rng(2)
    T = make_transform(rotation_about_z(-0.7), np.array([0.1, 0.2, 0.35]))      # base <- camera
    cam = rng.uniform(-0.05, 0.05, (18, 3)) + [0.0, 0.0, 0.4]
    base = cam @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0003, (18, 3))
    candidates = []
    for i in range(18):
        wrong = [cam[i] + rng.uniform(-0.2, 0.2, 3) for _ in range(int(rng.integers(1, 3)))]
        candidates.append(wrong + [cam[i]] if i % 3 == 0 else wrong if i % 3 == 1 else [cam[i]] + wrong)
    candidates[4] = []
    reg, choice = register_candidates(base, candidates)
    # where it puts the workspace (a 0.4 m lever arm: compare mapped points, not matrix entries)
    mapped, truth = cam @ reg.T[:3, :3].T + reg.T[:3, 3], cam @ T[:3, :3].T + T[:3, 3]
    assert np.linalg.norm(mapped - truth, axis=1).max() < 0.001 and reg.rms_m < 0.001
    for i, j in enumerate(choice):
        if j >= 0:
            assert np.allclose(candidates[i][j], cam[i])          # only the right ones are used
    assert sum(j >= 0 for j in choice) >= 10 and choice[4] == -1
    assert register_candidates(base, candidates)[1] == choice   # deterministic
    with pytest.raises(RegistrationError, match="at least 4 stations"):
        register_candidates(base[:3], [[c] for c in cam[:3]])


def test_registration_of_candidates_is_a_function_of_its_arguments(monkeypatch):
    # open3d's correspondence RANSAC, seeded, gave different hand-eyes for the same sightings
    # from one call to the next (seed 40442: 3.9 or 1.4 mm apart at the camera), so a sweep's
    # trial depended on the trials its worker ran before; stations here have a second sighting
    # 1-2.5 mm off the right one (both inliers: which is nearest depends on the transform)
    import calibration.registration as registration

    rng = np.random.default_rng(11)
    T = make_transform(rotation_about_z(0.9), np.array([0.2, 0.0, 0.45]))
    cam = rng.uniform(-0.05, 0.05, (18, 3)) + [0.0, 0.0, 0.4]
    base = cam @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.0007, (18, 3))
    candidates = [[cam[i] + rng.normal(0, 0.0012, 3), cam[i] + rng.uniform(-0.15, 0.15, 3)]
                  + ([cam[i] + rng.uniform(0.001, 0.0025) * _unit(rng)] if i % 2 else []) for i in range(18)]
    first, choice = registration.register_candidates(base, candidates)
    for _ in range(8):
        again, again_choice = registration.register_candidates(base, candidates)
        assert np.array_equal(again.T, first.T) and again_choice == choice
    mapped, truth = cam @ first.T[:3, :3].T + first.T[:3, 3], cam @ T[:3, :3].T + T[:3, 3]
    assert np.linalg.norm(mapped - truth, axis=1).max() < 0.002
    assert all(j != 1 for j in choice)                        # never the far-off sighting
    # past MAX_HYPOTHESES triples it draws them with the seed: the same seed, the same answer
    monkeypatch.setattr(registration, "MAX_HYPOTHESES", 300)
    drawn = registration.register_candidates(base, candidates, seed=3)[0].T
    assert np.array_equal(drawn, registration.register_candidates(base, candidates, seed=3)[0].T)
    assert np.linalg.norm(cam @ drawn[:3, :3].T + drawn[:3, 3] - truth, axis=1).max() < 0.002
    with pytest.raises(RegistrationError, match="consistent with one rigid transform"):
        registration.register_candidates(base[:5], [[c] for c in rng.uniform(-0.2, 0.2, (5, 3))])


def _unit(rng) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def test_anisotropic_refinement_discounts_the_error_along_each_pairs_own_axis():
    # the tool's pivot errs most up its shaft; a fit that weighs that part less recovers the
    # transform the plain rigid fit gets wrong, and at weight 1 it is the plain fit
    from calibration.registration import refine_anisotropic

    rng = np.random.default_rng(5)
    T = make_transform(rotation_about_z(0.4) @ _tilt_about_x(0.3), np.array([0.05, -0.1, 0.3]))
    cam = rng.uniform(-0.07, 0.07, (18, 3)) + [0.0, 0.0, 0.4]
    base = cam @ T[:3, :3].T + T[:3, 3]
    axes = rng.standard_normal((18, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    seen = base + axes * rng.normal(0.0, 0.002, (18, 1))            # 2 mm up each pair's axis, nothing across
    plain = register_points(seen, cam, trim_sigma=1e9)
    weighted = refine_anisotropic(seen, cam, axes, along_weight=1e-4, T0=plain.T)
    again = refine_anisotropic(seen, cam, axes, along_weight=1.0, T0=plain.T)

    def worst_mm(Tx):
        return 1000 * np.linalg.norm(cam @ Tx[:3, :3].T + Tx[:3, 3] - base, axis=1).max()

    assert worst_mm(plain.T) > 0.5 and worst_mm(weighted) < 0.05
    assert np.abs(again - plain.T).max() < 1e-6


def _tilt_about_x(angle: float) -> np.ndarray:
    c, s_ = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]])


def _executor(now: float = 10.0) -> tuple[Executor, VisionService]:
    clock = types.SimpleNamespace(now=now, tick_s=0.02, views=0)

    def wait_for_view(newer_than: float, timeout_s: float = 5.0) -> bool:      # a frame 0.2 s on, nothing new in it
        clock.now, clock.views = clock.now + 0.2, clock.views + 1
        return True

    clock.wait_for_view = wait_for_view
    vision = VisionService(detector=None, segmenter=None, clock=lambda: clock.now)
    vision.T_cam_board = np.eye(4)
    vision.T_base_cam = np.eye(4)
    # the tools rest over the board's far corner (a tool reading is all the checks ask of the arm)
    arm = types.SimpleNamespace(tool_reading=lambda k: (np.array([0.1, 0.12, 0.05]), 0.0, 0.4, True))
    return Executor(arm=arm, runtime=clock, vision=vision), vision


def _s(label, *, conf=0.9, target=(0.2, 0.0, 0.0), arm=0, seq=1):
    return m.Surgeme(seq=seq, label=label, confidence=conf, params=m.SurgemeParams(target=target, arm=arm), sent_at=0.0)


@pytest.mark.parametrize("surgeme, fragment", [
    (_s(m.SurgemeLabel.APPROACH_PEG, conf=0.69), "below tau 0.70"),
    (_s(m.SurgemeLabel.APPROACH_PEG, target=(0.0, 0.0, 0.0)), "outside the workspace"),
    (_s(m.SurgemeLabel.DROP), "DROP with nothing held"),
    (_s(m.SurgemeLabel.LIFT), "LIFT with nothing grasped"),
    (_s(m.SurgemeLabel.ALIGN_GRASP), "out of the task's order: S2 ALIGN_GRASP cannot come at the start of a transfer"),
    (_s(m.SurgemeLabel.TRANSFER), "TRANSFER needs"),
    (_s(m.SurgemeLabel.APPROACH_POLE, arm=1), "nothing held by tool 1"),
])
def test_executor_refuses_with_a_reason_and_never_moves(surgeme, fragment):
    ex, _ = _executor()
    out = ex.execute(surgeme)
    assert out.status is m.Outcome.REFUSED and fragment in out.reason and out.failure == "refused"
    assert ex.status().last_outcome is m.Outcome.REFUSED and ex.status().last_seq == surgeme.seq


def test_the_task_order_refuses_every_mislabel_but_a_re_aim_and_lets_the_correction_through():
    # the live recogniser's wrong first label, any of the six others, at each step of a transfer:
    # only a repeated S1 (during S2) or S6 (during S7) may pass, re-aims of the tool
    from pipeline.robot.task_order import TaskOrder

    L = m.SurgemeLabel
    order, passed = TaskOrder(), []
    for _ in range(2):                                          # two transfers: S7 leads to S1
        for true in L:
            passed += [(wrong, true) for wrong in L if wrong is not true and not order.why_not(wrong)]
            for wrong in L:
                if wrong is not true and order.why_not(wrong):
                    order.refused(wrong)
            assert order.why_not(true) == "", (true, order.why_not(true))
            order.executed(true)
    assert set(passed) == {(L.APPROACH_PEG, L.ALIGN_GRASP), (L.APPROACH_POLE, L.DROP)}


def test_a_refused_s1_or_s6_lets_the_next_surgeme_stand_in_and_nothing_else_does():
    from pipeline.robot.task_order import TaskOrder

    L = m.SurgemeLabel
    order = TaskOrder()
    assert "S2 ALIGN_GRASP cannot come at the start" in order.why_not(L.ALIGN_GRASP)
    assert order.why_not(L.ALIGN_GRASP, short_approach=True) == ""     # the tool already over the ring
    order.refused(L.APPROACH_PEG)                                       # named too early
    assert order.why_not(L.ALIGN_GRASP) == "" and order.why_not(L.LIFT) != ""
    for label in (L.ALIGN_GRASP, L.LIFT, L.BRING_TOGETHER, L.TRANSFER):
        order.executed(label)
    assert "expected S6 APPROACH_POLE" in order.why_not(L.DROP)          # a DROP during the carry
    assert order.why_not(L.DROP, short_approach=True) != ""             # the licence is S2's alone
    order.refused(L.APPROACH_POLE)
    assert order.why_not(L.DROP) == ""
    order.executed(L.DROP)
    assert order.why_not(L.APPROACH_PEG) == "" and order.why_not(L.ALIGN_GRASP) != ""
    order.forget()
    assert order.last is None


def test_the_executor_holds_surgemes_to_the_task_order_and_forgets_it_at_a_reset():
    from pipeline.robot.executor import _Hold

    ex, _ = _executor()
    out = ex.execute(_s(m.SurgemeLabel.APPROACH_PEG, target=(0.2, 0.0, 0.006)))     # no ring seen there
    assert out.status is m.Outcome.REFUSED and "no fresh peg" in out.reason
    out = ex.execute(_s(m.SurgemeLabel.ALIGN_GRASP, target=(0.2, 0.0, 0.006), seq=2))   # stands in for it
    assert "no fresh peg within 15 mm of the target (ALIGN_GRASP with no APPROACH_PEG)" in out.reason
    # tool 1 holds a ring that tool 0 lifted (S3 executed): a DROP now is a mislabel of S4
    ex.hold[1] = _Hold(track=3, offset=np.zeros(3), shape="hex", R_peg=np.eye(3))
    ex.order.executed(m.SurgemeLabel.LIFT)
    out = ex.execute(_s(m.SurgemeLabel.DROP, arm=1, seq=3))
    assert out.status is m.Outcome.REFUSED and "S7 DROP cannot come after S3 LIFT (expected S4 BRING_TOGETHER)" in out.reason
    ex.forget()
    assert not ex.hold and ex.order.last is None
    # a tool already over the ring: an S2 with no S1 is a missed short approach, not a mislabel
    out = ex.execute(_s(m.SurgemeLabel.ALIGN_GRASP, target=(0.11, 0.115, 0.006), seq=4))
    assert "out of the task's order" not in out.reason and "no fresh peg" in out.reason


def test_unknown_labels_never_reach_the_executor():
    with pytest.raises(m.MessageError, match="surgeme label"):
        m.Surgeme(seq=1, label=42, confidence=0.9, params=m.SurgemeParams(target=(0.2, 0, 0)), sent_at=0.0)


def test_stale_or_missing_poses_are_refused():
    ex, vision = _executor(now=10.0)
    lifted = ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.0, 0.03]), rotation=np.eye(3),
                        confidence=0.9, timestamp=4.0, shape="hex", track_id=3)
    vision.store.update(lifted)                        # 6 s old and off the board: past the 5 s bound
    out = ex.execute(_s(m.SurgemeLabel.APPROACH_PEG, target=(0.2, 0.0, 0.006)))
    assert out.status is m.Outcome.REFUSED and "no fresh peg" in out.reason
    out = ex.execute(_s(m.SurgemeLabel.APPROACH_PEG, target=(0.25, 0.05, 0.006), seq=2))
    assert out.status is m.Outcome.REFUSED


def test_an_approach_looks_again_before_refusing_and_takes_a_ring_seen_meanwhile(monkeypatch):
    # world 39025: a submerged ring seen in one view (the first sync's) and again 3 s later; the
    # S1 sent in between found no fresh pose and was refused, then its S2 stand-in too: a reset
    ex, vision = _executor(now=10.0)
    clock = ex.rt
    out = ex.execute(_s(m.SurgemeLabel.APPROACH_PEG, target=(0.2, 0.0, 0.006)))
    assert out.status is m.Outcome.REFUSED and "no fresh peg" in out.reason
    assert clock.views == ex.cfg.look_before_refusing == 3          # three more views, then the refusal

    ring = ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.0, 0.006]), rotation=np.eye(3),
                      confidence=0.9, timestamp=0.0, shape="hex", track_id=5, height_source="depth")
    seen_at = clock.views + 2

    def wait_for_view(newer_than, timeout_s=5.0):      # the ring comes back in the second view
        clock.now, clock.views = clock.now + 0.2, clock.views + 1
        if clock.views == seen_at:
            vision.store.update(dataclasses.replace(ring, timestamp=clock.now))
        return True

    clock.wait_for_view = wait_for_view
    monkeypatch.setattr(ex, "_move", lambda *a, **k: True)
    monkeypatch.setattr(ex.arm, "command", lambda *a, **k: None, raising=False)
    out = ex.execute(_s(m.SurgemeLabel.APPROACH_PEG, target=(0.2, 0.0, 0.006), seq=2))
    assert out.status is m.Outcome.SUCCESS and ex.plan[0]["track"] == 5 and clock.views == seen_at


def test_a_seat_a_lift_emptied_takes_a_ring_seen_on_it_only_on_a_good_sighting_until_a_tool_acts_there():
    # world 39580 (lift probe, transfer 5): an empty source pole, its ring lifted 30 s before,
    # seen as a ring at rest 4 mm off its axis at confidence 0.26; the script took it for the last
    # ring and the grasp closed on nothing
    _, vision = _executor(now=80.0)
    seat = np.array([0.2, 0.0, 0.006])
    vision.forget_ring(None, seat, 45.0)                                   # a ring lifted from it at 45 s
    ghost = ObjectPose(category="peg", valid=True, position=seat + [0.003, 0.003, 0.0], rotation=np.eye(3),
                       confidence=0.26, timestamp=75.0, shape="tri", track_id=100, height_source="board")
    vision.store.update(ghost)
    assert vision.nearest("peg", seat, resting=True) is None
    vision.store.update(dataclasses.replace(ghost, confidence=0.8, timestamp=76.0))    # a good sighting: a ring
    assert vision.nearest("peg", seat, resting=True).key == 100
    # a ring 25 mm away is no ring on that seat; a tool acting on the seat since (a fallen ring,
    # a release) may have put one there
    vision.store.update(dataclasses.replace(ghost, confidence=0.26, timestamp=77.0))
    vision.store.update(dataclasses.replace(ghost, track_id=101, position=seat + [0.025, 0.0, 0.0]))
    assert vision.nearest("peg", seat, resting=True).key == 101
    vision.disturb(seat, 60.0, radius_m=0.06)
    assert vision.nearest("peg", seat, resting=True).key == 100


def test_an_undisturbed_ring_at_rest_keeps_its_pose_until_a_tool_acts_near_it():
    _, vision = _executor(now=100.0)
    seated = ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.0, 0.006]), rotation=np.eye(3),
                        confidence=0.9, timestamp=4.0, shape="hex", track_id=3)
    vision.store.update(seated)                        # 96 s old, but nothing touched it
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.0])).key == 3
    vision.disturb(np.array([0.25, 0.0, 0.0]), 50.0)   # a grasp 50 mm away: no matter
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.0])) is not None
    vision.disturb(np.array([0.21, 0.0, 0.0]), 50.0)   # a grasp 10 mm away, after the pose was taken
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.0])) is None
    vision.store.update(dataclasses.replace(seated, timestamp=60.0))   # seen again since
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.0])).key == 3
    tilted = dataclasses.replace(seated, track_id=4, position=np.array([0.1, 0.0, 0.006]),
                                 rotation=_tilt_about_x(math.radians(30)), timestamp=4.0)
    vision.store.update(tilted)                        # leaning (on a pole?): may still slide
    assert vision.nearest("peg", np.array([0.1, 0.0, 0.0])).key == 3


def test_a_ring_at_rest_whose_height_is_the_prior_is_not_kept_once_old():
    from pipeline.robot.vision_service import Observation

    ex, vision = _executor(now=10.0)
    ghost = ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.0, 0.006]), rotation=np.eye(3),
                       confidence=0.5, timestamp=9.0, shape="hex", track_id=5, height_source="prior")
    vision.commit(Observation(frame_time=9.0, poses=[ghost], compute_s=0.0, detections=1, tracks=np.zeros((0, 8))))
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.0])).key == 5      # fresh: usable as any pose
    assert 5 not in vision._at_rest                                       # but not fused as at rest
    ex.rt.now = 20.0                                                      # 11 s on, seated by the prior only
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.0])) is None
    vision.store.update(dataclasses.replace(ghost, timestamp=9.5, height_source="depth"))
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.0])).key == 5      # measured at rest: kept


def test_a_ring_at_rest_by_the_prior_height_alone_is_no_ring_to_grasp_or_show_but_still_takes_its_pole():
    # world 39415, transfer 5: the ring held at the hand-over, seen with no depth under it, left a
    # 0.22 "ring at rest" at the board's middle (the seated height put in for the depth), 62 mm
    # from any ring; 3.8 s later the script took it for the last ring to move: a missed grasp
    ex, vision = _executor(now=10.0)
    pole = ObjectPose(category="pole", valid=True, position=np.array([0.2, 0.0, 0.0175]), rotation=np.eye(3),
                      confidence=0.9, timestamp=9.0, track_id=40)
    ghost = ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.0, 0.006]), rotation=np.eye(3),
                       yaw=0.3, confidence=0.22, timestamp=9.5, shape="tri", track_id=5, height_source="prior")
    vision.store.update_many([pole, ghost])
    stored = vision.store.get(5)
    assert vision.fair(stored) and vision.resting(stored) is not None      # at rest and fair by its numbers
    assert not vision.graspable(stored)
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.006]), resting=True) is None
    assert [o.track_id for o in vision.feedback_fields(10.0)["objects"] if o.category == "peg"] == []
    assert vision.free_poles() == []                                        # a pole under it is not offered
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.006]), resting=True, graspable=False).key == 5
    vision.store.update(dataclasses.replace(ghost, timestamp=9.8, height_source="board"))   # measured in depth
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.006]), resting=True).key == 5
    assert [o.track_id for o in vision.feedback_fields(10.0)["objects"] if o.category == "peg"] == [5]


def test_a_poorly_supported_ring_is_no_ring_to_grasp_takes_no_pole_and_is_not_kept_once_old():
    # world 39360: a pole's top fitted as a ring seated up it, confidence 0.00, kept as an
    # undisturbed ring for 27 s, took the last free target pole ("lost_track" before any
    # surgeme); world 39309: a 0.000-confidence "ring" 7 mm up the target pole, 4 s old: S6 refused
    from pipeline.robot.vision_service import Observation

    ex, vision = _executor(now=10.0)
    at = np.array([0.2, 0.0, 0.006])
    pole = ObjectPose(category="pole", valid=True, position=np.array([0.2, 0.0, 0.0175]), rotation=np.eye(3),
                      confidence=0.9, timestamp=9.0, track_id=40)
    ghost = ObjectPose(category="peg", valid=True, position=at, rotation=np.eye(3), confidence=0.02,
                       timestamp=9.0, shape="hex", track_id=5, height_source="depth")
    vision.store.update(pole)
    vision.commit(Observation(frame_time=9.0, poses=[ghost], compute_s=0.0, detections=1, tracks=np.zeros((0, 8))))
    assert vision.nearest("peg", at).key == 5                      # fresh: a pose as any other
    assert vision.nearest("peg", at, resting=True) is None         # but no ring at rest to grasp
    assert [p.key for p in vision.free_poles()] == [40]            # nor one that takes the pole
    ex.rt.now = 20.0                                               # 11 s on, nothing touched it
    assert vision.nearest("peg", at) is None                       # and not kept as undisturbed
    fair = dataclasses.replace(ghost, confidence=0.3)
    vision.commit(Observation(frame_time=20.0, poses=[fair], compute_s=0.0, detections=1, tracks=np.zeros((0, 8))))
    assert vision.nearest("peg", at, resting=True).key == 5
    assert vision.free_poles() == []
    vision.commit(Observation(frame_time=21.0, poses=[dataclasses.replace(ghost, timestamp=21.0)], compute_s=0.0,
                              detections=1, tracks=np.zeros((0, 8))))
    ex.rt.now = 40.0                        # a ring seen well, then poorly, then not for 19 s: still there
    assert vision.nearest("peg", at, resting=True).key == 5 and vision.free_poles() == []


def test_a_spoilt_later_pose_of_a_ring_at_rest_does_not_hide_it():
    from pipeline.robot.vision_service import Observation

    _, vision = _executor(now=20.0)
    seated = ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.0, 0.006]), rotation=np.eye(3),
                        confidence=0.9, timestamp=10.0, shape="hex", track_id=3)
    spoilt = dataclasses.replace(seated, position=np.array([0.205, 0.0, 0.05]), timestamp=19.0)   # the jaws above it
    for pose in (seated, spoilt):
        vision.commit(Observation(frame_time=pose.timestamp, poses=[pose], compute_s=0.0, detections=1,
                                  tracks=np.zeros((0, 8))))
    assert vision.store.get(3).position[2] == 0.05                  # the store holds the latest
    found = vision.nearest("peg", np.array([0.2, 0.0, 0.0]), resting=True)
    assert found is not None and found.position[2] == 0.006
    vision.disturb(np.array([0.2, 0.0, 0.0]), 19.5)                 # a grasp there: both are past
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.0])) is None


def test_the_pole_layout_is_placed_on_the_poles_seen_despite_misses_and_a_ghost():
    from synthetic import mjcf
    from synthetic.config import GeneratorConfig

    _, vision = _executor(now=10.0)
    nominal = mjcf.pole_positions(GeneratorConfig())
    R = rotation_about_z(0.7)[:2, :2]
    true = nominal @ R.T + np.array([0.2, -0.01])
    rng = np.random.default_rng(3)
    seen = [*true[[0, 1, 3, 4, 6, 8, 9, 10, 11]] + rng.normal(0, 0.0005, (9, 2)), np.array([0.25, 0.04])]   # 3 missed, 1 ghost
    for k, xy in enumerate(seen):
        vision.store.update(ObjectPose(category="pole", valid=True, position=np.array([*xy, 0.0175]), rotation=np.eye(3),
                                       confidence=0.9, timestamp=9.0, track_id=50 + k))
    report = vision.fit_pole_layout(nominal)
    assert report["used"] and report["matched"] == 9 and report["rms_mm"] < 1.0
    poles = np.array([p.position[:2] for p in vision.free_poles()])
    assert len(poles) == 12
    assert np.linalg.norm(poles[:, None] - true[None], axis=2).min(axis=1).max() < 0.0006   # all twelve, the ghost gone
    # a pole free when the layout was placed gets a ring only from a tool: a poor sighting on it
    # later does not take it (world 39627: a 0.17-confidence "ring" 25 mm up the target pole, S6
    # refused), a good one does, and after a release there a poor one does too
    pole = poles[0]
    ghost = ObjectPose(category="peg", valid=True, position=np.array([*pole, 0.025]), rotation=np.eye(3),
                       confidence=0.17, timestamp=12.0, shape="tri", track_id=80, height_source="depth")
    vision.store.update(ghost)
    vision._clock = lambda: 13.0
    assert len(vision.free_poles()) == 12
    vision.store.update(dataclasses.replace(ghost, confidence=0.8))
    assert len(vision.free_poles()) == 11
    vision.store.update(dataclasses.replace(ghost, confidence=0.17, timestamp=12.5))
    vision.disturb(np.array([*pole, 0.0]), 12.2)                     # a ring released there
    assert len(vision.free_poles()) == 11


def _vision_with_layout(nominal: np.ndarray, seen: np.ndarray, rings: dict, **config) -> tuple[VisionService, dict]:
    """(a vision, its layout report): the vision (``config``: VisionConfig changes) placed the
    pole layout ``nominal`` on poles seen at ``seen`` (N, 2), with a ring at rest at each centre
    of ``rings`` ({k: (2,) x-y}, track 10 + k)."""
    _, vision = _executor(now=10.0)
    vision.config = dataclasses.replace(vision.config, **config)
    for k, xy in enumerate(seen):
        vision.store.update(ObjectPose(category="pole", valid=True, position=np.array([*xy, 0.0175]),
                                       rotation=np.eye(3), confidence=0.9, timestamp=9.0, track_id=50 + k))
    for k, xy in rings.items():
        vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([*xy, 0.006]),
                                       rotation=np.eye(3), confidence=0.9, timestamp=9.0, shape="hex",
                                       track_id=10 + k, height_source="board"))
    report = vision.fit_pole_layout(nominal)
    assert report["used"]
    return vision, report


def _placed_layout(nominal: np.ndarray, true: np.ndarray, seen: np.ndarray, occupied, **config) -> np.ndarray:
    """The (12, 2) pole layout a vision (``config``: VisionConfig changes) places on poles seen at
    ``seen`` (N, 2), with a ring at rest at the ``true`` centre of each pole of ``occupied``."""
    return _vision_with_layout(nominal, seen, {k: true[k] for k in occupied}, **config)[0].pole_layout[:, :2]


def test_the_pole_layout_leans_on_the_free_poles_not_on_those_a_ring_sits_on():
    # a pole with a ring seated on it shows only its top, and its fit is off ~1 mm one way (dev
    # worlds 9647-9652); weighed alike, those six dragged the free target poles ~0.5 mm with them
    from synthetic import mjcf
    from synthetic.config import GeneratorConfig

    nominal = mjcf.pole_positions(GeneratorConfig())
    true = nominal + np.array([0.2, 0.0])
    occupied = range(6)                                          # the source group, a ring on each

    def placed(weight: float) -> np.ndarray:
        seen = true + np.array([[0.001, 0.0] if k in occupied else [0.0, 0.0] for k in range(len(true))])
        layout = _placed_layout(nominal, true, seen, occupied, layout_occupied_weight=weight, layout_occupied_from="pole")
        return np.array([np.linalg.norm(layout - xy, axis=1).min() for xy in true[6:]])   # the free poles' error

    assert placed(1.0).mean() == pytest.approx(0.0005, abs=0.0001)       # weighed alike: half the lean
    assert placed(0.1).max() < 0.0001 < placed(0.25).max()              # the default: under 0.1 mm


def test_the_pole_layout_takes_a_seated_rings_centre_for_its_pole():
    # world 39965: the six occupied poles' own fits ~2 mm off one way, the free group's small
    # errors turning the layout: on those fits it was 2.6 mm off where the rings sat (where the
    # operator's replica seats them). Here: occupied fits 2 mm off, the free group's turned 1 deg
    from synthetic import mjcf
    from synthetic.config import GeneratorConfig

    nominal = mjcf.pole_positions(GeneratorConfig())
    true = nominal + np.array([0.2, 0.0])
    occupied = range(6)
    centre = true[6:].mean(axis=0)
    turn = rotation_about_z(np.radians(1.0))[:2, :2]            # the free group's own fits, a little turned

    seen = np.array([xy + np.array([0.002, 0.001 * (k % 3 - 1)]) if k in occupied else centre + (xy - centre) @ turn.T
                     for k, xy in enumerate(true)])

    def error_at_the_rings(**config) -> float:
        layout = _placed_layout(nominal, true, seen, occupied, **config)
        return max(np.linalg.norm(layout - xy, axis=1).min() for xy in true[:6])

    assert error_at_the_rings(layout_occupied_from="pole") > 0.0008         # 0.95 mm
    assert error_at_the_rings(layout_occupied_from="ring") < 0.0003         # 0.13 mm


def test_a_ring_still_on_its_start_pole_is_centred_on_the_layouts_pole():
    # world 40442 (5 s): the fifth grasp was planned on views 2.5 mm off a ring still on its
    # source pole, the release missed the target pole by 2.6 mm (the play is 2.5) and the ring
    # fell on its side. At the start every ring sits on its pole's axis; the layout, one rigid
    # fit to twelve poles, knows that axis better than one ring's views do
    from synthetic import mjcf
    from synthetic.config import GeneratorConfig

    nominal = mjcf.pole_positions(GeneratorConfig())
    true = nominal + np.array([0.2, 0.0])
    off = np.array([0.0018, -0.0017])                           # ring 0's views, 2.5 mm off its pole
    vision, report = _vision_with_layout(nominal, true, {k: true[k] + (off if k == 0 else 0) for k in range(6)})
    assert report["seats_taken"] == 6
    layout_at_0 = vision.pole_layout[np.linalg.norm(vision.pole_layout[:, :2] - true[0], axis=1).argmin()]

    def planned(**config) -> np.ndarray:
        vision.config = dataclasses.replace(vision.config, **config)
        return vision.nearest("peg", np.array([*true[0], 0.0]), resting=True).position

    p = planned(seat_prior=True)
    assert np.allclose(p[:2], layout_at_0[:2]) and p[2] == pytest.approx(0.006)   # on the axis, at its height
    assert np.allclose(planned(seat_prior=False)[:2], true[0] + off)              # the views alone
    # a free pole gets no prior: a ring put there is off the axis by what the release did
    vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([*(true[8] + off), 0.006]),
                                   rotation=np.eye(3), confidence=0.9, timestamp=10.5, shape="tri", track_id=30,
                                   height_source="depth"))
    vision.disturb(np.array([*true[8], 0.0]), 10.2)             # released there
    vision._clock = lambda: 11.0
    assert np.allclose(vision.nearest("peg", np.array([*true[8], 0.0]), resting=True).position[:2], true[8] + off)
    # nor a start pole a tool has acted at since (a grasp there: the jaws may have pushed the ring)
    vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([*(true[1] + off), 0.006]),
                                   rotation=np.eye(3), confidence=0.9, timestamp=11.0, shape="tri", track_id=11,
                                   height_source="depth"))
    vision.disturb(np.array([*true[1], 0.0]), 10.8)
    assert np.allclose(vision.nearest("peg", np.array([*true[1], 0.0]), resting=True).position[:2], true[1] + off)


def test_no_ring_lies_under_the_hand_over_point_unless_one_is_seen_to_fall_there():
    # world 39819: the ring held at the hand-over, under a new track id, got one view fitted at
    # the board's height 8 mm from the hand-over point; kept at rest, the next S1 went for it
    _, vision = _executor(now=10.0)
    meet = np.array([0.2, 0.0, 0.06])
    vision.keep_clear(meet, 10.0, radius_m=0.03)

    def seen(xy, z, t, k):
        pose = ObjectPose(category="peg", valid=True, position=np.array([*xy, z]), rotation=np.eye(3), confidence=0.6,
                          timestamp=t, shape="tri", track_id=k, height_source="board" if z < 0.01 else "depth")
        vision.store.update(pose)
        return vision.store.get(k)

    vision._clock = lambda: 12.0
    ghost = seen((0.205, 0.007), 0.006, 11.0, 65)
    assert not vision.usable(ghost) and vision.nearest("peg", meet, resting=True) is None
    held = seen((0.2, 0.0), 0.06, 11.5, 66)                      # the held ring in the air: seen as ever
    assert vision.usable(held) and vision.nearest("peg", meet).key == 66
    beside = seen((0.2, 0.04), 0.006, 11.0, 67)                  # 40 mm off: another place
    assert vision.usable(beside)
    vision.disturb(meet, 12.5, radius_m=0.06)                    # the executor saw it fall
    vision._clock = lambda: 14.0
    fallen = seen((0.21, 0.01), 0.006, 13.5, 68)
    assert vision.usable(fallen) and vision.nearest("peg", meet, resting=True).key == 68


def test_a_ring_under_the_blood_on_a_pole_rests_at_its_seated_height():
    _, vision = _executor(now=100.0)
    vision.store.update(ObjectPose(category="pole", valid=True, position=np.array([0.2, 0.0, 0.0175]),
                                   rotation=np.eye(3), confidence=0.9, timestamp=95.0, track_id=100))
    for k, xy in ((1, (0.2, 0.001)), (2, (0.25, 0.0))):     # on the pole; on the bare board
        vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([*xy, 0.024]), rotation=np.eye(3),
                                       confidence=0.9, timestamp=10.0, shape="hex", track_id=k))
    seated = vision.nearest("peg", np.array([0.2, 0.0, 0.0]), resting=True)
    assert seated.key == 1 and abs(seated.position[2] - 0.006) < 1e-9      # the depth saw the blood's surface
    assert vision.nearest("peg", np.array([0.25, 0.0, 0.0]), resting=True).key == 1   # ring 2 is not at rest


def test_a_ring_lost_at_the_drop_may_be_found_where_the_hand_over_was_kept_clear(monkeypatch):
    # world 40315 at 0 s (before 48d9633): S5 called a ring held that had fallen at the hand-over;
    # S7 found it on no pole and nowhere near, and the ring, lying in the zone kept clear of rings
    # (keep_clear), was never reported again: the operator's replica kept it on its pole
    from pipeline.robot.executor import ExecutorConfig, _Hold

    ex, vision = _executor(now=100.0)
    ex.cfg = ExecutorConfig(handover_xy_board=(0.2, 0.0), max_redrops=0)  # the fake's board frame is the base's
    tips = {0: np.array([0.26, -0.06, 0.06]), 1: np.array([0.2, 0.03, 0.06])}
    ex.arm = types.SimpleNamespace(tool_reading=lambda k: (tips[k].copy(), 0.0, 0.4, False), command=lambda tool, **kw: None)
    monkeypatch.setattr(ex, "_move", lambda tool, tip, **_: tips.__setitem__(tool, np.asarray(tip, float)) or True)
    monkeypatch.setattr(ex, "_move_through", lambda tool, points, **_: tips.__setitem__(tool, np.asarray(points[-1], float)) or True)
    monkeypatch.setattr(ex, "_jaw", lambda tool, angle: None)
    monkeypatch.setattr(ex, "_settle", lambda s: None)
    monkeypatch.setattr(ex, "_clear_sight", lambda *a, **k: False)
    monkeypatch.setattr(ex, "_seated_seen", lambda *a, **k: False)          # nothing on the pole
    meet = ex._handover_point()
    vision.keep_clear(meet, 90.0, radius_m=ex.cfg.clear_radius_m)
    ex.hold[0] = _Hold(track=3, offset=np.zeros(3), shape="tri", R_peg=np.eye(3))
    ex.plan[0] = {"pole": 100, "pole_xy": np.array([0.26, -0.06])}
    ex.order.executed(m.SurgemeLabel.APPROACH_POLE)

    def fallen(t):      # the ring at rest 10 mm from the hand-over point, in a view taken at t
        vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([0.21, 0.0, 0.006]),
                                       rotation=np.eye(3), confidence=0.9, timestamp=t, shape="tri", track_id=8,
                                       height_source="depth"))
        return vision.store.get(8)

    assert not vision.usable(fallen(99.0))                   # before: a ghost in the zone kept clear
    out = ex.execute(_s(m.SurgemeLabel.DROP, target=(0.26, -0.06, 0.0), arm=0))
    assert out.status is m.Outcome.FAILED and out.failure == "misplaced", out
    vision._clock = lambda: ex.rt.now + 0.5
    assert vision.usable(fallen(ex.rt.now + 0.4))            # after: a ring, to be reported and picked up


def test_a_ring_that_bounced_off_the_pole_is_found_for_the_re_drop_not_its_seated_neighbour():
    # world 39020 at 0 s: released 2.8 mm off the axis, the ring bounced off the pole's top and
    # lay flat 35 mm away; the ring seated on the next pole, 32 mm away, was the nearest ring
    ex, vision = _executor(now=100.0)
    for k, x in ((100, 0.2), (101, 0.232)):                  # the target pole and its neighbour
        vision.store.update(ObjectPose(category="pole", valid=True, position=np.array([x, 0.0, 0.0175]),
                                       rotation=np.eye(3), confidence=0.9, timestamp=95.0, track_id=k))

    def ring(k, xy):
        vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([*xy, 0.006]), rotation=np.eye(3),
                                       confidence=0.9, timestamp=99.0, shape="hex", track_id=k, height_source="depth"))

    ring(1, (0.232, 0.001))                                  # seated on the neighbour
    assert ex._fallen_ring(np.array([0.2, 0.0])) is None     # nothing loose: no re-drop
    ring(2, (0.175, -0.025))                                 # loose on the board, 34 mm off
    assert ex._fallen_ring(np.array([0.2, 0.0])).key == 2
    ring(3, (0.21, 0.015))                                   # at the pole's foot, 18 mm off: first
    assert ex._fallen_ring(np.array([0.2, 0.0])).key == 3
    vision.store.forget(3)
    ring(2, (0.14, -0.03))                                   # 66 mm off: past fall_radius_m
    assert ex._fallen_ring(np.array([0.2, 0.0])) is None
    # world 39405, transfer 4: the ring flipped off the pole's top and lay 23 mm away; its own
    # track, last seen in the jaws 60 mm over the pole, was nearer, and the re-drop gave up on it
    ring(2, (0.19, -0.021))
    vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([0.204, 0.004, 0.06]), rotation=np.eye(3),
                                   confidence=0.77, timestamp=99.0, shape="hex", track_id=4, height_source="depth"))
    assert ex._fallen_ring(np.array([0.2, 0.0])).key == 2


def test_a_pole_is_taken_by_a_ring_on_it_not_by_one_in_the_air_above_it():
    _, vision = _executor(now=10.0)
    vision.store.update(ObjectPose(category="pole", valid=True, position=np.array([0.2, 0.0, 0.0175]),
                                   rotation=np.eye(3), confidence=0.9, timestamp=9.0, track_id=100))
    high = ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.003, 0.14]), rotation=np.eye(3),
                      confidence=0.9, timestamp=9.5, shape="hex", track_id=7)
    vision.store.update(high)                                 # 14 cm up: a raised tool's jaws seen as a ring
    assert [p.key for p in vision.free_poles()] == [100]
    vision.store.update(dataclasses.replace(high, position=np.array([0.2, 0.003, 0.03]), timestamp=9.6))   # sliding down it
    assert vision.free_poles() == []


def test_vision_needs_a_board_plane_first():
    vision = VisionService(detector=None, segmenter=None)
    with pytest.raises(VisionError, match="board plane"):
        vision.process(None)


@pytest.mark.slow
def test_one_seeded_transfer_succeeds_end_to_end_at_turbulence_0():
    from pipeline.robot.run import run_trial
    from synthetic.peg_world import PegWorld
    from vision.detector import Detector
    from vision.segmenter import Segmenter

    world = PegWorld()                                  # 640 x 480: poles are ~8 px wide already
    vision = VisionService(detector=Detector(), segmenter=Segmenter.load_default(), clock=lambda: world.time)
    try:
        records, info = run_trial(world, vision, trial=0, seed=1, turbulence=0.0, transfers=1, latency_s=0.5)
    finally:
        world.close()
    assert info["calibration"]["residual_rms_mm"] < 1.0
    assert info["vision_latency_s"] == 0.5 and 0.0 < info["vision_compute_s"] < 30.0     # applied vs measured
    assert 0.2 < info["vision_reused_share"] < 0.95     # the still board's views reused, the tools' never
    rec = records[0]
    assert rec.success, rec
    assert [s[0] for s in rec.surgemes] == [f"S{i}" for i in range(1, 8)] and rec.time_s < 30
    # the drop's truth probe: one release, within the clearance, its estimates' errors recorded
    (release,) = rec.releases
    (handover,) = rec.handovers
    assert handover["held"] and len(handover["grip_local"]) == 3 and rec.lifts == [True]
    assert [g["held"] for g in rec.grasps] == [True]
    (grasp,) = rec.grasps
    assert grasp["shape"] in ("tri", "hex") and math.hypot(*grasp["centre_err_mm"]) < 3 and 0 <= grasp["yaw_err_deg"] <= 60
    assert math.hypot(*release["miss"]) < 2.5 and math.hypot(*release["pole"]) < 3 and math.hypot(*release["ring"]) < 3
    # where the time went: the activities add up to the transfer's time; the tools moved, the
    # checks waited for views (S3, S5, S7 at least one each: >= 3 x the 0.5 s latency)
    budget = rec.time_budget
    assert set(budget) == {"motion", "jaw", "view", "settle", "other"}
    assert abs(sum(budget.values()) - rec.time_s) < 0.01 and min(budget.values()) >= 0
    assert budget["motion"] > 2.0 and budget["view"] >= 1.5 and budget["jaw"] > 0


def test_feedback_fields_make_a_valid_link_message_of_the_fresh_view():
    ex, vision = _executor(now=10.0)
    for k, (cat, pos, ts) in enumerate([("peg", (0.2, 0.0, 0.006), 9.5), ("pole", (0.22, 0.03, 0.0175), 1.0),
                                        ("peg", (0.18, -0.03, 0.03), 4.0)]):
        vision.store.update(ObjectPose(category=cat, valid=True, position=np.array(pos), rotation=np.eye(3),
                                       yaw=0.3 if cat == "peg" else math.nan, confidence=0.8, timestamp=ts,
                                       track_id=k + 1))
    fields = vision.feedback_fields(10.0, tools=(m.ToolState(tip=(0.2, 0.0, 0.05), jaw=0.2),))
    fb = m.Feedback(seq=1, **fields, executor=ex.status())
    back = m.decode(m.MessageType.FEEDBACK, m.encode(fb))
    # the 6 s old peg in the air is stale (5 s bound); the 9 s old pole is not (poles: 30 s)
    assert sorted((o.track_id, o.category) for o in back.objects) == [(1, "peg"), (2, "pole")]
    assert len(back.tools) == 1


def test_feedback_reports_a_ring_in_the_air_only_at_the_tip_of_a_tool_that_holds_one():
    # worlds 38804/38815: false pegs on the raised tools' jaws went to the operator's replica
    ex, vision = _executor(now=10.0)
    for k, pos in enumerate([(0.2, 0.0, 0.006), (0.2, 0.03, 0.07), (0.15, -0.03, 0.09)]):
        vision.store.update(ObjectPose(category="peg", valid=True, position=np.array(pos), rotation=np.eye(3),
                                       yaw=0.3, confidence=0.8, timestamp=9.5, track_id=k + 1))
    tools = (m.ToolState(tip=(0.2, 0.03, 0.075), jaw=0.1), m.ToolState(tip=(0.2, -0.03, 0.07), jaw=0.5))

    def reported(holding):
        return sorted(o.track_id for o in vision.feedback_fields(10.0, tools=tools, holding=holding)["objects"])

    assert reported(()) == [1]                  # nothing held: nothing can be in the air
    assert reported((0,)) == [1, 2]             # tool 0 holds the ring at its tip; track 3 is 50+ mm from it
    assert reported((1,)) == [1]
    assert ex.holding() == ()
    # a poor sighting at rest (under rest_min_confidence: a pole's top or a glint fitted as a
    # ring) is no ring the robot would grasp, and the operator is not shown it; one in the jaws is
    vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([0.25, 0.0, 0.006]), rotation=np.eye(3),
                                   yaw=0.3, confidence=0.05, timestamp=9.5, track_id=4))
    vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.03, 0.07]), rotation=np.eye(3),
                                   yaw=0.3, confidence=0.05, timestamp=9.6, track_id=2))
    assert reported(()) == [1] and reported((0,)) == [1, 2]


def test_hand_eye_ignores_the_parked_tool_in_view():
    # seed 31004: the parked tool (lifted 25 cm, 15 cm from the lens) stays in view and was the
    # more confident tool detection at half the stations (119 mm RMS, the trial refused)
    from pipeline.loop.asap import rings_in_robot_frame, rings_through_calibration
    from pipeline.robot.calibrate import calibrate_in_world
    from synthetic.peg_world import PegWorld
    from vision.detector import Detector
    from vision.segmenter import Segmenter

    world = PegWorld()
    vision = VisionService(detector=Detector(), segmenter=Segmenter.load_default(), clock=lambda: world.time)
    try:
        world.reset(31004, turbulence=1.0)
        report = calibrate_in_world(world, vision, attempts=1)
        # the true rings through the calibrated T_base_cam, against where commands put the tool
        # (the frame the robot acts in). One world's worst ring moves with the images: with the
        # blood drawn as a height field the 7 cm grid put them up to 0.60 mm off here (5 cm: 0.96),
        # with the smooth liquid mesh 0.94 mm (5 cm: 0.64), while over 16 fresh worlds the worst
        # ring per world moved -0.15..+0.24 mm, mean +0.01 (bench_tool_pivot --seeds 9557-9572):
        # the grid's span is judged there, over many worlds; here, that the fit is the tool's
        seen = rings_through_calibration(world, vision.T_base_cam)
        worst = float(np.linalg.norm(seen - rings_in_robot_frame(world), axis=1).max())
    finally:
        world.close()
    assert report.residual_rms_m < 0.0015 and report.used >= 9, report.to_dict()
    assert worst < 0.0012, worst


def test_a_ring_fallen_below_the_jaws_is_not_taken_for_the_held_one(monkeypatch):
    # seed 32007: at the hand-over the ring fell straight down; seen from above, its box still
    # covered the image of the jaws' grip point, and S5 reported it in the partner's jaws
    ex, vision = _executor(now=50.0)
    ex.rt.wait_for_view = lambda newer_than, timeout_s: True
    monkeypatch.setattr(vision, "tracks_covering", lambda category, p, margin_px=4.0: {7})
    grip = np.array([0.2, 0.0, 0.059])
    fallen = ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.0, 0.006]), rotation=np.eye(3),
                        confidence=0.9, timestamp=50.2, shape="hex", track_id=7)
    vision.store.update(dataclasses.replace(fallen, height_source="depth", timestamp=50.3))
    assert not ex._held_peg_seen(1, grip)
    vision.store.update(dataclasses.replace(fallen, position=grip.copy(), timestamp=50.4))
    assert ex._held_peg_seen(1, grip)
    # worlds 39250, 39256, 39257 (a partner's grip pushed 6 mm off): the fallen ring seen with no depth
    # (its height only the seated prior), or still falling, measured 50 mm under the grip point,
    # was called held. Over the hand-over point neither is; a ring held in the air reads 0-16 mm
    # over its grip point
    vision.store.update(dataclasses.replace(fallen, height_source="prior", timestamp=50.5))
    assert not ex._held_peg_seen(1, grip)
    vision.store.update(dataclasses.replace(fallen, position=np.array([0.2, 0.0, 0.009]), height_source="depth",
                                            timestamp=50.6))
    assert not ex._held_peg_seen(1, grip)                      # 50 mm under it, not at rest: falling
    vision.store.update(dataclasses.replace(fallen, position=grip + [0.0, 0.0, 0.014], height_source="depth",
                                            timestamp=50.7))
    assert ex._held_peg_seen(1, grip)
    vision.store.update(dataclasses.replace(fallen, position=grip - [0.0, 0.0, 0.015], height_source="depth",
                                            timestamp=50.8))
    assert ex._held_peg_seen(1, grip)                          # within held_below_m under it
    ex.rt.now = 51.0
    assert not ex._held_peg_seen(1, grip)                      # no pose of it in the views since
    # where a lift rose, a held ring low over the blood may have no depth (seed 32021): the
    # seated prior is no proof against it there
    vision.store.update(dataclasses.replace(fallen, position=np.array([0.25, 0.05, 0.006]), height_source="prior",
                                            timestamp=51.1))
    assert ex._held_peg_seen(1, grip, origin=np.array([0.2, 0.0, 0.006]))
    # ... but a box whose track has no pose in the view is no proof there either (world 39519:
    # five missed lifts called held by boxes of tracks posed 0.4-1.2 s before, the ring left on
    # its seat or a box on the tool)
    ex.rt.now = 52.0
    assert not ex._held_peg_seen(1, grip, origin=np.array([0.2, 0.0, 0.006]))


def test_a_lifted_ring_over_another_ring_at_rest_is_seen_held_unless_its_seat_is_still_taken(monkeypatch):
    # seed 38636: the lifted ring, 6 cm up, overlapped in the image a ring lying 3.5 cm further
    # back; the only box over the grip point was that ring's, and the lift was called a miss
    ex, vision = _executor(now=50.0)
    ex.rt.wait_for_view = lambda newer_than, timeout_s: True
    grip, seat = np.array([0.179, 0.061, 0.014]), np.array([0.1666, 0.0883, -0.045])
    covering = {"grip": {45}, "seat": set()}
    monkeypatch.setattr(vision, "tracks_covering",
                        lambda category, p, margin_px=4.0: covering["grip" if p[2] > 0 else "seat"])
    behind = ObjectPose(category="peg", valid=True, position=np.array([0.2011, 0.0884, 0.006]), rotation=np.eye(3),
                        confidence=0.9, timestamp=50.2, shape="hex", track_id=45, height_source="board")
    vision.store.update(behind)
    assert ex._held_peg_seen(0, grip, origin=seat)             # that ring is 35 mm from the seat: not the seat's
    assert not ex._held_peg_seen(0, grip)                      # with no seat to check (a hand-over): as before
    # world 39130: the same picture with the ring left on its seat, unseen under the jaws: where
    # it rose, the lift's first looks do not take a ring at rest behind for the held one
    assert not ex._held_peg_seen(0, grip, origin=seat, behind_counts=False)
    covering["seat"] = {46}                                    # a ring still on the seat: a miss
    assert not ex._held_peg_seen(0, grip, origin=seat)
    covering["seat"] = set()
    vision.store.update(dataclasses.replace(behind, position=np.array([0.170, 0.085, 0.006]), timestamp=50.3))
    assert not ex._held_peg_seen(0, grip, origin=seat)         # at rest on the seat itself: left behind


def test_the_ring_left_on_its_seat_is_not_taken_for_the_lifted_one_whatever_its_heights_source(monkeypatch):
    # world 39519 with its board fix off: a missed ring under the blood, its height the seated
    # prior, 3.5 mm from its seat; its box covered the lifted point too and no other box the seat
    ex, vision = _executor(now=50.0)
    ex.rt.wait_for_view = lambda newer_than, timeout_s: True
    lifted, seat = np.array([0.2, 0.03, 0.065]), np.array([0.2, 0.0, 0.006])
    monkeypatch.setattr(vision, "tracks_covering", lambda category, p, margin_px=4.0: {62})
    left = ObjectPose(category="peg", valid=True, position=seat + [0.0035, 0.0, 0.0], rotation=np.eye(3),
                      confidence=0.9, timestamp=50.2, shape="hex", track_id=62, height_source="prior")
    vision.store.update(left)
    assert not ex._held_peg_seen(0, lifted, origin=seat, behind_counts=False)
    assert not ex._held_peg_seen(0, lifted, origin=seat)
    # a prior 25 mm from the seat (the held ring's ray meeting the seated height elsewhere) still counts
    vision.store.update(dataclasses.replace(left, position=seat + [0.0, 0.025, 0.0], timestamp=50.3))
    assert ex._held_peg_seen(0, lifted, origin=seat, behind_counts=False)
    # a pick-up lifts straight up: there the held ring's pose lies over its seat (world 39513,
    # transfer 5: a ring picked up again, in the jaws, seen in depth 10 mm over the held point and
    # 3 mm from its seat, was called a miss)
    straight_up = seat + [0.0, 0.0, 0.059]
    vision.store.update(dataclasses.replace(left, position=straight_up + [0.0, 0.003, 0.010], height_source="depth",
                                            timestamp=50.4))
    assert ex._held_peg_seen(0, straight_up, origin=seat, behind_counts=False)


def test_the_vision_mask_path_is_checked():
    from pipeline.robot.vision_service import VisionConfig

    assert VisionConfig().masks == "boxes" and VisionConfig(masks="instances").masks == "instances"
    with pytest.raises(ValueError, match="masks must be 'boxes' or 'instances'"):
        VisionConfig(masks="box")
    assert VisionConfig().mask_features == "detector"
    with pytest.raises(ValueError, match="mask_features must be 'detector' or 'segmenter'"):
        VisionConfig(mask_features="onnx")
    with pytest.raises(ValueError, match="ring_mask_refine must be 'grabcut' or 'none'"):
        VisionConfig(ring_mask_refine="qda")


def test_the_rings_masks_are_redrawn_with_the_poles_and_tools_as_background():
    # VisionService._refined: a ring's mask that leaves out a side comes back whole; the pole's
    # and the tool's masks pass unchanged (and keep the cut off the pole); a ring whose depth
    # puts it in the air (in the jaws: world 40262) keeps its mask, and the cut adds nothing
    # higher than a ring's top (world 40280); "none" changes nothing
    from calibration.camera import PinholeCamera
    from calibration.frame import RGBDFrame
    from pipeline.robot.vision_service import VisionConfig, VisionService

    yy, xx = np.mgrid[:80, :80].astype(np.float64)
    r = np.hypot(yy - 40, xx - 40)
    ring, pole = (r <= 15) & (r > 7), r <= 5
    rgb = np.empty((80, 80, 3))
    rgb[:] = (150, 15, 20)
    rgb[r <= 7] = (125, 20, 25)
    rgb[ring] = (215, 120, 170)
    rgb[pole] = (70, 70, 70)
    rgb[r <= 3.5] = (215, 125, 170)                    # the pole's top, as pink as the ring
    rgb = np.clip(rgb + np.random.default_rng(3).normal(0, 6, rgb.shape), 0, 255).astype(np.uint8)
    short = ring & (xx < 49)
    tool = np.zeros_like(ring)
    tool[2:6, 2:40] = True
    masks, classes = [short, pole, tool, None], [0, 1, 2, 0]
    camera = PinholeCamera(fx=100.0, fy=100.0, cx=40.0, cy=40.0, width=80, height=80)
    T_board_cam = np.diag([1.0, -1.0, -1.0, 1.0])     # looking straight down...
    T_board_cam[2, 3] = 0.40                           # ...from 40 cm over the board

    def frame(ring_height_m):
        depth = np.full((80, 80), 0.40, np.float32)
        depth[ring] = 0.40 - ring_height_m
        return RGBDFrame(rgb=rgb, depth=depth, camera=camera, T_world_cam=T_board_cam)

    iou = lambda a, b: (a & b).sum() / (a | b).sum()  # noqa: E731 (a one-line helper)
    service = types.SimpleNamespace(config=VisionConfig())
    out = VisionService._refined(service, frame(0.012), masks, classes)
    assert iou(short, ring) < 0.8 < 0.93 < iou(out[0], ring) and not (out[0] & pole).any()
    assert out[1] is pole and out[2] is tool and out[3] is None
    in_the_air = VisionService._refined(service, frame(0.07), masks, classes)
    assert in_the_air[0] is short
    # what the cut would add lies 5 cm over the board (jaws over the ring, world 40280): left out
    jaws = frame(0.012)
    jaws.depth[ring & ~short] = 0.40 - 0.05
    grown = VisionService._refined(service, jaws, masks, classes)[0]
    assert np.array_equal(grown & ~short, np.zeros_like(short)) and (grown & short).sum() >= 0.9 * short.sum()
    off = VisionService._refined(types.SimpleNamespace(config=VisionConfig(ring_mask_refine="none")), frame(0.012),
                                 masks, classes)
    assert off is masks



def test_a_ring_at_rest_is_fused_over_its_views():
    from vision.prism_fit import yaw_error

    clock = types.SimpleNamespace(now=0.0)
    vision = VisionService(detector=None, segmenter=None, clock=lambda: clock.now)
    vision.T_cam_board = np.eye(4)
    vision.T_base_cam = np.eye(4)

    def view(t, xy, yaw, shape="hex"):
        sym = 6 if shape == "hex" else 3
        return ObjectPose(category="peg", valid=True, position=np.array([*xy, 0.006]), rotation=rotation_about_z(yaw),
                          yaw=yaw, symmetry=sym, shape=shape, confidence=0.9, timestamp=t, track_id=4)

    # four views of a hexagon (one of them a triangle by mistake, one 2 mm off), yaws about 0.1 rad
    views = [view(1.0, (0.2000, 0.0), 0.10), view(2.0, (0.2004, 0.0002), 0.12, "tri"),
             view(3.0, (0.2020, 0.0), 0.09 + 2 * math.pi / 6), view(4.0, (0.1998, -0.0002), 0.11)]
    for v in views:
        clock.now = v.timestamp
        vision.commit(types.SimpleNamespace(poses=[v]))
    fused = vision.store.get(4).pose
    assert fused.shape == "hex" and fused.timestamp == 4.0
    np.testing.assert_allclose(fused.position[:2], [0.2002, 0.0], atol=3e-4)     # the median, not the 2 mm view
    assert yaw_error(fused.yaw, 0.10, 6) < 0.015 and yaw_error(math.atan2(fused.rotation[1, 0], fused.rotation[0, 0]), 0.10, 6) < 0.015
    # one frame 5 mm off (a bad fit under the blood) moves nothing: the median of five views
    clock.now = 4.2
    vision.commit(types.SimpleNamespace(poses=[view(4.2, (0.2050, 0.0), 0.10)]))
    np.testing.assert_allclose(vision.store.get(4).pose.position[:2], [0.2004, 0.0], atol=3e-4)
    # a tool acted there: the earlier views no longer count
    vision.disturb(np.array([0.2, 0.0, 0.006]), 4.5)
    clock.now = 5.0
    vision.commit(types.SimpleNamespace(poses=[view(5.0, (0.2010, 0.0010), 0.30)]))
    moved = vision.store.get(4).pose
    np.testing.assert_allclose(moved.position[:2], [0.2010, 0.0010], atol=1e-9)
    assert moved.yaw == pytest.approx(0.30)
    # a ring seen elsewhere (a new resting place) starts again
    clock.now = 6.0
    vision.commit(types.SimpleNamespace(poses=[view(6.0, (0.2100, 0.0), 0.2)]))
    np.testing.assert_allclose(vision.store.get(4).pose.position[:2], [0.2100, 0.0], atol=1e-9)


def test_a_ring_takes_the_boards_shape_when_some_of_its_views_saw_it():
    from vision.prism_fit import yaw_error

    clock = types.SimpleNamespace(now=0.0)
    vision = VisionService(detector=None, segmenter=None, clock=lambda: clock.now)
    vision.T_cam_board = np.eye(4)
    vision.T_base_cam = np.eye(4)

    def view(t, track, x, shape, yaw):
        return ObjectPose(category="peg", valid=True, position=np.array([x, 0.0, 0.006]), rotation=rotation_about_z(yaw),
                          yaw=yaw, symmetry=3 if shape == "tri" else 6, shape=shape, confidence=0.8, timestamp=t,
                          track_id=track)

    def commit(*poses):
        clock.now = poses[0].timestamp
        vision.commit(types.SimpleNamespace(poses=list(poses)))

    # seed 38655: a triangle seen as a hexagon in 3 of its 5 views, while the board is triangles
    seq = ["hex", "tri", "hex", "hex", "tri"]
    for k, shape in enumerate(seq):
        commit(view(1.0 + k, 9, 0.2, shape, 0.3 if shape == "tri" else 0.9))
    assert vision.board_ring_shape() is None and vision.store.get(9).pose.shape == "hex"   # too few views to tell
    for k in range(30):                                     # the other rings, triangles every one
        commit(view(10.0 + k, 1 + k % 5, 0.1 - 0.03 * (k % 5), "tri", 0.2))
    assert vision.board_ring_shape() == "tri"
    for k, shape in enumerate(seq):
        commit(view(50.0 + k, 9, 0.2, shape, 0.3 if shape == "tri" else 0.9))
    fused = vision.store.get(9).pose
    assert fused.shape == "tri" and fused.symmetry == 3 and yaw_error(fused.yaw, 0.3, 3) < 1e-9


def _box_masks(rgb, dets) -> list[np.ndarray]:
    """A stand-in mask head: each detection's box filled (bool (H, W) each)."""
    out = []
    for x1, y1, x2, y2 in dets.boxes.astype(int):
        mk = np.zeros(rgb.shape[:2], bool)
        mk[y1:y2, x1:x2] = True
        out.append(mk)
    return out


def test_once_the_boards_shape_is_known_every_ring_is_fitted_as_that_shape():
    # world 38997: a triangle fitted as a hexagon in every view under the blood, its centre 2 mm
    # off; the board's vote (other rings) must reach the fit itself, not only the fusion
    from calibration.camera import PinholeCamera
    from calibration.frame import RGBDFrame
    from vision.detections import Detections

    clock = types.SimpleNamespace(now=0.0)
    boxes = np.array([[100, 100, 130, 130], [160, 100, 190, 130], [220, 100, 250, 130], [300, 100, 330, 130],
                      [150, 300, 160, 320]], float)
    classes = np.array([0, 0, 0, 0, 1])          # four rings, one pole
    detector = types.SimpleNamespace(predict=lambda rgb: Detections(boxes, np.full(5, 0.95), classes))

    masks_in_boxes = _box_masks
    calls = []                                    # (category, shape asked for)

    def estimate(mask, depth, camera, T_world_cam, *, category, shape=None, track_id=None, timestamp=0.0, **_):
        calls.append((category, shape))
        ys, xs = np.nonzero(mask)
        x = 0.001 * xs.mean()
        if category == "pole":
            return ObjectPose(category="pole", valid=True, position=np.array([x, 0.1, 0.0175]), rotation=np.eye(3),
                              confidence=0.9, timestamp=timestamp, track_id=track_id)
        fitted = shape or ("hex" if x > 0.3 else "tri")       # the fourth ring's own views say hexagon
        return ObjectPose(category="peg", valid=True, position=np.array([x, 0.0, 0.006]), rotation=np.eye(3), yaw=0.2,
                          symmetry=3 if fitted == "tri" else 6, shape=fitted, confidence=0.9, point_count=150,
                          height_source="depth", timestamp=timestamp, track_id=track_id)

    vision = VisionService(detector=detector, segmenter=types.SimpleNamespace(masks_in_boxes=masks_in_boxes),
                           estimator=types.SimpleNamespace(estimate=estimate), clock=lambda: clock.now)
    vision.config = dataclasses.replace(vision.config, mask_features="segmenter")
    vision.T_cam_board = np.eye(4)
    vision.T_base_cam = np.eye(4)
    camera = PinholeCamera(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    shapes_before = None
    for k in range(20):
        clock.now = 0.5 * k
        frame = RGBDFrame(rgb=np.zeros((480, 640, 3), np.uint8), depth=np.full((480, 640), 0.4, np.float32),
                          camera=camera, T_world_cam=np.eye(4), timestamp=clock.now)
        if vision.board_ring_shape() is not None and shapes_before is None:
            shapes_before = list(calls)
            calls.clear()
        vision.commit(vision.process(frame))
    # before the vote stands, each ring is fitted on its own (both shapes tried); the vote
    # (30 resting views, 75 % triangles) then asks every ring's fit for a triangle
    assert shapes_before and all(s is None for _, s in shapes_before)
    assert vision.board_ring_shape() == "tri"
    assert {s for c, s in calls if c == "peg"} == {"tri"} and {s for c, s in calls if c == "pole"} == {None}
    assert all(p.shape == "tri" for p in vision.last.poses if p.category == "peg")
    # where the step's time went: every stage in order, summing to the whole
    stages = vision.last.stages_s
    assert list(stages) == ["detect", "filters", "track", "masks", "refine", "pose"]
    assert all(v >= 0.0 for v in stages.values()) and abs(sum(stages.values()) - vision.last.compute_s) < 1e-9


def _static_scene_vision(reuse: int, tool_box, shape_views: int = 0, air_x: int | None = None):
    """A VisionService on a scripted scene (three rings and a pole that stay put, a tool whose
    box is ``tool_box(k)`` (4,) px in frame k; ``shape_views``: the board shape vote's views, 0 none;
    ``air_x``: the ring whose box starts at this x is fitted 5 cm up, in the air) whose
    estimator and mask head count their calls, and a frame
    maker: (vision, frame(k), calls {"estimate": [(k, category, box x1)], "masks": [(k, n)]})."""
    from calibration.camera import PinholeCamera
    from calibration.frame import RGBDFrame
    from vision.detections import Detections

    clock = types.SimpleNamespace(now=0.0, k=0)
    still = np.array([[100, 100, 130, 130], [200, 100, 230, 130], [300, 100, 330, 130], [150, 300, 160, 320]], float)
    calls = {"estimate": [], "masks": []}

    def predict(rgb):
        boxes = np.vstack([still, np.asarray(tool_box(clock.k), float)[None]])
        return Detections(boxes, np.full(5, 0.95), np.array([0, 0, 0, 1, 2]))

    def masks_in_boxes(rgb, dets):
        calls["masks"].append((clock.k, len(dets)))
        return _box_masks(rgb, dets)

    def estimate(mask, depth, camera, T_world_cam, *, category, track_id=None, timestamp=0.0, **_):
        ys, xs = np.nonzero(mask)
        calls["estimate"].append((clock.k, category, int(xs.min())))
        z = {"pole": 0.0175, "peg": 0.05 if int(xs.min()) == air_x else 0.006, "tool": 0.05}[category]
        return ObjectPose(category=category, valid=True, position=np.array([0.001 * xs.mean(), 0.001 * ys.mean(), z]),
                          rotation=np.eye(3), yaw=0.2, symmetry=6, shape="hex" if category == "peg" else "",
                          confidence=0.9, point_count=150, mask_pixels=int(mask.sum()),
                          height_source="depth" if category == "peg" else "", timestamp=timestamp, track_id=track_id)

    vision = VisionService(detector=types.SimpleNamespace(predict=predict),
                           segmenter=types.SimpleNamespace(masks_in_boxes=masks_in_boxes),
                           estimator=types.SimpleNamespace(estimate=estimate), clock=lambda: clock.now)
    vision.config = dataclasses.replace(vision.config, mask_features="segmenter", ring_mask_refine="none",
                                        reuse_static_frames=reuse, board_shape_min_views=shape_views)
    vision.T_cam_board = np.eye(4)
    vision.T_base_cam = np.eye(4)
    camera = PinholeCamera(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)

    def frame(k):
        clock.k, clock.now = k, 0.5 * k
        return RGBDFrame(rgb=np.zeros((480, 640, 3), np.uint8), depth=np.full((480, 640), 0.4, np.float32),
                         camera=camera, T_world_cam=np.eye(4), timestamp=clock.now)

    return vision, frame, calls


def test_static_objects_keep_their_last_tool_free_view_and_a_tool_near_one_is_seen_afresh():
    # the tool sweeps right along y = 200-240 px at 10 px a frame, far from the rings (y 100-130)
    # and the pole (y 300-320)
    frames, counts = 24, {}
    for reuse in (0, 3):
        vision, frame, calls = _static_scene_vision(reuse, lambda k: [10.0 * k, 200, 10.0 * k + 20, 240])
        for k in range(frames):
            obs = vision.process(frame(k))
            vision.commit(obs)
            if k >= 2:      # tracks confirmed: every object has a pose in every frame, reused or not
                assert sorted(p.category for p in obs.poses) == ["peg", "peg", "peg", "pole", "tool"]
                assert "tool" not in {p.category for p in obs.poses if p.track_id in obs.reused}
                assert bool(obs.reused) == (reuse > 0)
        counts[reuse] = len(calls["estimate"]), sum(n for _, n in calls["masks"])
        # each fresh resting view of a ring fused once, a reused one never
        assert sum(vision._shape_votes.values()) == sum(c == "peg" for _, c, _ in calls["estimate"])
        if reuse:
            # the tool is seen afresh every frame; each still object at least every (reuse + 1)-th
            tool_calls = [k for k, c, _ in calls["estimate"] if c == "tool"]
            assert len(tool_calls) == len(set(tool_calls)) and set(range(2, frames)) <= set(tool_calls)
            for x in (100, 150, 200, 300):
                ks = sorted(k for k, c, xx in calls["estimate"] if xx == x and c != "tool")
                assert ks and all(b - a <= reuse + 1 for a, b in zip(ks, ks[1:])) and frames - 1 - ks[-1] <= reuse
    # fewer poses made, and the mask head ran on the fresh boxes only
    assert counts[3][0] < 0.6 * counts[0][0] and counts[3][1] < 0.6 * counts[0][1]


def test_a_ring_with_a_moving_tool_near_it_is_seen_afresh_and_its_views_then_are_not_kept():
    # 5 px below the middle ring (within the 12 px margin), the tool jiggles 4 px a frame in
    # frames 6-11 (moving: box IoU 0.67 with the last), is parked there in 12-17, else far
    def tool_box(k):
        if 6 <= k <= 11:
            return [205 + 4 * (k % 2), 135, 225 + 4 * (k % 2), 175]
        return [205, 135, 225, 175] if 12 <= k <= 17 else [500, 200, 520, 240]

    vision, frame, calls = _static_scene_vision(4, tool_box)
    before = {}
    for k in range(24):
        before = {s.key: s.pose for s in vision.store.all()}
        vision.commit(vision.process(frame(k)))
        if k == 20:
            vision.disturb(np.array([0.1, 0.1, 0.0]), t=10.0)    # a tool acted: everything seen afresh next
    seen = {x: {k for k, c, xx in calls["estimate"] if c == "peg" and xx == x} for x in (100, 200, 300)}
    assert set(range(6, 13)) <= seen[200]                   # a moving tool near it (12: it moved in)
    assert 13 in seen[200]                                  # its views with a moving tool near are not kept
    assert not set(range(14, 18)) <= seen[200]              # a parked tool moves nothing
    assert not set(range(6, 12)) <= seen[100]               # the others kept theirs meanwhile
    assert all(21 in seen[x] for x in seen)                 # after a tool acted
    # a reused view publishes again what its fresh view published (a ring at rest: its fused
    # pose), seen now
    obs = vision.last
    assert obs.reused
    for p in obs.poses:
        if p.track_id in obs.reused:
            stored, earlier = vision.store.get(int(p.track_id)).pose, before[int(p.track_id)]
            assert p.timestamp == stored.timestamp == obs.frame_time > earlier.timestamp
            np.testing.assert_array_equal(stored.position, earlier.position)     # the same pose, seen now


def test_a_ring_in_the_air_is_seen_afresh_every_frame_though_its_box_and_the_tool_stand_still():
    # a ring held by a parked tool: every look at it counts (the lift's checks), none is reused
    vision, frame, calls = _static_scene_vision(4, lambda k: [500, 200, 520, 240], air_x=200)
    for k in range(16):
        vision.commit(vision.process(frame(k)))
    seen = {x: {k for k, c, xx in calls["estimate"] if c == "peg" and xx == x} for x in (100, 200)}
    assert set(range(1, 16)) <= seen[200] and not set(range(4, 16)) <= seen[100]


def test_rings_are_seen_afresh_every_frame_until_the_boards_shape_vote_stands():
    vision, frame, calls = _static_scene_vision(4, lambda k: [500, 200, 520, 240], shape_views=30)
    voted = None
    for k in range(20):
        vision.commit(vision.process(frame(k)))
        if voted is None and vision.board_ring_shape() is not None:
            voted = k
    assert voted is not None                                # 3 rings: 30 views by the eleventh frame
    rings = [k for k, c, _ in calls["estimate"] if c == "peg"]
    assert all(rings.count(k) == 3 for k in range(1, voted + 1))
    assert sum(rings.count(k) for k in range(voted + 1, 20)) < 3 * (19 - voted)


def test_the_static_view_reuse_settings_are_checked():
    from pipeline.robot.vision_service import VisionConfig

    with pytest.raises(ValueError, match="reuse_static_frames"):
        VisionConfig(reuse_static_frames=-1)
    with pytest.raises(ValueError, match="reuse_min_iou"):
        VisionConfig(reuse_min_iou=0.0)


def test_views_of_a_ring_half_hidden_are_left_out_of_its_fusion():
    clock = types.SimpleNamespace(now=0.0)
    vision = VisionService(detector=None, segmenter=None, clock=lambda: clock.now)
    vision.T_cam_board = np.eye(4)
    vision.T_base_cam = np.eye(4)

    def view(t, x, points):
        return ObjectPose(category="peg", valid=True, position=np.array([x, 0.0, 0.006]), rotation=np.eye(3), yaw=0.0,
                          symmetry=3, shape="tri", confidence=0.8, timestamp=t, track_id=2, point_count=points)

    # two whole views, then three of the ring half under a tool: 7 mm off, a fifth of the points
    for t, x, n in ((1.0, 0.2000, 167), (2.0, 0.2002, 171), (3.0, 0.2070, 32), (4.0, 0.2071, 40), (5.0, 0.2069, 39)):
        clock.now = t
        vision.commit(types.SimpleNamespace(poses=[view(t, x, n)]))
    fused = vision.store.get(2).pose
    assert abs(fused.position[0] - 0.2001) < 2e-4 and fused.timestamp == 5.0
    # after a tool acted there the weak views reach the fusion again, and the share rule keeps
    # them out of the median: a whole view after a half-hidden one stands alone
    vision.disturb(np.array([0.2, 0.0, 0.006]), 5.5)
    for t, x, n in ((6.0, 0.2070, 32), (7.0, 0.2001, 170)):
        clock.now = t
        vision.commit(types.SimpleNamespace(poses=[view(t, x, n)]))
    assert abs(vision.store.get(2).pose.position[0] - 0.2001) < 1e-6


def test_a_fused_resting_pose_stands_against_weaker_views_until_a_tool_acts_there():
    # seed 38764: with the jaws hovering over a ring, views of 26-35 points (no depth, or little)
    # 8-12 mm off replaced its pose fused from views of 157-185 points, 1 mm off
    clock = types.SimpleNamespace(now=0.0)
    vision = VisionService(detector=None, segmenter=None, clock=lambda: clock.now)
    vision.T_cam_board = np.eye(4)
    vision.T_base_cam = np.eye(4)

    def view(t, x, y, points, source="board", track=18):
        return ObjectPose(category="peg", valid=True, position=np.array([x, y, 0.006]), rotation=np.eye(3), yaw=0.0,
                          symmetry=3, shape="tri", confidence=0.8, timestamp=t, track_id=track, point_count=points,
                          height_source=source)

    def commit(*poses):
        clock.now = poses[0].timestamp
        vision.commit(types.SimpleNamespace(poses=list(poses)))

    for k, n in enumerate((183, 185, 157, 166)):
        commit(view(1.0 + k, 0.2000 + 1e-4 * k, 0.0, n))
    commit(view(5.0, 0.2000, 0.0085, 26, "prior"))                 # no depth under the jaws: nothing
    assert vision.store.get(18).pose.timestamp == 4.0
    commit(view(6.0, 0.2000, 0.0117, 35))                          # a fifth of the points, 11.7 mm off
    stored = vision.store.get(18).pose                             # the fused pose, seen at rest again now
    assert stored.timestamp == 6.0 and abs(stored.position[1]) < 1e-3 and stored.height_source == "board"
    in_air = dataclasses.replace(view(6.5, 0.2000, 0.0100, 30), position=np.array([0.2, 0.01, 0.03]))
    commit(in_air)                                                 # a ring in the air is no weaker view
    assert vision.store.get(18).pose.position[2] == pytest.approx(0.03)
    commit(view(6.6, 0.2001, 0.0, 170))                            # seen whole at rest again
    assert np.linalg.norm(vision.nearest("peg", np.array([0.2, 0.01, 0.006]), resting=True).position[:2]
                          - [0.2001, 0.0]) < 1e-3
    commit(view(7.0, 0.2000, 0.0200, 30))                          # 20 mm off: another ring on this track
    assert vision.store.get(18).pose.timestamp == 7.0
    commit(view(8.0, 0.2300, 0.0, 160, track=19))
    for k, n in enumerate((170, 168, 172)):
        commit(view(9.0 + k, 0.2300, 0.0, n, track=19))
    vision.disturb(np.array([0.23, 0.0, 0.006]), 12.5)               # a tool descends on it
    commit(view(13.0, 0.2300, 0.0090, 30, "prior", track=19))
    assert vision.store.get(19).pose.timestamp == 13.0             # after the tool acted, what is seen stands


def test_a_view_that_saw_less_of_the_ring_is_weaker_though_the_depth_fill_gave_it_more_points():
    # world 40315 (forty-second session): a ring seated on its pole, the partner's resting shaft
    # across two thirds of it; one view's two depth readings filled to 210 points (the whole
    # views: 130-160 points, ~600 mask pixels) and its fit flipped 8.3 mm off (here 10 mm, past
    # rest_fuse_m, so that a whole view there stands alone)
    clock = types.SimpleNamespace(now=0.0)
    vision = VisionService(detector=None, segmenter=None, clock=lambda: clock.now)
    vision.T_cam_board = np.eye(4)
    vision.T_base_cam = np.eye(4)

    def view(t, x, points, pixels):
        return ObjectPose(category="peg", valid=True, position=np.array([x, 0.0, 0.006]), rotation=np.eye(3), yaw=0.0,
                          symmetry=3, shape="tri", confidence=0.8, timestamp=t, track_id=31, point_count=points,
                          mask_pixels=pixels, height_source="board")

    def commit(pose):
        clock.now = pose.timestamp
        vision.commit(types.SimpleNamespace(poses=[pose]))

    for k, (n, px) in enumerate(((163, 618), (132, 613), (153, 594), (150, 605), (143, 551))):
        commit(view(1.0 + k, 0.2000 + 1e-4 * k, n, px))
    commit(view(6.0, 0.2100, 210, 249))                  # a third of the ring seen: the fused pose stands
    stored = vision.store.get(31).pose
    assert stored.timestamp == 6.0 and abs(stored.position[0] - 0.2002) < 2e-4
    commit(view(7.0, 0.2100, 210, 600))                  # the ring seen whole there: that view stands
    assert abs(vision.store.get(31).pose.position[0] - 0.2100) < 1e-6


def test_clearing_the_sight_of_a_ring_moves_the_free_tools_that_cover_it_in_the_image_and_no_other():
    # world 38957 at 5 s: the old clear-out (4 cm up and back) moved the tool's image over the
    # seated ring; now each free tool moves the least that uncovers the ring in the image
    from calibration.camera import PinholeCamera
    from calibration.transforms import invert, make_transform
    from pipeline.robot.vision_service import Observation

    class Arm:
        def __init__(self):
            self.tips = {0: np.array([0.20, 0.0, 0.05]), 1: np.array([0.10, 0.12, 0.05])}
            self.az = {0: 0.0, 1: math.pi / 2}

        def tool_reading(self, t):
            return self.tips[t].copy(), self.az[t], 0.0, True

        def command(self, t, tip=None, azimuth=None, jaw=None):
            if tip is not None:
                self.tips[t] = np.asarray(tip, float)

    ex, vision = _executor()
    # a camera 0.5 m over the board (the base frame's x-y plane), looking straight down
    vision.T_base_cam = make_transform(np.diag([1.0, -1.0, -1.0]), np.array([0.20, 0.0, 0.50]))
    vision.T_cam_board = invert(vision.T_base_cam)
    cam = PinholeCamera(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480)
    vision.last = Observation(frame_time=9.8, poses=[], compute_s=0.0, detections=0, tracks=np.zeros((0, 8)), camera=cam)
    ex.arm = Arm()
    ex.rt.advance = lambda dt: None
    ring = np.array([0.20, 0.0, 0.006])
    rim = ring + np.array([[0.016 * math.cos(a), 0.016 * math.sin(a), 0.0] for a in np.linspace(0, 6.28, 16)])
    rim_uv = vision.image_of(rim)[0]

    def clearance(t):
        return ex._sight_clearance(rim_uv, ex.arm.tips[t], ex.arm.az[t])

    assert clearance(0) < 0 < ex.cfg.sight_clear_px < clearance(1)      # tool 0's jaws over the ring
    far_before = ex.arm.tips[1].copy()
    ex.hold[1] = object()          # a tool holding a ring stays where it is, whatever it covers
    ex.arm.tips[1] = np.array([0.20, 0.0, 0.05])
    assert ex._clear_sight(ring)                                        # True: a tool moved
    np.testing.assert_allclose(ex.arm.tips[1], [0.20, 0.0, 0.05])
    assert clearance(0) >= ex.cfg.sight_clear_px                        # uncovered ...
    moved = ex.arm.tips[0] - np.array([0.20, 0.0, 0.05])
    assert np.linalg.norm(moved) <= 0.1 and ex.arm.tips[0][2] >= ex.cfg.sight_floor_m - 1e-9   # ... by a short move, above the poles
    assert np.all(ex.arm.tips[0] >= ex.cfg.workspace_min) and np.all(ex.arm.tips[0] <= ex.cfg.workspace_max)
    del ex.hold[1]
    ex.arm.tips[1] = far_before
    before = ex.arm.tips[0].copy()
    assert not ex._clear_sight(ring)                                    # nothing covers it: nothing moves
    np.testing.assert_allclose(ex.arm.tips[0], before)
    np.testing.assert_allclose(ex.arm.tips[1], far_before)


def test_a_lifted_rings_track_is_moved_where_its_image_went():
    # the executor tells the vision where it took a ring (VisionService.moved): the track's box
    # is shifted by the projected displacement and scaled by the depth ratio
    from calibration.camera import PinholeCamera
    from pipeline.robot.vision_service import Observation

    ex, vision = _executor()
    cam = PinholeCamera(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480)
    vision.last = Observation(frame_time=9.8, poses=[], compute_s=0.0, detections=0, tracks=np.zeros((0, 8)), camera=cam)
    for _ in range(3):
        vision.tracker.update(np.array([[300.0, 220.0, 340.0, 260.0, 0.9, 0.0]]))
    tid = int(vision.tracker.update(np.array([[300.0, 220.0, 340.0, 260.0, 0.9, 0.0]])).ids[0])
    box = vision.track_box(tid)
    assert vision.moved(tid, box, np.array([0.0, 0.0, 0.4]), np.array([0.03, 0.0, 0.34]))   # base = camera here
    x1, y1, x2, y2 = vision.track_box(tid)
    assert ((x1 + x2) / 2, (y1 + y2) / 2) == pytest.approx((320 + 600 * 0.03 / 0.34, 240.0), abs=0.5)
    assert (x2 - x1) == pytest.approx(40 * 0.4 / 0.34, abs=0.5)
    assert not vision.moved(None, box, np.zeros(3), np.ones(3)) and not vision.moved(tid, None, np.zeros(3), np.ones(3))


def test_a_tool_sighting_that_stays_put_while_the_tool_moves_is_not_the_tool():
    # seed 38723: two false "tool tip" detections at fixed pixels, more confident than the tool
    # at half the hand-eye stations (62 mm RMS, the trial refused)
    from pipeline.robot.calibrate import static_sightings, station_grid

    believed = station_grid(np.array([0.2, 0.0, 0.05]))
    tool_px = [np.array([320.0, 240.0]) + 800.0 * (p[:2] - [0.2, 0.0]) for p in believed]   # ~40 px per 5 cm
    ghost = np.array([165.0, 228.0])
    centres = [[ghost + 1.5 * (k % 2), t] if k % 3 else [t] for k, t in enumerate(tool_px)]
    static = static_sightings(believed, centres)
    for k, (cs, st) in enumerate(zip(centres, static)):
        assert st[-1] is False                         # the tool itself moves with the stations
        if len(cs) == 2:
            assert st[0] is True                       # the ghost stays put
    # a sighting seen at fewer than `repeats` far stations is kept
    few = [[ghost, t] if k < 2 else [t] for k, t in enumerate(tool_px)]
    assert not any(st[0] for st in static_sightings(believed, few)[:2])


@pytest.mark.slow
def test_after_a_lift_leaves_the_ring_behind_the_regrasp_goes_deeper():
    # seed 38765: the calibration's height error at one corner put the grip point 0.9 mm over
    # the ring's top; the same grasp, repeated, missed 27 times. Here the board plane is believed
    # 2.8 mm higher than it is, so every ring is aimed at 2.8 mm too high
    from calibration.transforms import make_transform
    from pipeline.robot.runtime import RobotRuntime
    from pipeline.robot.truth_vision import TruthVision
    from synthetic.peg_world import PegWorld

    world = PegWorld()
    try:
        world.reset(3, turbulence=0.0)
        vision = TruthVision(world)
        vision.calibrate_from_truth()
        vision.T_cam_board = vision.T_cam_board @ make_transform(np.eye(3), np.array([0.0, 0.0, 0.0028]))
        rt = RobotRuntime(world, vision, latency_s=0.2)
        ex = Executor(world, rt, vision)
        rt.wait_for_view(newer_than=world.time)
        ring = vision.nearest("peg", ex._tip(0), resting=True)
        outcomes = [ex.execute(_s(label, target=tuple(ring.position), seq=k + 1)) for k, label in
                    enumerate((m.SurgemeLabel.APPROACH_PEG, m.SurgemeLabel.ALIGN_GRASP, m.SurgemeLabel.LIFT))]
        assert [o.status for o in outcomes] == [m.Outcome.SUCCESS] * 3, [o.reason for o in outcomes]
        assert outcomes[2].recoveries == 1 and len(ex.missed_at) == 1          # one miss, then deeper: held
        assert any(0 in p.held_by for p in world.truth())
    finally:
        world.close()


def test_a_lifted_ring_unseen_where_it_rose_is_looked_for_again_at_the_hand_over_point(monkeypatch):
    # world 39048: the lifted ring in the jaws, in full sight, yet no box in 3 views there (nor
    # after clearing the other tool); the re-grasp found its seat empty and S3 failed
    ex, vision = _executor()
    tips = {0: np.array([0.15, 0.05, 0.06]), 1: np.array([0.1, 0.12, 0.05])}
    ex.arm = types.SimpleNamespace(tool_reading=lambda k: (tips[k].copy(), 0.0, 0.4, True))
    moves = []

    def move(tool, tip, **_):
        moves.append((tool, np.asarray(tip, float).copy()))
        tips[tool] = np.asarray(tip, float).copy()
        return True

    meet = ex._handover_point()
    offset = np.array([0.0, 0.004, -0.002])
    looks = []

    behind = []

    def held_seen(tool, predicted, origin=None, views=3, behind_counts=True):
        looks.append(predicted.copy())
        behind.append(behind_counts)
        return bool(np.linalg.norm(predicted - meet) < 1e-6)        # seen only over the hand-over point

    monkeypatch.setattr(ex, "_move", move)
    monkeypatch.setattr(ex, "_held_peg_seen", held_seen)
    monkeypatch.setattr(ex, "_clear_sight", lambda point, tools=(0, 1): False)
    ex.plan[0] = {"track": 7, "where": np.array([0.15, 0.05, 0.006]), "offset": offset, "shape": "tri",
                  "R": np.eye(3)}
    assert ex._take_hold(0)
    assert moves == [(0, pytest.approx(meet - offset))] and len(looks) == 2
    # where it rose, a ring at rest behind it is no proof; over the hand-over point it may be
    assert behind == [False, True]
    assert ex.hold[0].track == 7 and ex.hold[0].offset == pytest.approx(offset)
    # a ring seen nowhere is no hold (the lift then re-grasps at the seat)
    looks.clear()
    monkeypatch.setattr(ex, "_held_peg_seen", lambda *a, **k: bool(looks.append(1)))
    ex.hold.clear()
    assert not ex._take_hold(0) and len(looks) == 2 and 0 not in ex.hold


def test_the_robust_grip_point_has_the_most_room_for_error_in_the_rings_wall():
    # world 39065: three grasps at a triangle's mid-wall (10.9 mm out) closed 2.3-3.0 mm beside
    # the vertex's axis and held nothing: the vertex narrows at 30 deg each side
    from pipeline.geometry import RING_GEOMETRY, ring_grip, robust_grip_radius
    from synthetic.peg_world import _regular_polygon_normals

    def room(shape, d):
        """The largest error (m) in any direction of the ring's plane that keeps a grip point at
        ``d`` along the first vertex's axis inside the wall (the world's test, no tolerance)."""
        sides, outer, inner = RING_GEOMETRY[shape]
        normals, c = _regular_polygon_normals(sides), math.cos(math.pi / sides)
        for e in np.arange(0.0, 0.006, 0.0001):
            for a in np.linspace(0, 2 * math.pi, 72, endpoint=False):
                p = np.array([0.0, d]) + e * np.array([math.cos(a), math.sin(a)])
                proj = normals @ p
                if not (np.all(proj <= outer * c) and np.any(proj >= inner * c)):
                    return e
        return 0.006

    mid = {k: (o + i) / 2 for k, (_, o, i) in RING_GEOMETRY.items()}
    assert robust_grip_radius("hex") == pytest.approx(mid["hex"])            # the hexagon's mid-wall already
    assert room("tri", robust_grip_radius("tri")) >= 0.0018 >= room("tri", mid["tri"]) + 0.0003   # 1.9 vs 1.4 mm
    for shape in RING_GEOMETRY:                                                # no radius does better
        best = room(shape, robust_grip_radius(shape))
        assert all(room(shape, d) <= best + 0.0002 for d in np.linspace(mid[shape] - 0.003, mid[shape] + 0.002, 11))
    # the executor grips there; the operator model (its own hands) keeps the mid-wall
    ex, _ = _executor()
    _, _, grip = ex._grip(np.zeros(3), np.eye(3), "tri", np.array([0.0, 1.0, 0.0]), on_board=True)
    assert np.linalg.norm(grip[:2]) == pytest.approx(robust_grip_radius("tri"))
    _, _, grip = ring_grip(np.zeros(3), np.eye(3), "tri", np.array([0.0, 1.0, 0.0]), elevation=1.0, grip_depth=0.004)
    assert np.linalg.norm(grip[:2]) == pytest.approx(mid["tri"])


def test_grip_depths_on_the_board_after_a_miss_and_in_the_air():
    ex, _ = _executor()
    centre, toward = np.array([0.2, 0.0, 0.006]), np.array([-1.0, 0.0, 0.0])
    top = centre[2] + ex.cfg.peg_height / 2

    def grip_z(**kw):
        return ex._grip(centre, np.eye(3), "hex", toward, **kw)[2][2]

    assert grip_z(on_board=True) == pytest.approx(top - ex.cfg.grip_below_top)
    assert grip_z() == pytest.approx(top - ex.cfg.handover_below_top)            # a ring held in the air
    ex.missed_at.append(centre + np.array([0.01, 0.0, 0.0]))                     # a lift left a ring here
    assert grip_z(on_board=True) == pytest.approx(top - ex.cfg.grip_below_top - ex.cfg.deeper_after_miss_m)
    assert grip_z() == pytest.approx(top - ex.cfg.handover_below_top)            # the air's depth is its own
    # the jaw tips stay within the ring's height in the air (7.8 mm down the shaft from the grip point)
    assert ex.cfg.handover_below_top + (13e-3 - ex.cfg.grip_depth) * math.sin(ex.cfg.elevation) <= ex.cfg.peg_height


def test_a_transfer_after_the_partners_plan_was_replaced_is_refused_not_raised():
    # the live recogniser's wrong labels: BRING_TOGETHER, then an APPROACH_PEG for the partner
    # (its plan replaced by a ring's), then TRANSFER: a KeyError once, a refusal now
    from pipeline.robot.executor import _Hold

    ex, _ = _executor()
    ex.hold[0] = _Hold(track=3, offset=np.zeros(3), shape="hex", R_peg=np.eye(3))
    ex.order.executed(m.SurgemeLabel.BRING_TOGETHER)
    ex.plan[1] = {"track": 5, "toward": np.array([1.0, 0.0, 0.0]), "where": np.array([0.2, 0.0, 0.006])}
    out = ex.execute(_s(m.SurgemeLabel.TRANSFER, arm=0))
    assert out.status is m.Outcome.REFUSED and "hand-over approach was replaced" in out.reason


def test_a_tool_set_free_is_sent_on_to_its_next_start_without_waiting(monkeypatch):
    # after the hand-over the freed tool heads back toward the seat it picked from (not over
    # it: world 39175's ghost); after a drop toward the hand-over point; the executor does not
    # wait for either, and never parks a tool that holds a ring
    from pipeline.robot.executor import ExecutorConfig, _Hold

    ex, vision = _executor()
    ex.cfg = ExecutorConfig(handover_xy_board=(0.2, 0.0))     # the fake's board frame is the base's
    tips = {0: np.array([0.2, 0.0, 0.065]), 1: np.array([0.2, 0.02, 0.07])}
    commands = []
    ex.arm = types.SimpleNamespace(tool_reading=lambda k: (tips[k].copy(), 0.0, 0.4, False),
                                   command=lambda tool, **kw: commands.append((tool, kw)))
    monkeypatch.setattr(ex, "_move", lambda tool, tip, **_: tips.__setitem__(tool, np.asarray(tip, float)) or True)
    monkeypatch.setattr(ex, "_move_through", lambda tool, points, **_: ex._move(tool, points[-1]))
    monkeypatch.setattr(ex, "_jaw", lambda tool, angle: None)
    monkeypatch.setattr(ex, "_held_peg_seen", lambda *a, **k: True)
    seat = np.array([0.15, -0.06, 0.006])
    ex.hold[0] = _Hold(track=3, offset=np.array([0.0, 0.0, -0.002]), shape="hex", R_peg=np.eye(3), seat=seat)
    ex.plan[1] = {"pivot": np.array([0.2, 0.01, 0.067]), "az": 0.0}
    ex.order.executed(m.SurgemeLabel.BRING_TOGETHER)
    now = ex.rt.now
    assert ex.execute(_s(m.SurgemeLabel.TRANSFER, arm=0)).status is m.Outcome.SUCCESS
    assert 1 in ex.hold and 0 not in ex.hold
    (tool, kw), = [c for c in commands if "tip" in c[1]]
    meet = ex._handover_point()
    toward_seat = (seat[:2] - meet[:2]) / np.linalg.norm(seat[:2] - meet[:2])
    assert tool == 0 and kw["tip"] == pytest.approx([*(meet[:2] + ex.cfg.ready_gap_m * toward_seat), ex.cfg.safe_height])
    assert ex.rt.now == now                              # sent, not waited for

    # the drop: once the ring is seen seated, the free tool waits 4 cm short of the hand-over point
    commands.clear()
    monkeypatch.setattr(ex, "_seated_seen", lambda pole_xy, views=5, shape="hex": True)
    monkeypatch.setattr(ex, "_settle", lambda seconds: None)
    ex.plan[1] = {"pole": 9, "pole_xy": np.array([0.25, 0.05])}
    ex.order.executed(m.SurgemeLabel.APPROACH_POLE)
    out = ex.execute(_s(m.SurgemeLabel.DROP, arm=1, target=(0.25, 0.05, 0.04)))
    assert out.status is m.Outcome.SUCCESS and not ex.hold
    tool, kw = [c for c in commands if "tip" in c[1]][-1]
    assert tool == 1 and kw["tip"][2] == pytest.approx(meet[2] + ex.cfg.approach_height)
    assert np.linalg.norm(kw["tip"][:2] - meet[:2]) == pytest.approx(ex.cfg.ready_gap_m)
    assert np.dot(kw["tip"][:2] - meet[:2], tips[1][:2] - meet[:2]) > 0      # on its own side

    # a holding tool is never parked; nor any tool with parking off
    commands.clear()
    ex.hold[1] = _Hold(track=4, offset=np.zeros(3), shape="hex", R_peg=np.eye(3))
    ex._park(1, meet)
    ex.cfg = ExecutorConfig(handover_xy_board=(0.2, 0.0), park_free_tool=False)
    ex._park(0, meet)
    assert not [c for c in commands if "tip" in c[1]]


def test_a_move_through_a_corner_turns_it_without_stopping_and_stays_above_it():
    # the drop's rise out of the ring then back-off, the lift's rise then aside: on the world's
    # own arm (0.1 m/s, 1 m/s^2), turning the corner beats stopping at it, and the tool never
    # cuts lower than the blend radius under the corner (the open jaws stay clear of the ring)
    from synthetic.peg_world import PegWorld, WorldConfig

    world = PegWorld(world=WorldConfig(width=160, height=120))       # nothing is rendered
    try:
        world.reset(5, turbulence=0.0)
        ex, _ = _executor()
        path = []

        class Clock:                    # the world's clock, no camera
            tick_s = 0.02
            now = property(lambda self: world.time)

            def advance(self, dt):
                world.step(dt)
                path.append(world.tool_reading(0)[0])

        ex.arm, ex.rt = world, Clock()
        start = world.tool_reading(0)[0]
        corner, end = start + [0.0, 0.0, 0.02], start + [0.03, 0.0, 0.02]
        t0 = world.time
        assert ex._move(0, corner) and ex._move(0, end)
        stopping = world.time - t0
        assert ex._move(0, start)
        path.clear()
        t0 = world.time
        assert ex._move_through(0, [corner, end])
        turning = world.time - t0
    finally:
        world.close()
    assert np.linalg.norm(world.tool_reading(0)[0] - end) < 1e-4
    assert turning < stopping - 0.05, (turning, stopping)
    sideways = np.array([p for p in path if p[0] - start[0] > 1e-3])
    assert sideways[:, 2].min() >= corner[2] - ex.cfg.blend_m - 1e-4


def test_regrasps_turn_the_rings_yaw_one_way_then_the_other_and_keep_the_turn_that_held(monkeypatch):
    # world 39130 (parked over the seat): a triangle's pose 12-14 deg off in every view, three
    # grasps at the same vertex closed 2.6 mm beside its axis; a re-grasp at +12 deg held
    from vision.pose_store import StoredPose

    ex, vision = _executor()
    offsets, holds = [], iter([False, False, False, True])
    monkeypatch.setattr(ex, "_move_through", lambda *a, **k: True)
    monkeypatch.setattr(ex, "_take_hold", lambda tool: next(holds))
    monkeypatch.setattr(ex, "_grasp_once", lambda tool, yaw_offset=0.0, **k: offsets.append(yaw_offset) or True)
    ex.plan[0] = {"track": 7, "where": np.array([0.15, 0.05, 0.006]), "offset": np.zeros(3)}
    out = ex._lift(_s(m.SurgemeLabel.LIFT), 0.0)
    assert out.status is m.Outcome.SUCCESS and out.recoveries == 3
    # the first re-grasp as planned (world 39226: most misses are not the yaw's), then turned
    assert offsets == pytest.approx([0.0, ex.cfg.regrasp_yaw, -ex.cfg.regrasp_yaw])

    # the grasp plans on the turned ring, and the hold keeps that rotation (the hand-over's
    # partner grips the opposite vertex of the ring as the grasp that held saw it)
    ex, vision = _executor()
    monkeypatch.setattr(ex, "_move", lambda *a, **k: True)
    monkeypatch.setattr(ex, "_jaw", lambda *a, **k: None)
    pose = ObjectPose(category="peg", valid=True, position=np.array([0.2, 0.05, 0.006]), rotation=np.eye(3),
                      confidence=0.9, timestamp=ex.rt.now, shape="tri", track_id=7)
    ex.plan[0] = {"track": None, "where": pose.position.copy(), "toward": np.array([1.0, 0.0, 0.0]),
                  "seen": StoredPose(pose=pose, key=7, age=0.0, stale=False)}
    assert ex._grasp_once(0, yaw_offset=math.radians(12.0))
    R = ex.plan[0]["R"]
    assert math.degrees(math.atan2(R[1, 0], R[0, 0])) == pytest.approx(12.0) and R[2, 2] == pytest.approx(1.0)


def test_a_ring_dropped_at_the_hand_over_is_picked_up_by_the_partner_where_it_fell(monkeypatch):
    # the partner's jaws closed beside the wall (world 39210: its grip 10.9 mm from the centre):
    # the ring fell when the holder let go. The partner, free, picks it up off the board and
    # holds it as if it had taken it in the air; a ring seated on a pole is never taken for it
    from pipeline.robot.executor import ExecutorConfig, _Hold

    def setup():
        ex, vision = _executor(now=100.0)
        ex.cfg = ExecutorConfig(handover_xy_board=(0.2, 0.0))     # the fake's board frame is the base's
        tips = {0: np.array([0.2, 0.0, 0.065]), 1: np.array([0.21, 0.01, 0.067])}
        ex.arm = types.SimpleNamespace(tool_reading=lambda k: (tips[k].copy(), 0.0, 0.4, False),
                                       command=lambda tool, **kw: None)
        monkeypatch.setattr(ex, "_move", lambda tool, tip, **_: tips.__setitem__(tool, np.asarray(tip, float)) or True)
        monkeypatch.setattr(ex, "_jaw", lambda tool, angle: None)
        monkeypatch.setattr(ex, "_clear_sight", lambda *a, **k: False)
        ex.hold[0] = _Hold(track=3, offset=np.zeros(3), shape="hex", R_peg=np.eye(3), seat=np.array([0.15, -0.06, 0.006]))
        ex.plan[1] = {"pivot": tips[1].copy(), "az": 0.0}
        ex.order.executed(m.SurgemeLabel.BRING_TOGETHER)
        return ex, vision

    def ring(vision, k, xy, t):
        vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([*xy, 0.006]), rotation=np.eye(3),
                                       confidence=0.9, timestamp=t, shape="hex", track_id=k, height_source="depth"))

    ex, vision = setup()
    looks = iter([False, False, True])          # the two hand-over checks, then the pick-up's lift check
    monkeypatch.setattr(ex, "_held_peg_seen", lambda *a, **k: next(looks))
    grasps = []
    real_grasp = ex._grasp_once

    def grasp_once(tool, **kw):
        ring(vision, 8, (0.19, -0.03), ex.rt.now)       # fell 32 mm off, seen at rest once it landed
        grasps.append((tool, ex.plan[tool]["where"].copy()))
        return real_grasp(tool, **kw)
    monkeypatch.setattr(ex, "_grasp_once", grasp_once)
    ring(vision, 8, (0.19, -0.03), 100.5)                # the fallen ring, in a view after the fall
    monkeypatch.setattr(ex, "_settle", lambda s: None)
    monkeypatch.setattr(ex, "_dropped_ring", lambda where, views=4: vision.resting(vision.store.get(8)))
    out = ex.execute(_s(m.SurgemeLabel.TRANSFER, arm=0))
    assert out.status is m.Outcome.SUCCESS and out.recoveries == 1, out
    assert 1 in ex.hold and 0 not in ex.hold and ex.hold[1].track == 8
    assert [t for t, _ in grasps] == [1] and grasps[0][1][:2] == pytest.approx([0.19, -0.03])

    # the search itself: the nearest ring at rest on no pole within fall_radius_m of the
    # hand-over point, in a view taken after the fall
    ex, vision = setup()
    monkeypatch.setattr(ex, "_settle", lambda s: None)
    where = np.array([0.2, 0.0, 0.065])
    vision.store.update(ObjectPose(category="pole", valid=True, position=np.array([0.232, 0.0, 0.0175]),
                                   rotation=np.eye(3), confidence=0.9, timestamp=95.0, track_id=100))
    ring(vision, 1, (0.232, 0.001), 100.1)               # seated on the pole, 32 mm off: not it
    assert ex._dropped_ring(where) is None
    ring(vision, 2, (0.14, 0.0), 100.1)                  # loose, 60+ mm off: past fall_radius_m
    ring(vision, 2, (0.135, 0.0), 100.1)
    assert ex._dropped_ring(where) is None
    ring(vision, 3, (0.18, 0.02), 100.1)                 # loose, 28 mm off
    assert ex._dropped_ring(where).key == 3

    # nothing found: the hand-over fails "dropped", as before, the partner holding nothing
    ex, vision = setup()
    monkeypatch.setattr(ex, "_held_peg_seen", lambda *a, **k: False)
    monkeypatch.setattr(ex, "_dropped_ring", lambda where, views=4: None)
    out = ex.execute(_s(m.SurgemeLabel.TRANSFER, arm=0))
    assert out.status is m.Outcome.FAILED and out.failure == "dropped" and out.recoveries == 0 and not ex.hold


def test_a_ring_nearer_a_pole_than_a_ring_beside_it_can_lie_is_seated():
    # world 39289: a hexagon released 1.3 mm off the axis, seated, seen under the blood 7.8 mm
    # off; at a 6 mm tolerance it was "not seated", and the re-drop lifted it off its pole
    from pipeline.geometry import nearest_off_pole

    assert nearest_off_pole("tri") == pytest.approx(0.009375) and nearest_off_pole("hex") == pytest.approx(0.012026, abs=1e-6)
    ex, vision = _executor(now=100.0)
    pole = np.array([0.2, 0.0])

    def ring_at(off: float) -> None:
        vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([0.2 + off, 0.0, 0.006]),
                                       rotation=np.eye(3), confidence=0.9, timestamp=ex.rt.now, shape="hex",
                                       track_id=1, height_source="depth"))

    ring_at(0.0078)
    assert ex._seated_seen(pole, views=1, shape="hex")          # under 12.0 - 2 mm
    ring_at(0.0078)
    assert not ex._seated_seen(pole, views=1, shape="tri")      # a triangle beside it can lie 9.4 mm off
    ring_at(0.0050)
    assert ex._seated_seen(pole, views=1, shape="tri")
    ring_at(0.0105)
    assert not ex._seated_seen(pole, views=1, shape="hex")      # within the margin of a ring beside it
    # world 39379: a seated triangle seen only in poor views (0.02, no depth); no ring to grasp
    # (VisionService.fair), but the ring the drop expects there
    vision.store.update(ObjectPose(category="peg", valid=True, position=np.array([0.2 + 0.005, 0.0, 0.006]),
                                   rotation=np.eye(3), confidence=0.02, timestamp=ex.rt.now, shape="tri",
                                   track_id=1, height_source="prior"))
    assert vision.nearest("peg", np.array([0.2, 0.0, 0.006]), resting=True) is None
    assert ex._seated_seen(pole, views=1, shape="tri")


def test_the_robot_side_is_assembled_one_way_for_every_command():
    """``world_and_vision``: the shipped models on the world's clock, the truth for diagnosis, a
    named error for an unknown perception."""
    from pipeline.robot.assemble import world_and_vision
    from pipeline.robot.truth_vision import TruthVision
    from pipeline.robot.vision_service import VisionConfig

    with pytest.raises(ValueError, match="perception must be one of"):
        world_and_vision("lidar")
    world, vision = world_and_vision("truth", config=VisionConfig(max_pose_age_s=4.0))
    try:
        assert isinstance(vision, TruthVision) and vision.config.max_pose_age_s == 4.0
        world.reset(3, turbulence=0.0)
        world.step(0.25)
        assert vision._clock() == pytest.approx(world.time) and world.time > 0
    finally:
        world.close()
    world, vision = world_and_vision()
    try:
        assert type(vision) is VisionService and vision.detector is not None and vision.segmenter is not None
        assert vision.detector.task == "peg"
    finally:
        world.close()
