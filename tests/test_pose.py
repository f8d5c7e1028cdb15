"""Pose estimation: contract, symmetry handling, the store, and accuracy on rendered frames."""

from __future__ import annotations

import json
import math
import sys

import cv2
import numpy as np
import pytest

from calibration.camera import CameraError, PinholeCamera
from calibration.frame import RGBDFrame
from common.config import ConfigError
from vision.pose_store import PoseStore
from vision.pose import (ObjectPose, PoseEstimator, PoseInputError, load_config, wrap_yaw,
                         yaw_error)

SIZE = (320, 240)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """4 frames at 320x240, turbulence 0.5, every frame in the test split."""
    from synthetic.generate import GenerateRequest, generate

    out = tmp_path_factory.mktemp("pose") / "ds"
    generate(GenerateRequest(out=out, frames=4, seed=9100, size=SIZE, turbulence=(0.5, 0.5), split="test",
                             progress=False))
    return out


@pytest.fixture(scope="module")
def tool_scenes(tmp_path_factory):
    """4 frames at 640x480, turbulence 0.5: a tool's shaft is a few pixels wide at 320x240, and
    the sensor's edge dropout leaves too few depth points on it in most views there."""
    from synthetic.generate import GenerateRequest, generate

    out = tmp_path_factory.mktemp("pose_tools") / "ds"
    generate(GenerateRequest(out=out, frames=4, seed=9100, size=(640, 480), turbulence=(0.5, 0.5), split="test",
                             progress=False))
    return out


def load(root, name):
    meta = json.loads((root / "poses" / "test" / f"{name}.json").read_text())
    depth = cv2.imread(str(root / "depth" / "test" / f"{name}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
    ids = cv2.imread(str(root / "masks" / "test" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
    return meta, PinholeCamera.from_dict(meta["camera"]), np.asarray(meta["T_world_cam"]), depth, ids


@pytest.fixture(scope="module")
def estimator():
    return PoseEstimator()


def test_rendered_pegs_and_poles_within_goal(scenes, estimator):
    errs, yaws, poles = [], [], []
    for k in range(4):
        meta, cam, T, depth, ids = load(scenes, f"{k:06d}")
        for o in meta["objects"]:
            if not o["annotated"] or o["category"] == "tool":
                continue
            m = ids == o["instance_id"]
            pose = estimator.estimate(m, depth, cam, T, category=o["category"], occluders=(ids > 0) & (ids < 65534) & ~m)
            assert pose.valid, pose.reason
            Tg = np.asarray(o["T_world_obj"])
            e = np.linalg.norm(pose.position - Tg[:3, 3]) * 1000
            if o["category"] == "peg":
                errs.append(e)
                yaws.append(math.degrees(yaw_error(pose.yaw, math.atan2(Tg[1, 0], Tg[0, 0]), o["symmetry"])))
                assert pose.symmetry == o["symmetry"] and pose.shape == o["shape"]
                assert 0 <= pose.yaw < 2 * math.pi / pose.symmetry
            else:
                poles.append(e)
            assert 0 < pose.confidence <= 1 and pose.mask_pixels == m.sum()
    assert len(errs) >= 15
    # goals at turbulence 0.5: median <= 2 mm, p95 <= 5 mm (here at half resolution)
    assert np.median(errs) <= 2.0 and np.percentile(errs, 95) <= 5.0, errs
    assert np.median(yaws) <= 3.0
    assert np.median(poles) <= 2.0


def test_tool_pose_is_near_the_pivot(tool_scenes, estimator):
    seen = 0
    for k in range(4):
        meta, cam, T, depth, ids = load(tool_scenes, f"{k:06d}")
        for o in meta["objects"]:
            if o["category"] != "tool":
                continue
            pose = estimator.estimate(ids == o["instance_id"], depth, cam, T, category="tool")
            if not pose.valid:  # small or foreshortened tool views: flagged, never a number
                assert pose.reason and np.isnan(pose.position).all()
                continue
            Tg = np.asarray(o["T_world_obj"])
            axis_err = math.degrees(math.acos(np.clip(pose.rotation[:, 2] @ Tg[:3, 2], -1, 1)))
            # short clouds (elongation 2-3, confidence <= 0.5x) are allowed a larger axis error
            assert axis_err < (10.0 if pose.confidence > 0.5 else 15.0)
            assert np.linalg.norm(pose.position - Tg[:3, 3]) < 0.03
            assert pose.tip is not None and pose.tip[2] < pose.position[2]
            seen += 1
    assert seen >= 3


def test_bad_input_is_an_error_or_an_invalid_pose(estimator):
    cam = PinholeCamera.from_fovy(42.0, 320, 240)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down from 0.4 m
    T[2, 3] = 0.4
    depth = np.full((240, 320), 0.388, np.float32)  # a hex peg's top face seated on the board
    ang = np.pi / 2 + np.arange(6) * np.pi / 3
    def polygon(r):
        pts = np.stack([r * np.cos(ang), r * np.sin(ang), np.full(6, 0.012)], axis=1)
        uv = cam.project((pts - T[:3, 3]) @ T[:3, :3])
        return np.round(uv * 16).astype(np.int32)
    mask = np.zeros((240, 320), np.uint8)
    cv2.fillPoly(mask, [polygon(0.011)], 1, cv2.LINE_8, 4)
    cv2.fillPoly(mask, [polygon(0.005)], 0, cv2.LINE_8, 4)
    mask = mask.astype(bool)
    empty = estimator.estimate(np.zeros_like(mask), depth, cam, T, category="peg")
    assert not empty.valid and empty.reason == "empty mask" and np.isnan(empty.position).all()
    with pytest.raises(PoseInputError, match="mask is"):
        estimator.estimate(mask[:-1], depth, cam, T, category="peg")
    with pytest.raises(PoseInputError, match="depth is"):
        estimator.estimate(mask, depth[:, :-1], cam, T, category="peg")
    with pytest.raises(PoseInputError, match="float metres"):
        estimator.estimate(mask, (depth * 1000).astype(np.uint16), cam, T, category="peg")
    with pytest.raises(PoseInputError, match="category"):
        estimator.estimate(mask, depth, cam, T, category="ring")
    with pytest.raises(PoseInputError, match="T_world_cam"):
        estimator.estimate(mask, depth, cam, np.full((4, 4), np.nan), category="peg")
    # no depth at all in the mask: a peg falls back to the seated-height prior, flagged and
    # less confident; without the prior, or for a tool, the pose is invalid
    dead = np.zeros_like(depth)
    prior = estimator.estimate(mask, dead, cam, T, category="peg")
    with_depth = estimator.estimate(mask, depth, cam, T, category="peg")
    assert prior.valid and prior.height_source == "prior" and prior.point_count == 0
    assert with_depth.height_source == "board" and prior.confidence < with_depth.confidence
    assert np.linalg.norm(with_depth.position - [0, 0, 0.006]) < 0.001 and with_depth.confidence > 0.3
    assert yaw_error(with_depth.yaw, 0.0, 6) < math.radians(3)
    strict = PoseEstimator(load_config(use_board_prior=False))
    none = strict.estimate(mask, dead, cam, T, category="peg")
    assert not none.valid and "no usable depth" in none.reason
    tool = estimator.estimate(mask, dead, cam, T, category="tool")
    assert not tool.valid and "valid depth points" in tool.reason
    tiny = np.zeros_like(mask)
    tiny[5, 5] = True
    assert "min_mask_pixels" in estimator.estimate(tiny, depth, cam, T, category="pole").reason


def test_fitted_axis_depends_on_its_points_only(estimator):
    """axis "fit" (a RANSAC plane): the same top-face points give the same axis, whatever was
    fitted before (open3d's segment_plane, seeded or not, gave another plane from call to call:
    its threads share one process-wide generator)."""
    rng = np.random.default_rng(5)
    top = np.column_stack([rng.normal(0, 0.01, (300, 2)), 0.012 + rng.normal(0, 0.0008, 300)])
    first = estimator._fit_axis(top, 0.012)
    estimator._fit_axis(top[::-1] + [0.0, 0.0, 0.0001], 0.012)
    assert np.array_equal(estimator._fit_axis(top, 0.012), first)
    assert first[:, 2] @ [0.0, 0.0, 1.0] > 0.99          # a level top face: the axis stays near world z


def test_camera_file_that_does_not_parse(tmp_path):
    bad = tmp_path / "camera.json"
    bad.write_text("{\"fx\": 500")
    with pytest.raises(CameraError, match="cannot read"):
        PinholeCamera.load_json(bad)
    bad.write_text(json.dumps({"fx": 500, "fy": 500, "cx": 10}))
    with pytest.raises(CameraError, match="missing"):
        PinholeCamera.load_json(bad)


def test_yaw_symmetry_helpers():
    step = 2 * math.pi / 6
    assert yaw_error(0.01, step - 0.01, 6) == pytest.approx(0.02)
    assert yaw_error(0.3, 0.3 + 5 * step, 6) == pytest.approx(0.0, abs=1e-9)
    assert yaw_error(0.0, 2 * math.pi / 3, 3) == pytest.approx(0.0, abs=1e-9)
    assert wrap_yaw(-0.1, 3) == pytest.approx(2 * math.pi / 3 - 0.1)
    assert math.isnan(wrap_yaw(1.0, 0)) and math.isnan(yaw_error(1.0, 2.0, 0))


def test_config_is_strict(tmp_path):
    bad = tmp_path / "pose.yaml"
    bad.write_text("fill:\n  kernal: 5\n")
    with pytest.raises(ConfigError, match="kernel"):
        load_config(bad)
    with pytest.raises(ConfigError, match="axis"):
        load_config(axis="sideways")
    assert load_config().fill.kernel == 7


def test_estimate_frame_uses_other_masks_as_occluders(scenes, estimator):
    meta, cam, T, depth, ids = load(scenes, "000000")
    objs = [o for o in meta["objects"] if o["annotated"] and o["category"] != "tool"][:4]
    masks = np.stack([ids == o["instance_id"] for o in objs])
    frame = RGBDFrame(rgb=np.zeros((SIZE[1], SIZE[0], 3), np.uint8), depth=depth, camera=cam, T_world_cam=T,
                      timestamp=12.5)
    poses = estimator.estimate_frame(frame, masks, [o["category"] for o in objs], track_ids=[7, 8, 9, 10])
    assert [p.track_id for p in poses] == [7, 8, 9, 10] and all(p.timestamp == 12.5 for p in poses)
    for p, o in zip(poses, objs):
        assert p.valid and np.linalg.norm(p.position - np.asarray(o["T_world_obj"])[:3, 3]) < 0.005


def test_store_remembers_peg_shapes_for_the_next_frame(scenes, estimator):
    meta, cam, T, depth, ids = load(scenes, "000000")
    objs = [o for o in meta["objects"] if o["annotated"] and o["category"] in ("peg", "pole")][:5]
    masks = np.stack([ids == o["instance_id"] for o in objs])
    frame = RGBDFrame(rgb=np.zeros((SIZE[1], SIZE[0], 3), np.uint8), depth=depth, camera=cam, T_world_cam=T)
    cats, tids = [o["category"] for o in objs], list(range(1, len(objs) + 1))
    store = PoseStore()
    assert store.shapes(tids) == [None] * len(tids)
    first = estimator.estimate_frame(frame, masks, cats, track_ids=tids)
    store.update_many(first)
    shapes = store.shapes(tids)
    assert shapes == [o.get("shape") if o["category"] == "peg" else None for o in objs] and any(shapes)
    again = estimator.estimate_frame(frame, masks, cats, track_ids=tids, shapes=shapes)
    for a, b in zip(first, again):
        assert a.shape == b.shape and np.allclose(a.position, b.position, atol=2e-4)


def test_store_latest_pose_confidence_and_age():
    now = [100.0]
    store = PoseStore(max_age=1.0, clock=lambda: now[0])

    def pose(t, conf, cat="peg", tid=None, valid=True):
        return ObjectPose(category=cat, valid=valid, position=np.array([t, 0, 0]), rotation=np.eye(3),
                          confidence=conf, timestamp=t, track_id=tid)

    assert store.get(3) is None and store.best("peg") is None
    assert store.update(pose(99.5, 0.8, tid=3))
    assert store.update(pose(99.0, 0.9, tid=4))
    assert not store.update(pose(99.9, 0.0, tid=3, valid=False)) and store.rejected == 1
    assert not store.update(pose(99.2, 0.7, tid=3))                     # older than what is stored
    got = store.get(3)
    assert got.pose.timestamp == 99.5 and got.age == pytest.approx(0.5) and not got.stale
    assert store.best("peg").key == 4                                    # most confident fresh one
    now[0] = 100.2
    assert store.best("peg").key == 3                                    # id 4 is now stale
    now[0] = 105.0
    assert store.best("peg") is None and store.best("peg", include_stale=True).key == 3
    assert store.get(3).stale
    store.update(pose(104.9, 0.6, cat="tool"))                           # no track id: kept per class
    assert store.best("tool").confidence == 0.6
    with pytest.raises(ValueError):
        store.best("ring")
    store.forget(3)
    assert store.get(3) is None


def test_eval_pose_cli(scenes, tmp_path, capsys):
    from pipeline.cli.main import main

    out = tmp_path / "pose.json"
    assert main(["eval", "pose", "--data", str(scenes), "--json", str(out), "--max-frames", "2"]) == 0
    text = capsys.readouterr().out
    assert "peg turb 0.5" in text and "median mm" in text
    res = json.loads(out.read_text())
    for key in ("median_mm", "p95_mm", "yaw_median_deg", "failures", "levels"):
        assert key in res
    assert res["levels"]["0.5"]["n"] > 0 and res["frames"] == 2
    assert (tmp_path / "pose.png").stat().st_size > 1000
    assert main(["eval", "pose", "--data", str(tmp_path / "nope")]) == 2


def test_eval_pred_masks_path(scenes, monkeypatch):
    """The --masks pred path against the segmenter interface (a stand-in returning GT masks)."""
    from evaluation.pose_metrics import PoseEvalError, evaluate_pose

    class Fake:
        def __init__(self):
            self.calls = 0

        def predict(self, rgb):
            self.calls += 1
            name = f"{self.calls - 1:06d}"
            meta, _, _, _, ids = load(scenes, name)
            objs = [o for o in meta["objects"] if o["annotated"]][1:]         # one object missed
            cls = {"peg": 0, "pole": 1, "tool": 2}

            class R:
                masks = np.stack([ids == o["instance_id"] for o in objs])
                classes = np.array([cls[o["category"]] for o in objs])
                scores = np.ones(len(objs))
                boxes = np.zeros((len(objs), 4))
            return R

    res = evaluate_pose(scenes, masks="pred", segmenter=Fake(), max_frames=2)
    assert res.summary["categories"]["peg"]["unmatched"] + res.summary["categories"]["pole"]["unmatched"] + \
        res.summary["categories"].get("tool", {}).get("unmatched", 0) == 2
    assert res.summary["median_mm"] < 2.0
    monkeypatch.setitem(sys.modules, "vision.segmenter", None)
    with pytest.raises(PoseEvalError, match="segmenter"):
        evaluate_pose(scenes, masks="pred", max_frames=1)


def _rendered_cylinders(cam, T, tip, axis, radius, spans):
    """Depth (H, W) float32 of capped-free cylinders of ``radius`` along ``axis`` (world, unit)
    from ``tip`` + s0 * axis to ``tip`` + s1 * axis for each (s0, s1) of ``spans``, over a board
    at z = 0; and per pixel the hit's distance along ``axis`` from ``tip`` (NaN: the board)."""
    ys, xs = np.mgrid[0:cam.height, 0:cam.width]
    rays = cam.normalized_rays(np.stack([xs, ys], axis=-1).astype(float))
    r = np.concatenate([rays, np.ones(rays.shape[:2] + (1,))], axis=-1)        # camera frame, z = 1
    R, t = T[:3, :3], T[:3, 3]
    board = (0.0 - t[2]) / (r @ R.T)[..., 2]                                     # depth to z = 0
    depth, along = board.copy(), np.full(board.shape, np.nan)
    d = R.T @ axis
    for s0, s1 in spans:
        a_cam = R.T @ (tip + s0 * axis - t)
        w = -a_cam
        rp = r - (r @ d)[..., None] * d
        wp = w - (w @ d) * d
        a, b, c = (rp * rp).sum(-1), 2 * (rp @ wp), wp @ wp - radius ** 2
        disc = b * b - 4 * a * c
        hit_t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 1e3)   # a miss: far away
        s = (w + hit_t[..., None] * r) @ d
        ok = (disc >= 0) & (s >= 0) & (s <= s1 - s0) & (hit_t < depth)
        depth = np.where(ok, hit_t, depth)
        along = np.where(ok, s + s0, along)
    return depth.astype(np.float32), along


def test_a_tool_tip_is_followed_along_the_shaft_past_a_short_mask(estimator):
    # A tool over the board, its mask stopping 9 mm short of the jaws' end (a dark tool over
    # dark blood, world 39971): read from the mask, the tip is 9 mm up the shaft; followed
    # along the axis in the depth, it is where the full mask puts it. A ring-like piece 4 mm
    # past the tip (a gap over tool.tip_search_gap) is not taken for the tool.
    cam = PinholeCamera.from_fovy(42.0, 640, 480)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 0.4
    tip = np.array([0.0, 0.0, 0.05])
    axis = np.array([math.cos(math.radians(45)), 0.0, math.sin(math.radians(45))])
    depth, along = _rendered_cylinders(cam, T, tip, axis, 0.0035, [(0.0, 0.08), (-0.008, -0.004)])
    full = np.nan_to_num(along, nan=-1) >= 0
    short = np.nan_to_num(along, nan=-1) >= 0.009
    whole = estimator.estimate(full, depth, cam, T, category="tool")
    cut = estimator.estimate(short, depth, cam, T, category="tool")
    followed = estimator.estimate(short, depth, cam, T, category="tool", tip_beyond_mask=True)
    assert whole.valid and cut.valid and followed.valid
    assert np.linalg.norm(whole.tip - tip) < 0.0025, whole.tip
    assert (cut.tip - whole.tip) @ axis > 0.007
    assert np.linalg.norm(followed.tip - whole.tip) < 0.001, (followed.tip, whole.tip)
    assert np.linalg.norm(followed.position - whole.position) < 0.001
    # the full mask followed further finds nothing past the tip but the piece beyond the gap
    again = estimator.estimate(full, depth, cam, T, category="tool", tip_beyond_mask=True)
    assert np.linalg.norm(again.tip - whole.tip) < 0.0005
