"""The robot's eyes: RGB-D frames in, tracked object poses in the robot base frame out.

Per processed frame: detector -> false-positive filters -> tracker (SORT + presence) -> masks
(the segmenter's mask head on each tracked detection's box, on the detector's own feature
maps: one pass of those layers per frame) -> pose per tracked peg, pole
and tool -> a :class:`~vision.pose_store.PoseStore` keyed by track id, in the base frame. The
service processes the newest frame it is given and never queues: a frame offered while the
last one is still "being computed" on the world clock is dropped (see ``pipeline/robot/run.py``).

Frames: where a frame comes from (the renderer's ``T_world_cam``) is never read. Two estimates
replace it: ``T_cam_board``, the board plane (z = 0, z up) fitted to the tops of the seated pegs
and poles in depth (their heights are known object dimensions, like the pose models'), and
``T_base_cam``, from the hand-eye calibration. The pose estimator runs in the board frame (its
models assume the board at z = 0); results are turned into the base frame with
``T_base_cam @ T_cam_board``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from calibration.frame import RGBDFrame
from calibration.transforms import invert, make_transform
from common.classes import CATEGORIES
from pipeline.link import messages as m
from vision.detections import Detections
from vision.pose import ObjectPose
from vision.pose_store import PoseStore, StoredPose
from vision.segmenter import MASK_SOURCES

CLASS_PEG, CLASS_POLE, CLASS_TOOL = 0, 1, 2
#: The service's tracker (``tracking.sort.SortConfig`` fields over sort.yaml's; see VisionService).
ROBOT_TRACKER = dict(min_hits=2, presence_window=4, presence_min=2, max_age=4, presence_rule="count",
                     report_box="filter", coast_report=4)
LAYOUT_ID = 1000        # track ids of the fitted pole layout's poles (1000 + pole index)


class VisionError(RuntimeError):
    """The vision cannot give what was asked (no board plane, no calibration); the message says why."""


@dataclass(frozen=True)
class VisionConfig:
    # A pose older than this is stale for the executor. The service publishes a frame every
    # ~0.5-0.9 s and a ring under turbulent blood gets no valid pose in some of them; 2 s left
    # seated rings "unseen" in ~1 of 6 grasps on held-out seeds. Rings move only when grasped.
    max_pose_age_s: float = 5.0
    static_max_age_s: float = 30.0   # ... except poles, which do not move (and hide behind the tools)
    # ... and rings at rest on the board that no tool has touched since: a seated ring under
    # turbulent blood goes unseen for tens of seconds, but only a tool can move it, and the
    # robot knows where its tools went (``disturb``)
    undisturbed_max_age_s: float = 600.0
    # ... if that last sighting was a fair one: a pose this poorly supported (mask pixels, fit
    # residual, detector score) is no ring left where it was. World 39360 (fresh run, transfer
    # 5): a pole's top fitted as a ring "seated" 17 mm up it, confidence 0.00, kept for 27 s,
    # took the last free target pole. Over four probed worlds every pose kept this way was such
    # a ghost (0.0004-0.03); the real rings at rest read 0.11-0.91 (1st percentile 0.6). The
    # same floor rules poorer rings out of grasps and pole occupancy (``fair``)
    rest_min_confidence: float = 0.1
    rest_height_tolerance_m: float = 0.003   # ring centre this close to its resting height
    rest_tilt_deg: float = 10.0
    seated_axis_m: float = 0.006             # a flat ring centre this close to a pole's axis is on the pole
    duplicate_m: float = 0.008               # two rings' centres are 22 mm apart or more (side by side)
    submerged_max_m: float = 0.025           # blood over a seated ring reads up to this much above its top
    disturb_radius_m: float = 0.02           # a grasp or drop may move what lies this close (poles 32+ mm apart)
    # a seat a tool lifted its ring from, or a pole with no ring when the pole layout was placed,
    # stays empty until a tool acts there (a release, a fall): a ring seen on it since is
    # believed only on a sighting this good. World 39580 (lift probe, transfer 5): an empty
    # source pole, its ring taken 30 s before, seen as a ring at rest 4 mm off its axis,
    # confidence 0.26; the script took it for the last ring to move, nearer the tool than the
    # real one (0.84), and the grasp closed on nothing. Real rings at rest read 0.6 or more in 99
    # of 100 views kept (rest_min_confidence's probe)
    emptied_seat_min_confidence: float = 0.5
    # A ring at rest is the same ring frame after frame: its pose is fused over its last
    # ``rest_fuse_views`` resting poses taken since a tool last acted there (median centre, the
    # shape most of them saw, the yaw of the view nearest the others), leaving out views more
    # than ``rest_fuse_m`` from this frame's (another ring on the same track id: rings' centres
    # are 22 mm apart or more). One frame's fit under turbulent blood is now and then a few mm
    # off or takes a hexagon for a triangle; the grasp-time centre is the held ring's offset,
    # so its error is the drop's (seed 38520: a 2.5 mm pose at the grasp, the ring misplaced)
    rest_fuse_views: int = 5
    rest_fuse_m: float = 0.008
    # views that saw less than this share of the best view's depth points, or of its mask
    # pixels, are left out of the fusion: a ring half hidden (a tool over it) fits off-centre,
    # and three such views outvoted two whole ones at seed 38613 (7.8 mm off vs 1.2 mm; the
    # grasp closed beside the wall). The mask too, since the depth points count filled depth
    # where the raw readings are few: world 40315 (forty-second session), a ring seated on its
    # pole with the partner's resting shaft across two thirds of it (its mask 250 px against
    # 600 whole), two readings filled to 210 "points" against the whole views' 130-160; that
    # view's fit flipped 8.3 mm and 40 deg off, replaced the fused pose, the resync put the ring
    # beside its pole, and its needless second transfer dropped it
    rest_fuse_min_share: float = 0.5
    # A ring's fused resting pose stands against a weaker view of its track (no depth, or less
    # than ``rest_fuse_min_share`` of the fused views' depth points or mask pixels) within this
    # distance, while no tool has acted there: such a view, taken with the jaws hovering over
    # the ring, publishes the fused pose again at its time instead, or nothing without depth
    # (seed 38764: five views of 26-35 points, 8-12 mm off, replaced a pose fused from views of
    # 157-185 points, 1 mm off; the grasp closed beside the wall, the drop missed by 11 mm)
    half_seen_m: float = 0.015
    # The FLS kit's six rings are one kind (the world draws one shape per board, as the kit
    # has): once ``board_shape_min_views`` resting views are in and one shape has
    # ``board_shape_share`` of them, a ring's fusion takes its views of that shape when it has
    # any (seed 38655: a triangle seen as a hexagon in 3 of 5 views was gripped as a hexagon and
    # dropped at the hand-over). 0 views: each ring on its own views only
    board_shape_min_views: int = 30
    board_shape_share: float = 0.7
    # "boxes": the segmenter's mask head run on the detector's boxes (every box gets a mask; the
    # RPN and box head are skipped: 0.53-0.63x the segmenter's time, the same mask IoU with the
    # truth, 0.763 vs 0.756 on 446 detections of 24 fresh frames at turbulence 1,
    # benchmarks/bench_masks.py); "instances": Mask
    # R-CNN's own instances, each paired with the detector box of best IoU (before session 11)
    masks: str = "boxes"
    mask_min_iou: float = 0.3        # "instances": detector box vs segmenter instance, same class
    # "boxes" masks from "detector": the detector's own feature maps of the frame (its ONNX twin
    # returns them) stand in for the segmenter's backbone, which is those very layers: one pass
    # of them per frame instead of two (when the segmenter's layers are the detector's, else
    # "segmenter" anyway); "segmenter": its own backbone pass at the frame's size
    mask_features: str = "detector"
    # A ring's mask redrawn by GrabCut in its box before the pose (``vision.mask_refine.
    # refine_by_grabcut``; the poles' and tools' masks of the frame are certain background):
    # "grabcut", or "none" (before the forty-first session). In some worlds' light the mask head
    # leaves out a band of every ring's top face on one side (world 40086: masks 25 % short, IoU
    # 0.64 with the truth, every ring 2.1 mm off one way with the true board plane; 0.4 mm after
    # the cut, 0.38 with the true masks: `python benchmarks/bench_ring_poses.py`)
    ring_mask_refine: str = "grabcut"
    # ... for rings on the board only: a mask whose depth readings' median lies higher above the
    # board than this is a ring in the air, in the jaws, and keeps the mask head's mask. There the
    # cut, with the jaws often undetected (so not background), took in the blood 8 cm below; the
    # pose's height came from the board, and S5 called the ring the partner held "not in its
    # jaws" (world 40262, transfer 1: 2 of 2 with the gate, 1 of 2 without)
    ring_refine_max_height_m: float = 0.03
    # ... and what the cut adds must lie no higher above the board than a ring's top plus this:
    # jaws hovering over a ring (often undetected, so not background) joined its mask, and the
    # pose took their height or moved toward them (world 40280, transfer 2: the grasp planned on a
    # pose 4.5 mm off, missed)
    ring_refine_added_margin_m: float = 0.005
    peg_top_m: float = 0.012         # known object heights above the board (the board config's)
    pole_top_m: float = 0.035
    # The pole layout's fit weighs a pole seen with a ring seated on it (a ring at rest within
    # seated_axis_m) this much against a free one: only its top shows over the ring, and its fit
    # is off by ~1 mm, one way (dev worlds 9647-9652, exact extrinsic: occupied poles (+1.07,
    # -0.26) mm, sd (0.96, 1.18); free ones (+0.13, -0.30), sd (0.21, 0.22)). Weighed alike they
    # dragged the whole layout, the free target poles too, ~0.5 mm: the lean every release
    # shared (fresh runs 39720/39740: the pole estimate (+0.50, +0.25) mm, the held ring's
    # (+0.11, -0.01)). The occupied poles still steady the layout's rotation.
    layout_occupied_weight: float = 0.1
    # What stands for a pole with a ring at rest on it in the layout's fit: "pole", its own fit
    # (weighed layout_occupied_weight, before the fortieth session); "ring", the ring's centre
    # (weighed layout_ring_weight): a ring on its pole lies around the axis, off it by the
    # seat's play either way, not one way. The occupied poles' own fits, 1-2 mm off one way,
    # turned the layout with their long lever: world 39965's was 0.74 deg off, 2.6 mm where
    # the rings sat, and the operator's replica seated them there. Fresh worlds 40040-40063
    # (`python benchmarks/bench_pole_layout.py --seeds 40040-40063 --variants default
    # layout_occupied_from=ring`): pole error mean 0.58 -> 0.47 mm, p95 1.28 -> 0.96, each
    # world's worst -0.24 mm (95 % -0.39 to -0.10; 20 of 24 better), the free poles unchanged
    # (0.49 -> 0.49). Weight 1 chosen on dev worlds 39960-39971 (0.1 / 0.3 / 1: p95 0.97 /
    # 0.99 / 0.81 mm; the pole fits' own 1.62)
    layout_occupied_from: str = "ring"
    layout_ring_weight: float = 1.0
    # A ring at rest within seated_axis_m of a pole that held a ring when the layout was placed
    # (the task's start: every ring seated on its source pole, on the axis), with no tool acting
    # there since (:meth:`disturb`), is centred on that layout pole: the layout, one rigid fit of
    # the board's design to twelve poles, is steadier than any one ring's views. Fresh worlds
    # 9776-9807 (`python benchmarks/bench_seat_prior.py --seeds 9776-9807`; rule chosen on
    # 9760-9775), 187 rings: centre error median 0.32 -> 0.25 mm, p95 0.81 -> 0.72, worst 4.88
    # -> 0.84, over 1 mm 7 -> 0. World 40442 (5 s, the forty-ninth session's failure): its fifth
    # grasp planned on views 2.5 mm off, the release missed the pole by 2.6 mm (the play is
    # 2.5), the ring fell on its side out of reach.
    seat_prior: bool = True
    min_plane_points: int = 6
    max_pole_bias_m: float = 0.006   # pole tops read this close to their height (a few mm low), or the fit is wrong
    # The board fit reads a ring's top outside the pole masks grown by this (px): a pole's mask
    # can miss its edge pixels, and the nearest 5 % of a ring's readings are then the pole's side
    # above it (world 39519: four of six ring tops read 1.0-2.9 mm high, the board plane 2.4 mm
    # high, every first grasp closed over the ring: 2 of 6 transfers). Board offset error at the
    # rings (`python benchmarks/bench_board_plane.py --seeds S --dilate 0,2`), 0 -> 2 px: dev
    # worlds 9573-9588 + 39519 + 39478, p95 |error| 1.51 -> 1.17 mm, worst 2.36 -> 1.25; fresh
    # worlds 9605-9636 (none contaminated), mean -0.24 -> -0.40 mm (lower: the safe side for a
    # grasp), p95 1.00 -> 1.00, worst 1.24 -> 1.26
    board_pole_dilate_px: int = 2
    pole_height_tolerance_m: float = 0.005
    tool_max_height_m: float = 0.15          # the working volume's top above the board (calibration stations 3-10 cm)
    # tool_sightings (the hand-eye sweep) follow the shaft in the depth past the mask's end to
    # the jaw tip (``PoseEstimator.estimate(tip_beyond_mask=)``): a mask stopping short of the
    # jaws read the pivot up to 9 mm up the shaft, and the calibration took the bias whole
    tip_beyond_mask: bool = True
    # A ring in the air (centre higher than a ring on a pole's top) is in a tool's jaws or it is
    # not there: the feedback reports one only this close to the tip of a tool that holds a
    # ring (the robot's own account, ``feedback_fields(holding=)``). At the start of worlds
    # 38804 and 38815, false "pegs" on the raised tools' jaws and shafts (69-96 mm above the
    # board) went to the operator, whose replica put them on the board under the tool; the
    # surgeon's first grasp went there, and the robot refused it every time (5 s delay: 39 and
    # 45 refusals, both trials timed out)
    held_ring_m: float = 0.03
    # A static object's mask and pose are not made again every frame: a tracked ring or pole
    # whose box has not moved since its last view made with no moving tool near it (IoU >=
    # ``reuse_min_iou`` with that view's box, the same class), with no moving tool's box within
    # ``reuse_tool_margin_px`` of it now, keeps that view's mask (for the others' occluders and
    # GrabCut's background) and what its pose published, seen again now (the executor waits for
    # a pose newer than its approach began), for up to ``reuse_static_frames``
    # frames (each track's fresh view due on its own frame, staggered by its id, so that the
    # work of a frame stays even). A tool is moving unless it is tracked and its box's IoU with
    # its box in the last frame is >= ``reuse_min_iou`` (a parked tool moves nothing). Tools
    # themselves, and anything a tool acts near (``disturb``), are seen afresh; rings every
    # frame until the board's ring shape vote stands (``board_ring_shape``). The mask head,
    # GrabCut and the pose are per-object work, ~80 % of the step with ~20 tracked objects of
    # which one or two move (docs/robot.md). 0: every object every frame (before the
    # fifty-second session). 4, not more: a fresh view every 5 frames is 3 s apart at the loop
    # cells' 0.6 s a frame, inside ``max_pose_age_s``; with 4, 68 % of the objects are reused
    # and the step is 1.8x faster (`python benchmarks/bench_robot_vision.py`; 8 gained little
    # more in a first version: 1.60x against 1.51x)
    reuse_static_frames: int = 4
    reuse_min_iou: float = 0.85
    reuse_tool_margin_px: float = 12.0

    def __post_init__(self) -> None:
        if self.masks not in MASK_SOURCES:
            raise ValueError(f"VisionConfig.masks must be 'boxes' or 'instances', got {self.masks!r}")
        if self.layout_occupied_from not in ("pole", "ring"):
            raise ValueError(f"VisionConfig.layout_occupied_from must be 'pole' or 'ring', got {self.layout_occupied_from!r}")
        if self.ring_mask_refine not in ("grabcut", "none"):
            raise ValueError(f"VisionConfig.ring_mask_refine must be 'grabcut' or 'none', got {self.ring_mask_refine!r}")
        if self.mask_features not in ("detector", "segmenter"):
            raise ValueError(f"VisionConfig.mask_features must be 'detector' or 'segmenter', got {self.mask_features!r}")
        if self.reuse_static_frames < 0:
            raise ValueError(f"VisionConfig.reuse_static_frames must be >= 0, got {self.reuse_static_frames}")
        if not 0.0 < self.reuse_min_iou <= 1.0:
            raise ValueError(f"VisionConfig.reuse_min_iou must be in (0, 1], got {self.reuse_min_iou}")


@dataclass
class Observation:
    """One processed frame: the tracked poses (base frame) and what it cost."""

    frame_time: float
    poses: list[ObjectPose]
    compute_s: float
    detections: int
    tracks: np.ndarray
    camera: object = None      # the frame's PinholeCamera
    # seconds of ``compute_s`` per stage, in order: detect, filters, track, masks (the mask
    # head), refine (GrabCut on the rings), pose (every tracked object's); they sum to it
    stages_s: dict[str, float] = field(default_factory=dict)
    # track ids whose mask and pose are their last fresh view's (``VisionConfig.
    # reuse_static_frames``), in ``poses`` with this frame's timestamp: :meth:`VisionService.
    # commit` publishes again what that view published, and fuses nothing new
    reused: frozenset = frozenset()


@dataclass
class _StaticView:
    """A tracked object's last view made with no moving tool near it (``VisionService._static``)."""

    box: np.ndarray                 # (4,) its detection box then, xyxy px
    cls: int
    mask: np.ndarray                # bool (H, W), after GrabCut where refined
    pose: ObjectPose | None         # board frame, before the track's score; None: no pose was made


@dataclass
class ToolSighting:
    """One tool detection with a valid pose (:meth:`VisionService.tool_sightings`)."""

    pivot: np.ndarray          # (3,) jaw pivot, camera frame, m
    centre_px: np.ndarray      # (2,) its detection box's centre, px
    score: float               # the detector's score


def _top_point(mask: np.ndarray, depth: np.ndarray, camera) -> np.ndarray | None:
    """Camera-frame (3,) point on an object's top face: the median of the nearest 5 % of its
    depth readings (the top faces the camera; a mask's edges and a hex ring's hole read the
    liquid behind, which a larger share would average in)."""
    ys, xs = np.nonzero(mask & (depth > 0))
    if len(xs) < 4:
        return None
    z = depth[ys, xs]
    near = z <= np.percentile(z, 5)
    pts = camera.backproject(np.stack([xs[near], ys[near]], axis=1).astype(np.float64), z[near].astype(np.float64))
    return np.median(pts, axis=0)


def _heights_at(where: np.ndarray, depth: np.ndarray, camera, T_board_cam: np.ndarray):
    """(rows, cols, heights): the pixels of bool (H, W) ``where`` that have a depth reading
    (``depth`` float32 (H, W) m, 0 = none) and each one's height (m) above the board
    (``T_board_cam`` the camera-to-board transform). Only those pixels are back-projected: the
    whole frame's would cost ~17 ms a processed frame."""
    ys, xs = np.nonzero(where & (depth > 0))
    pts = camera.backproject(np.stack([xs, ys], axis=1).astype(np.float64), depth[ys, xs])
    return ys, xs, pts @ T_board_cam[2, :3] + T_board_cam[2, 3]


def fit_board_plane(points_cam: np.ndarray, heights: np.ndarray, *, reference: np.ndarray | None = None,
                    outlier_m: float = 0.004, iterations: int = 8, return_bias: bool = False):
    """T_cam_board (4, 4) from camera-frame points at known heights above the board
    (with ``return_bias``: (T_cam_board, the non-reference points' height bias in metres)).

    Each point is moved down its height along the current normal onto the board and a plane is
    fitted to those by SVD (total least squares), the normal turned to face the camera. The
    offset comes from the ``reference`` points only (bool mask; default all); the others get one
    shared height bias of their own (thin pole tops read a few mm low in a stereo sensor's
    depth, and this fit measures by how much instead of assuming it). Points further than
    ``outlier_m`` from their expected height are dropped; repeated. The board frame: origin
    where the optical axis meets the plane, z the up normal, x along the camera's x projected
    onto the plane.

    Raises:
        VisionError: fewer than 3 points survive, or the plane is seen edge-on.
    """
    P, h = np.asarray(points_cam, float), np.asarray(heights, float)
    ref = np.ones(len(P), bool) if reference is None else np.asarray(reference, bool)
    # the board's objects stand within a few cm of it; a tool held above them is much nearer
    # the camera: start from the points near the median range only
    rng_ = np.linalg.norm(P, axis=1)
    keep = np.abs(rng_ - np.median(rng_)) < 0.06
    bias = 0.0
    n = np.linalg.svd(P[keep] - P[keep].mean(axis=0))[2][-1]
    n = -n if n[2] > 0 else n
    for _ in range(iterations):
        if keep.sum() < 3 or (keep & ref).sum() < 1:
            raise VisionError(f"only {int(keep.sum())} object tops agree on a board plane (need 3)")
        expected = h + np.where(ref, 0.0, bias)
        q = P[keep] - expected[keep, None] * n
        # the normal from each group centred on its own mean: the others' bias is a step
        # between the groups, which one plane through both would take for a tilt (the rings,
        # the reference, stand on one side of the board at the task's start: 1.1 deg for a
        # 3 mm pole bias, fortieth session), and a step between means has no say here
        groups = [g for g in (ref[keep], ~ref[keep]) if g.any()]
        n = np.linalg.svd(np.concatenate([q[g] - q[g].mean(axis=0) for g in groups]))[2][-1]
        if n[2] > 0:   # the board faces the camera: its up normal points back towards it (-z_cam)
            n = -n
        s_ = P @ n - h                     # = -d for reference points, -d + bias for the others
        d = -float(np.median(s_[keep & ref]))
        others = keep & ~ref
        bias = float(np.median(s_[others] + d)) if others.any() else 0.0
        resid = np.abs(P @ n + d - h - np.where(ref, 0.0, bias))
        new_keep = resid <= outlier_m
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    if abs(n[2]) < 0.2:
        raise VisionError("the fitted board plane is seen edge-on: the object tops found are not on a board")
    t = -d / n[2]  # optical axis (0, 0, t) meets the plane n.p + d = 0
    origin = np.array([0.0, 0.0, t])
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    T = make_transform(np.stack([x, y, n], axis=1), origin)
    return (T, bias) if return_bias else T


def board_plane_from_tops(points_cam: np.ndarray, is_peg: np.ndarray, *, peg_top_m: float = 0.012,
                          pole_top_m: float = 0.035, max_pole_bias_m: float = 0.006) -> np.ndarray:
    """T_cam_board (4, 4) from the top points (N, 3) (camera frame, m) of seated rings
    (``is_peg``) and poles.

    Rings under the blood read the liquid's surface, not their tops (higher, by up to ~2 cm):
    only rings whose tops sit at their height (within ``max_pole_bias_m``) above the plane of
    the pole tops (poles stand out of the blood) are the plane's reference; the poles' own small
    height bias (thin tops read a few mm low in depth) is then measured against them
    (:func:`fit_board_plane`).

    Raises:
        VisionError: fewer than 3 pole tops, no ring top at its height, or a pole bias above
            ``max_pole_bias_m`` (ring and pole tops disagree).
    """
    P, is_peg = np.asarray(points_cam, float), np.asarray(is_peg, bool)
    hs = np.where(is_peg, peg_top_m, pole_top_m)
    if (~is_peg).sum() < 3:
        raise VisionError(f"only {int((~is_peg).sum())} pole tops with depth (need 3) to fit the board plane")
    T_poles = fit_board_plane(P[~is_peg], hs[~is_peg])
    n, origin = T_poles[:3, 2], T_poles[:3, 3]
    dry = is_peg & (np.abs((P - origin) @ n - hs) <= max_pole_bias_m)
    if not dry.any():
        raise VisionError(f"none of {int(is_peg.sum())} ring tops reads its height above the poles' plane "
                          "(all under the blood?): no reference for the board plane")
    keep = ~is_peg | dry
    T, bias = fit_board_plane(P[keep], hs[keep], reference=dry[keep], return_bias=True)
    if abs(bias) > max_pole_bias_m:
        raise VisionError(f"the pole tops read {1000 * bias:+.1f} mm off their height above the ring tops' plane "
                          f"(bound {1000 * max_pole_bias_m:.0f} mm): ring tops and pole tops disagree")
    return T


class VisionService:
    """Detector, filters, tracker, segmenter masks and pose, in the robot base frame.

    Args:
        detector: ``vision.detector.Detector`` (``predict(rgb) -> (N, 6)``).
        segmenter: ``vision.segmenter.Segmenter`` (``predict(rgb)`` with masks).
        estimator: ``vision.pose.PoseEstimator``; default built from its config.
        tracker: ``tracking.sort.Sort``; default its config (presence on).
        filters: ``vision.filters.FilterConfig``; default its config.
        config: :class:`VisionConfig`.
        clock: () -> seconds on the world clock (pose ages).
    """

    def __init__(self, *, detector, segmenter, estimator=None, tracker=None, filters=None,
                 config: VisionConfig | None = None, clock=None) -> None:
        from tracking.sort import Sort
        from vision.filters import FilterConfig, RoiAccumulator
        from vision.pose import PoseEstimator

        self.detector, self.segmenter = detector, segmenter
        self.estimator = estimator or PoseEstimator()
        # The service sees ~2 frames/s of world time (its own compute is its latency), so a
        # tracker that confirms after 3 hits and presence 5 of 10 frames would hide a peg that
        # just moved for ~3 s: confirm after 2 hits, presence 2 of the last 4 frames (count
        # rule). Pinned here, not taken from sort.yaml: the robot's figures (docs/robot.md)
        # were measured with this tracker; the score rule of sort.yaml is not yet tried here.
        self.tracker = tracker or Sort(**ROBOT_TRACKER)
        self.filters = filters or FilterConfig.load()
        self._roi = RoiAccumulator(self.filters)
        self.config = config or VisionConfig()
        self._clock = clock or time.monotonic
        self.store = PoseStore(max_age=self.config.undisturbed_max_age_s, clock=self._clock)
        self.T_cam_board: np.ndarray | None = None
        self.T_base_cam: np.ndarray | None = None
        self.frames_processed = 0
        self.last: Observation | None = None
        self._disturbed: list[tuple[np.ndarray, float, float]] = []   # (base x-y, world time, radius m)
        self._emptied: list[tuple[np.ndarray, float]] = []             # (base x-y, world time): seats known empty
        self._clear: list[tuple[np.ndarray, float, float]] = []        # (base x-y, world time, radius m): no ring lies there
        self._at_rest: dict[int, ObjectPose] = {}                      # track id -> its fused pose at rest
        self._rest_views: dict[int, list[ObjectPose]] = {}             # track id -> its last resting poses
        self._shape_votes: Counter = Counter()                          # ring shape -> resting views that saw it
        self.pole_layout: np.ndarray | None = None     # (12, 3) pole centres, base frame (fit_pole_layout)
        self.frames_committed = 0
        self._pole_axes_cache: tuple | None = None     # ((clock, frames committed), (P, 2) axes)
        self._start_seats: tuple[np.ndarray, float] | None = None   # ((S, 3) layout poles with a ring, base; when)
        self._features_shared: bool | None = None      # decided on first use (_detect)
        self._static: dict[int, _StaticView] = {}      # track id -> its last view to reuse (reuse_static_frames)
        self._tool_boxes: dict[int, np.ndarray] = {}   # tool track id -> its (4,) box in the last frame
        self._published: dict[int, ObjectPose | None] = {}   # track id -> what its last fresh view published (commit)

    def reset(self) -> None:
        """Forget everything seen and calibrated (a new trial: the camera may have moved)."""
        from tracking.sort import Sort
        from vision.filters import RoiAccumulator

        self.tracker = Sort(self.tracker.config)
        self._roi = RoiAccumulator(self.filters)
        self.store = PoseStore(max_age=self.config.undisturbed_max_age_s, clock=self._clock)
        self.T_cam_board = self.T_base_cam = None
        self.last = None
        self.frames_processed = 0
        self._disturbed = []
        self._emptied = []
        self._clear = []
        self._at_rest = {}
        self._rest_views = {}
        self._shape_votes = Counter()
        self.pole_layout = None
        self.frames_committed = 0
        self._pole_axes_cache = None
        self._start_seats = None
        self._static = {}
        self._tool_boxes = {}
        self._published = {}

    # ---------------------------------------------------------------------------- calibration
    @property
    def T_base_board(self) -> np.ndarray:
        if self.T_cam_board is None or self.T_base_cam is None:
            raise VisionError("no board plane or no hand-eye calibration yet: call fit_board / set_extrinsics")
        return self.T_base_cam @ self.T_cam_board

    def set_extrinsics(self, T_base_cam: np.ndarray) -> None:
        """The calibrated camera pose in the robot base frame (hand-eye result)."""
        self.T_base_cam = np.asarray(T_base_cam, float)
        self._published = {}        # published in the old base frame

    def fit_board(self, frames: RGBDFrame | Sequence[RGBDFrame]) -> np.ndarray:
        """Estimate the board plane from the tops of the pegs and poles in ``frames`` (one
        frame or several of a still camera, their tops pooled); returns T_cam_board. Call with
        the pegs seated (the task's start).

        A thin pole's top reads a few mm low, by an amount that changes from frame to frame
        (and a ring's under the churning blood may not be dry in every frame): one frame's dozen
        tops set the plane's tilt to ~1 deg (world 40017: 1.6 deg, the plane 5 mm low at the
        rings), several frames' pooled tops average that out."""
        frames = [frames] if isinstance(frames, RGBDFrame) else list(frames)
        pts, hs = [], []
        for frame in frames:
            p, h = self._board_tops(frame)
            pts += p
            hs += h
        if len(pts) < self.config.min_plane_points:
            raise VisionError(f"only {len(pts)} peg/pole tops with depth (need {self.config.min_plane_points}) "
                              "to fit the board plane")
        self._static, self._published = {}, {}      # views kept in the old board frame
        self.T_cam_board = board_plane_from_tops(np.array(pts), np.array(hs) == self.config.peg_top_m,
                                                 peg_top_m=self.config.peg_top_m, pole_top_m=self.config.pole_top_m,
                                                 max_pole_bias_m=self.config.max_pole_bias_m)
        return self.T_cam_board

    def _board_tops(self, frame: RGBDFrame) -> tuple[list[np.ndarray], list[float]]:
        """The camera-frame (3,) top points of the rings and poles seen in ``frame`` and their
        known heights above the board (m)."""
        dets, feats = self._detect(frame.rgb)
        masks = self._masks(frame.rgb, dets, feats)
        # a seated ring's mask may take in the pole standing through its hole, whose top is
        # 23 mm nearer the camera than the ring's: a ring's top is read outside every pole mask
        poles = np.zeros(frame.depth.shape, bool)
        for cls, mask in zip(dets.classes, masks):
            if cls == CLASS_POLE and mask is not None:
                poles |= mask
        if self.config.board_pole_dilate_px > 0:
            import cv2

            k = 2 * self.config.board_pole_dilate_px + 1
            poles = cv2.dilate(poles.view(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        pts, hs = [], []
        for cls, mask in zip(dets.classes, masks):
            if cls not in (CLASS_PEG, CLASS_POLE) or mask is None:
                continue
            p = _top_point(mask & ~poles if cls == CLASS_PEG else mask, frame.depth, frame.camera)
            if p is not None:
                pts.append(p)
                hs.append(self.config.peg_top_m if cls == CLASS_PEG else self.config.pole_top_m)
        return pts, hs

    # ---------------------------------------------------------------------------- per frame
    def _detect(self, rgb: np.ndarray, conf: float | None = None):
        """(the detector's detections of ``rgb``, its feature maps for the mask head or None:
        ``config.mask_features``). ``conf``: a score threshold for this frame instead of the
        detector's own."""
        kw = {} if conf is None else {"conf": conf}
        if self._features_shared is None:
            self._features_shared = bool(
                self.config.masks == "boxes" and self.config.mask_features == "detector"
                and hasattr(self.detector, "predict_with_features") and hasattr(self.segmenter, "shares_layers_with")
                and self.segmenter.shares_layers_with(self.detector.weights))
        if self._features_shared:
            return self.detector.predict_with_features(rgb, **kw)
        return self.detector.predict(rgb, **kw), None

    def _masks(self, rgb: np.ndarray, dets: Detections, features=None) -> list[np.ndarray | None]:
        """The segmenter's mask for each detection, or None (``config.masks``: the mask head on
        the box, None if it finds nothing there, on the detector's ``features`` where given; or
        the same-class instance of best IoU >= ``mask_min_iou``)."""
        if self.config.masks == "boxes":
            extra = {} if features is None else {"features": features}
            return [m if m.any() else None for m in self.segmenter.masks_in_boxes(rgb, dets, **extra)]
        return self._paired_masks(self.segmenter.predict(rgb), dets)

    def _refined(self, frame: RGBDFrame, masks: list[np.ndarray | None], classes,
                 fresh: np.ndarray | None = None) -> list[np.ndarray | None]:
        """``masks`` (those where bool ``fresh`` is True; default all) with those of the rings on the board redrawn by GrabCut
        (``config.ring_mask_refine``, ``ring_refine_max_height_m``), the other classes' masks of
        the frame (poles, tools) as certain background, and nothing added higher than a ring's
        top (``ring_refine_added_margin_m``). ``frame``: its ``T_world_cam`` is ``T_board_cam``
        (the board frame's, as the pose estimator is given it)."""
        cfg = self.config
        fresh = np.ones(len(masks), bool) if fresh is None else np.asarray(fresh, bool)
        if cfg.ring_mask_refine == "none" or not any(
                mk is not None and CATEGORIES[cls] == "peg" and f for mk, cls, f in zip(masks, classes, fresh)):
            return masks
        from vision.mask_refine import refine_by_grabcut

        others = np.zeros(frame.rgb.shape[:2], bool)
        for mk, cls in zip(masks, classes):
            if mk is not None and CATEGORIES[cls] != "peg":
                others |= mk

        def redrawn(mk: np.ndarray) -> np.ndarray:
            _, _, h = _heights_at(mk, frame.depth, frame.camera, frame.T_world_cam)
            if len(h) and float(np.median(h)) > cfg.ring_refine_max_height_m:
                return mk                                   # a ring in the air: keep the mask head's
            cut = refine_by_grabcut(frame.rgb, mk, exclude=others)
            ys, xs, h = _heights_at(cut & ~mk, frame.depth, frame.camera, frame.T_world_cam)
            high = h > cfg.peg_top_m + cfg.ring_refine_added_margin_m
            cut[ys[high], xs[high]] = False                 # added, and higher than a ring's top
            return cut

        return [redrawn(mk) if mk is not None and CATEGORIES[cls] == "peg" and f else mk
                for mk, cls, f in zip(masks, classes, fresh)]

    def _paired_masks(self, seg: Detections, dets: Detections) -> list[np.ndarray | None]:
        """:meth:`_masks` on an instance segmentation already made."""
        return [seg.masks[j] if j >= 0 else None for j in seg.owners(dets, self.config.mask_min_iou)]

    def commit(self, obs: Observation) -> None:
        """Publish ``obs``'s poses to the store (when the result would exist on the world clock)."""
        self.frames_committed += 1
        if self.T_base_cam is not None:
            # a weaker view of a ring at rest whose fused pose stands: that pose, seen again now
            # (its timestamp is the view's, so "seen at rest since t" holds: ``_at_rest_since``),
            # or, with no depth under the view, nothing (such a view never counted as at rest).
            # A reused view (``Observation.reused``: the object's box unchanged, no moving tool
            # near) publishes again what its fresh view published, seen again now; it is never
            # fused twice into a ring's resting pose
            poses = []
            reused = getattr(obs, "reused", frozenset())      # an observation made elsewhere may say none
            for p in obs.poses:
                track = None if p.track_id is None else int(p.track_id)
                if track in reused and track in self._published:
                    if self._published[track] is not None:
                        self.store.update(dataclasses.replace(self._published[track], timestamp=p.timestamp))
                    continue
                kept = self._half_seen(p)
                if kept is None:
                    poses.append(p)
                    self._published[track] = p
                elif p.height_source != "prior":
                    self._published[track] = kept
                    self.store.update(dataclasses.replace(kept, timestamp=p.timestamp))
                else:
                    self._published[track] = None
            self.store.update_many(poses)
            # the store keeps a track's latest pose; a ring at rest keeps its fused resting pose
            # here too (and in the store), for when a later frame's pose of that track is
            # spoilt (a tool hovering over it, the blood): only a tool can move it (``disturb``).
            # Views whose height is the prior (no depth) are not fused: see :meth:`usable`
            for pose in poses:
                if pose.category == "peg" and pose.track_id is not None and pose.valid and pose.height_source != "prior":
                    sp = StoredPose(pose=pose, key=pose.track_id, age=0.0, stale=False)
                    if self.resting(sp) is not None:
                        fused = self._fuse_at_rest(pose)
                        self._at_rest[pose.track_id] = fused
                        self._published[int(pose.track_id)] = fused
                        self.store.update(fused)
            self._published.pop(None, None)
        self.last = obs

    def _half_seen(self, pose: ObjectPose) -> ObjectPose | None:
        """The fused resting pose of ``pose``'s ring if ``pose`` is a weaker view of it, else
        None. Weaker: a view at rest (by its numbers) within ``half_seen_m`` of the fused pose,
        with no depth under it ("prior" height) or less of the ring seen than the views fused into
        it (:meth:`_saw_less`), while the fused pose still stands (no tool acted
        there since its newest view: :meth:`usable` on its own timestamp). A view of a ring in
        the air, or farther off (another ring on the track's id), is no weaker view."""
        if pose.category != "peg" or pose.track_id is None or not pose.valid:
            return None
        track = int(pose.track_id)
        kept = self._at_rest.get(track)
        if kept is None or np.linalg.norm(pose.position[:2] - kept.position[:2]) > self.config.half_seen_m:
            return None
        if self.resting(StoredPose(pose=pose, key=track, age=0.0, stale=False)) is None:
            return None
        if not self.usable(StoredPose(pose=kept, key=track, age=0.0, stale=False)):
            return None
        weaker = pose.height_source == "prior" or self._saw_less(pose, self._rest_views.get(track) or [kept])
        return kept if weaker else None

    def _saw_less(self, pose: ObjectPose, views: list[ObjectPose]) -> bool:
        """Did ``pose`` see less of its ring than the best of ``views`` did: fewer than
        ``rest_fuse_min_share`` of their most depth points, or of their most mask pixels? (The
        points alone miss a ring half hidden whose few readings the depth fill multiplied.)"""
        share = self.config.rest_fuse_min_share
        return (pose.point_count < share * max(p.point_count for p in views)
                or pose.mask_pixels < share * max(p.mask_pixels for p in views))

    def observe_tool(self, frame: RGBDFrame) -> np.ndarray | None:
        """Camera-frame (3,) jaw pivot of the most confident tool in ``frame`` that is inside the
        working volume (no tracking: for calibration, with the other tool parked), or None
        (the first of :meth:`tool_sightings`)."""
        seen = self.tool_sightings(frame)
        return seen[0].pivot if seen else None

    def tool_sightings(self, frame: RGBDFrame, *, conf: float | None = None) -> list["ToolSighting"]:
        """Every tool detection of ``frame`` with a valid pose inside the working volume, most
        confident first: camera-frame (3,) jaw pivot, image box centre (px), detector score.
        ``conf``: the detections' score threshold (None: the detector's own).

        A tool whose pivot is more than ``tool_max_height_m`` above the board is the parked
        one: lifted out of the way, it can still be in view (seed 31004: the parked tool, 15 cm
        from the lens, was the more confident detection at half the stations: 119 mm RMS)."""
        if self.T_cam_board is None:
            raise VisionError("fit the board plane first")
        dets, feats = self._detect(frame.rgb, conf=conf)
        tools = dets.select(dets.classes == CLASS_TOOL)
        if self.config.masks == "boxes":
            masks = self._masks(frame.rgb, tools, feats)
        else:
            seg = self.segmenter.predict(frame.rgb) if len(tools) else None
            # each candidate its own best instance
            masks = [self._paired_masks(seg, tools.select([k]))[0] for k in range(len(tools))]
        out = []
        for k in np.argsort(-tools.scores):
            mask = masks[k]
            if mask is None:
                continue
            pose = self.estimator.estimate(mask, frame.depth, frame.camera, invert(self.T_cam_board), category="tool",
                                           timestamp=frame.timestamp, tip_beyond_mask=self.config.tip_beyond_mask)
            if not pose.valid or pose.position[2] > self.config.tool_max_height_m:
                continue
            x1, y1, x2, y2 = tools.boxes[k]
            out.append(ToolSighting(pivot=self.T_cam_board[:3, :3] @ pose.position + self.T_cam_board[:3, 3],
                                    centre_px=np.array([(x1 + x2) / 2, (y1 + y2) / 2]), score=float(tools.scores[k])))
        return out

    def process(self, frame: RGBDFrame) -> Observation:
        """Run the whole pipeline on ``frame``; :meth:`commit` publishes the result."""
        from vision.filters import apply_filters

        if self.T_cam_board is None:
            raise VisionError("fit the board plane first (fit_board on a frame with the pegs seated)")
        t0 = time.perf_counter()
        stages: dict[str, float] = {}
        last = t0

        def lap(stage: str) -> None:
            nonlocal last
            now = time.perf_counter()
            stages[stage], last = now - last, now

        raw, feats = self._detect(frame.rgb)
        lap("detect")
        kept = apply_filters(raw, self.filters, roi_accumulator=self._roi).kept
        lap("filters")
        result = self.tracker.update(kept.rows())
        tracks = result.tracks
        matched = tracks[tracks[:, 7] >= 0]
        dets = kept.select(matched[:, 7].astype(int))
        ids = matched[:, 4].astype(int)
        near_tool = self._near_tool(dets.boxes, self._moving_tools(kept, matched))
        # once the board's ring shape is known, every ring is fitted as that shape: the kit's
        # six rings are one kind, and a ring whose every view fitted the other shape (under
        # the blood) got its centre 2 mm off and a grasp planned for the wrong prism that
        # missed 15 times in a row (world 38997, twenty-second session: a timeout at 0 and 5 s)
        board_shape = self.board_ring_shape()
        reuse = self._reusable(ids, dets, near_tool, board_shape)
        lap("track")
        board_frame = dataclasses.replace(frame, T_world_cam=invert(self.T_cam_board))
        masks: list[np.ndarray | None] = [self._static[t].mask if r else None for t, r in zip(ids, reuse)]
        fresh = np.flatnonzero(~reuse)
        for k, mk in zip(fresh, self._masks(frame.rgb, dets.select(fresh), feats)):
            masks[k] = mk
        lap("masks")
        masks = self._refined(board_frame, masks, dets.classes, fresh=~reuse)
        lap("refine")
        T_base_board = self.T_base_board if self.T_base_cam is not None else None
        union = np.zeros(frame.depth.shape, bool)
        for mk in masks:
            if mk is not None:
                union |= mk
        poses = []
        for k, (row, cls, mask) in enumerate(zip(matched, dets.classes, masks)):
            category, track = CATEGORIES[cls], int(ids[k])
            if mask is None:
                self._static.pop(track, None)       # nothing seen there now: no older view stands for it
                continue
            if category == "pole" and self.pole_layout is not None:
                pose = None     # the poles are the placed layout's now (usable_poses): no pose needed
            elif reuse[k]:
                pose = self._static[track].pose
                pose = None if pose is None else dataclasses.replace(pose, timestamp=frame.timestamp)   # seen again now
            else:
                pose = self.estimator.estimate(mask, frame.depth, frame.camera, board_frame.T_world_cam,
                                               category=category, occluders=union & ~mask, track_id=track,
                                               timestamp=frame.timestamp, shape=board_shape if category == "peg" else None)
                # poles stand on the board: a "pole" whose centre floats above it is something
                # else (a tool's shaft, a glint): the board plane rules it out
                if not pose.valid or (category == "pole" and abs(pose.position[2] - self.config.pole_top_m / 2)
                                      > self.config.pole_height_tolerance_m):
                    pose = None
            if not reuse[k]:
                self._remember(track, dets.boxes[k], int(cls), mask, pose, near_tool[k])
            if pose is None:
                continue
            pose = dataclasses.replace(pose, confidence=float(pose.confidence * row[5]))
            if T_base_board is not None:
                pose = _to_frame(pose, T_base_board)
            poses.append(pose)
        alive = set(ids.tolist())
        self._static = {t: v for t, v in self._static.items() if t in alive}
        self._published = {t: v for t, v in self._published.items() if t in alive}
        lap("pose")
        obs = Observation(frame_time=frame.timestamp, poses=poses, compute_s=last - t0,
                          detections=len(raw), tracks=tracks, camera=frame.camera, stages_s=stages,
                          reused=frozenset(int(t) for t in ids[reuse]))
        self.frames_processed += 1
        return obs

    def _moving_tools(self, kept: Detections, matched: np.ndarray) -> np.ndarray:
        """(T, 4) boxes of the tools in this frame's ``kept`` detections that may be moving: all
        but the tracked ones whose box has an IoU >= ``reuse_min_iou`` with their track's box
        in the last frame (a parked tool: it can move nothing). ``matched``: the tracker's rows
        of the tracked detections (column 4 the track id, 7 the row in ``kept``). Remembers the
        tracked tools' boxes for the next frame."""
        from common.boxes import iou_matrix

        moving = kept.classes == CLASS_TOOL
        boxes: dict[int, np.ndarray] = {}
        for track, j in zip(matched[:, 4].astype(int).tolist(), matched[:, 7].astype(int).tolist()):
            if kept.classes[j] != CLASS_TOOL:
                continue
            boxes[track] = np.asarray(kept.boxes[j], float).copy()
            last = self._tool_boxes.get(track)
            if last is not None and iou_matrix(boxes[track][None], last[None])[0, 0] >= self.config.reuse_min_iou:
                moving[j] = False
        self._tool_boxes = boxes
        return kept.boxes[moving]

    def _near_tool(self, boxes: np.ndarray, tool_boxes: np.ndarray) -> np.ndarray:
        """bool (N,): which of ``boxes`` (N, 4) lie within ``reuse_tool_margin_px`` of one of
        ``tool_boxes`` (T, 4) (xyxy px; a tool's own box is near itself)."""
        if len(boxes) == 0 or len(tool_boxes) == 0:
            return np.zeros(len(boxes), bool)
        g = self.config.reuse_tool_margin_px
        grown = np.asarray(tool_boxes, float) + np.array([-g, -g, g, g])
        b = np.asarray(boxes, float)
        apart = ((b[:, None, 0] > grown[None, :, 2]) | (b[:, None, 2] < grown[None, :, 0])
                 | (b[:, None, 1] > grown[None, :, 3]) | (b[:, None, 3] < grown[None, :, 1]))
        return ~apart.all(axis=1)

    def _reusable(self, ids: np.ndarray, dets: Detections, near_tool: np.ndarray,
                  board_shape: str | None) -> np.ndarray:
        """bool (N,): which tracked detections (track ``ids`` (N,), ``dets``) keep their last
        view this frame (``VisionConfig.reuse_static_frames``): one is kept, the same class,
        its box's IoU with that view's >= ``reuse_min_iou``, no moving tool near it now
        (``near_tool`` (N,) bool),
        and this is not the track's frame for a fresh view (every ``reuse_static_frames``-th,
        offset by its id); rings once the board's ring shape (``board_shape``,
        :meth:`board_ring_shape` this frame) is known, and only views fitted as it."""
        n = self.config.reuse_static_frames
        out = np.zeros(len(ids), bool)
        if n <= 0 or not self._static:
            return out
        from common.boxes import iou_matrix

        # rings only once the board's shape vote stands: it counts fresh resting views (30),
        # which reuse would make ~5x rarer, and a ring fitted as the wrong shape meanwhile is
        # gripped wrong (world 38997)
        rings_too = self.config.board_shape_min_views <= 0 or board_shape is not None
        for k, track in enumerate(ids.tolist()):
            v = self._static.get(track)
            if (v is None or near_tool[k] or v.cls != int(dets.classes[k]) or CATEGORIES[v.cls] == "tool"
                    or (CATEGORIES[v.cls] == "peg" and not rings_too) or (self.frames_processed + track) % (n + 1) == 0):
                continue
            if v.pose is None and not (CATEGORIES[v.cls] == "pole" and self.pole_layout is not None):
                continue        # its last view gave no pose: try again
            if CATEGORIES[v.cls] == "peg" and (v.pose.position[2] > self.config.ring_refine_max_height_m
                                               or (board_shape is not None and v.pose.shape != board_shape)):
                continue        # a ring in the air (held by a parked tool: each look counts), or fitted before the vote
            out[k] = iou_matrix(dets.boxes[k:k + 1], v.box[None])[0, 0] >= self.config.reuse_min_iou
        return out

    def _remember(self, track: int, box: np.ndarray, cls: int, mask: np.ndarray, pose: ObjectPose | None,
                  near_tool: bool) -> None:
        """Keep a fresh view of ``track`` for :meth:`_reusable`, if no moving tool was near it
        (jaws moving over a ring: no view to repeat); such a view forgets the last kept one."""
        if self.config.reuse_static_frames <= 0:
            return
        if near_tool or CATEGORIES[cls] == "tool":
            self._static.pop(track, None)
        else:
            self._static[track] = _StaticView(box=np.asarray(box, float).copy(), cls=cls, mask=mask, pose=pose)

    # ---------------------------------------------------------------------------- queries
    def tracks_covering(self, category: str, p_base: np.ndarray, *, margin_px: float = 4.0) -> set[int]:
        """Ids of the matched tracks of ``category`` in the last published frame whose boxes
        cover the image of ``p_base``. An image-space check: a ring in the jaws, half hidden by
        them, fits badly in 3D but is plainly seen where it should be."""
        seen = self.image_of(p_base)
        if seen is None or seen[1][0] <= 0:
            return set()
        cls = CATEGORIES.index(category)
        u, v = seen[0][0]
        return {int(tid) for x1, y1, x2, y2, tid, _, c, det in self.last.tracks[:, :8]
                if int(c) == cls and det >= 0 and x1 - margin_px <= u <= x2 + margin_px
                and y1 - margin_px <= v <= y2 + margin_px}

    def image_of(self, points_base: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Where base-frame points ((N, 3), m) appear in the camera's image: (uv (N, 2) px,
        depth (N,) m, fx px), from the hand-eye calibration and the last frame's intrinsics; None
        before a frame or a calibration. Points behind the camera get NaN pixels."""
        obs = self.last
        if obs is None or obs.camera is None or self.T_base_cam is None:
            return None
        T = invert(self.T_base_cam)
        p = np.asarray(points_base, float).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
        return obs.camera.project(p), p[:, 2], float(obs.camera.fx)

    def track_box(self, track_id: int | None) -> np.ndarray | None:
        """float (4,) xyxy image box of track ``track_id`` as the tracker holds it now, or None."""
        return None if track_id is None else self.tracker.track_box(int(track_id))

    def moved(self, track_id: int | None, box: np.ndarray | None, from_base: np.ndarray, to_base: np.ndarray) -> bool:
        """The robot moved the object of track ``track_id``, whose image box was ``box`` (xyxy
        px, :meth:`track_box` before the move), from ``from_base`` to ``to_base`` (base frame,
        m): put its track where the move puts its image (``box`` shifted by the projected
        displacement and scaled by the depth ratio), so that the next frame's detection of it
        continues the track. Without it a lifted ring (6 cm up: its image moves tens of pixels)
        started a new track, reported only at its second hit: the lift's hold check waited for a
        second view (S3 1.74 s of views per lift, seed 38690). False when it cannot (no track,
        no frame seen, a point behind the camera)."""
        seen = None if track_id is None or box is None else self.image_of(np.stack([from_base, to_base]))
        if seen is None or (seen[1] <= 0).any():
            return False
        (ua, va), (ub, vb) = seen[0]
        za, zb = seen[1]
        x1, y1, x2, y2 = np.asarray(box, float)
        cx, cy = (x1 + x2) / 2 + (ub - ua), (y1 + y2) / 2 + (vb - va)
        hw, hh = (x2 - x1) / 2 * za / zb, (y2 - y1) / 2 * za / zb
        return self.tracker.move_track(int(track_id), np.array([cx - hw, cy - hh, cx + hw, cy + hh]))

    def disturb(self, p_base: np.ndarray, t: float, *, radius_m: float | None = None) -> None:
        """A tool acted at ``p_base`` (base frame) at world time ``t`` (a grasp, a release, a
        drop): peg poses within ``radius_m`` (x-y) taken before ``t`` no longer say where a ring is."""
        r = self.config.disturb_radius_m if radius_m is None else float(radius_m)
        self._disturbed.append((np.asarray(p_base, float)[:2].copy(), float(t), r))
        self._static = {}           # what a tool acted near is seen afresh (reuse_static_frames)

    def fit_pole_layout(self, layout_xy: np.ndarray, *, min_matched: int = 6, max_rms_m: float = 0.003) -> dict:
        """Place the board's known pole layout (``layout_xy`` (N, 2), m, its design frame) on the
        poles seen (a 2-D rigid fit in the board plane, from a coarse search over rotations, then
        nearest-neighbour refinement); from then on the poles are the layout's, at their
        design positions: poles do not move, hide behind the tools and the blood, and a tool's
        shaft is now and then taken for one. Returns a report (matched, rms_mm); the layout is
        kept only with ``min_matched`` poles matched within 4 mm and an RMS below ``max_rms_m``."""
        from scipy.spatial.distance import cdist

        nominal = np.asarray(layout_xy, float)
        T = self.T_base_board
        def board_xy(category: str) -> np.ndarray:
            return np.array([(T[:3, :3].T @ (q.position - T[:3, 3]))[:2] for q in self.usable_poses(category)]).reshape(-1, 2)

        seen = board_xy("pole")
        if len(seen) < min_matched:
            return {"matched": 0, "rms_mm": None, "poles_seen": len(seen), "used": False}
        # coarse: every rotation (5 deg steps) and every pairing of a seen pole with a layout
        # pole as the translation; the hypothesis that puts most seen poles within 6 mm wins
        # a seen pole with a ring seated on it fits worse (layout_occupied_weight)
        rings = board_xy("peg")
        occupied = (cdist(seen, rings).min(axis=1) <= self.config.seated_axis_m) if len(rings) else np.zeros(len(seen), bool)
        occupied_weight = self.config.layout_occupied_weight
        if self.config.layout_occupied_from == "ring" and occupied.any():
            seen = seen.copy()
            seen[occupied] = rings[cdist(seen[occupied], rings).argmin(axis=1)]
            occupied_weight = self.config.layout_ring_weight
        weight = np.where(occupied, occupied_weight, 1.0)
        best = None
        for theta in np.radians(np.arange(0.0, 360.0, 5.0)):
            R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
            rn = nominal @ R.T
            shifts = (seen[:, None, :] - rn[None, :, :]).reshape(-1, 2)          # (M * N, 2)
            placed = rn[None, :, :] + shifts[:, None, :]                           # (M * N, N, 2)
            d = np.linalg.norm(seen[None, :, None, :] - placed[:, None, :, :], axis=3).min(axis=2)
            votes = (d < 0.006).sum(axis=1)
            i = int(np.argmax(votes))
            if best is None or votes[i] > best[0]:
                best = (int(votes[i]), R, shifts[i])
        _, R, t = best
        for _ in range(10):                     # refine: nearest layout pole of each seen pole
            d = cdist(seen, nominal @ R.T + t)
            j, close = d.argmin(axis=1), d.min(axis=1) < 0.006
            if close.sum() < 3:
                break
            R, t = _rigid_2d(nominal[j[close]], seen[close], weight[close])
        d = cdist(seen, nominal @ R.T + t).min(axis=1)
        ok = d < 0.004
        matched = int(ok.sum())
        rms = float(np.sqrt(np.mean(d[ok] ** 2))) if matched else math.inf
        report = {"matched": matched, "rms_mm": 1000 * rms if matched else None, "poles_seen": len(seen),
                  "used": matched >= min_matched and rms <= max_rms_m}
        if report["used"]:
            xy = nominal @ R.T + t
            board = np.column_stack([xy, np.full(len(xy), self.config.pole_top_m / 2)])
            self.pole_layout = board @ T[:3, :3].T + T[:3, 3]
            self._pole_axes_cache = None
            # a pole with no ring on it now gets one only from a tool (a release, a fall): a ring
            # seen on it later needs a good sighting (on_emptied_seat). World 39627 (transfer 3):
            # the target pole, free, "taken" at S6 by a 0.17-confidence ring seen 25 mm up it
            # (its top, 3.6 s old, as a tool passed), and S6 refused
            now = self._clock()
            free = self.free_poles()
            self._emptied += [(q.position[:2].copy(), now) for q in free]
            free_keys = {q.key for q in free}
            taken = [p for k, p in enumerate(self.pole_layout) if LAYOUT_ID + k not in free_keys]
            self._start_seats = (np.array(taken).reshape(-1, 3), now)
            report["seats_taken"] = len(taken)
        return report

    def _fuse_at_rest(self, pose: ObjectPose) -> ObjectPose:
        """``pose`` (a ring at rest, base frame) fused with its track's earlier resting poses
        that are still usable (no tool acted there since) and lie within ``rest_fuse_m`` of it:
        the median centre of all of them; the board's ring shape (:meth:`board_ring_shape`) if
        some of them saw it, else the shape most of them saw (ties: the newest view's);
        rotation and yaw of the view of that shape whose yaw lies nearest the others' under the
        shape's symmetry (a median on the circle; ties: the newest). One outlier among five
        views moves none of it. Keeps the newest ``rest_fuse_views`` views, and fuses those
        that saw as much of the ring as the best of them (:meth:`_saw_less`; the others saw it
        half hidden); ``pose``'s timestamp stands, the confidence is the highest."""
        from vision.prism_fit import yaw_error

        track = int(pose.track_id)
        views = [p for p in self._rest_views.get(track, [])
                 if np.linalg.norm(p.position[:2] - pose.position[:2]) <= self.config.rest_fuse_m and self.usable(
                     StoredPose(pose=p, key=track, age=self._clock() - p.timestamp, stale=False))]
        views = (views + [pose])[-self.config.rest_fuse_views:]
        self._rest_views[track] = views
        if pose.shape:
            self._shape_votes[pose.shape] += 1
        views = [p for p in views if not self._saw_less(p, views)]
        counts = {s: sum(p.shape == s for p in views) for s in {p.shape for p in views}}
        board = self.board_ring_shape()
        if board is not None and counts.get(board):
            shape = board
        else:
            shape = next(p.shape for p in reversed(views) if counts[p.shape] == max(counts.values()))
        same = [p for p in reversed(views) if p.shape == shape]          # newest first
        best = same[0]
        if best.symmetry and all(math.isfinite(p.yaw) for p in same):
            cost = [sum(yaw_error(a.yaw, b.yaw, best.symmetry) for b in same) for a in same]
            best = same[int(np.argmin(cost))]                             # argmin: the first (newest) of ties
        position = np.median(np.array([p.position for p in views]), axis=0)
        # the confidence is the best fused view's: a ring seen well and poorly since is still a
        # ring seen well (:meth:`fair`)
        return dataclasses.replace(best, position=position, timestamp=pose.timestamp,
                                   confidence=max(p.confidence for p in views + [pose]), track_id=pose.track_id)

    def board_ring_shape(self) -> str | None:
        """The board's ring shape ("tri"/"hex") by the vote of every resting view so far, or None
        while fewer than ``board_shape_min_views`` are in or no shape has ``board_shape_share``."""
        total = sum(self._shape_votes.values())
        if self.config.board_shape_min_views <= 0 or total < self.config.board_shape_min_views:
            return None
        shape, n = self._shape_votes.most_common(1)[0]
        return shape if n >= self.config.board_shape_share * total else None

    def forget_ring(self, track: int | None, where: np.ndarray, t: float) -> None:
        """A ring left ``where`` (base frame) by ``t`` (lifted by a tool): forget its track's
        poses and treat every pose there taken before ``t`` as past (:meth:`disturb`), and the
        seat as empty from then on (:meth:`on_emptied_seat`)."""
        if track is not None:
            self.store.forget(track)
            self._published.pop(int(track), None)
            self._at_rest.pop(int(track), None)
            self._rest_views.pop(int(track), None)
        self.disturb(where, t)
        self._emptied.append((np.asarray(where, float)[:2].copy(), float(t)))

    def keep_clear(self, p_base: np.ndarray, t: float, *, radius_m: float) -> None:
        """No ring lies within ``radius_m`` (x-y) of ``p_base`` (base frame) from world time ``t``
        on unless a tool puts one there: the board's middle under the hand-over point, between
        the pole groups, where only a fall the executor sees (:meth:`disturb`) leaves a ring.
        World 39819 (fresh run, transfer 4): the ring held at the hand-over, seen under a new
        track id, got one view fitted at the board's height 8 mm from the hand-over point (0.57
        confidence, depth read as the seated top); kept as a ring at rest, the next S1 went for
        it, 80 mm from any ring."""
        self._clear.append((np.asarray(p_base, float)[:2].copy(), float(t), float(radius_m)))

    def in_kept_clear(self, s: StoredPose) -> bool:
        """Does ``s`` (a peg's pose, taken after the zone was set) lie at rest (:meth:`resting`)
        in a zone kept clear (:meth:`keep_clear`) with no tool acting there since the zone was
        set? (A ring in the air there is the one held at the hand-over.)"""
        xy = s.position[:2]
        return any(s.pose.timestamp > tz and np.linalg.norm(xy - cz) < rz and self._left_alone_since(xy, tz)
                   for cz, tz, rz in self._clear) and self.resting(s) is not None

    def on_emptied_seat(self, s: StoredPose) -> bool:
        """Does ``s`` (a peg's pose) lie within ``disturb_radius_m`` of a seat known empty before
        ``s`` was taken (a tool lifted its ring, :meth:`forget_ring`; a pole free when the layout
        was placed, :meth:`fit_pole_layout`), with no tool acting there since (:meth:`disturb`: a
        release, a ring that fell)? Only a tool puts a ring there."""
        xy, r = s.position[:2], self.config.disturb_radius_m
        return any(s.pose.timestamp > te and np.linalg.norm(xy - seat) < r and self._left_alone_since(xy, te)
                   for seat, te in self._emptied)

    def _left_alone_since(self, xy: np.ndarray, t: float) -> bool:
        """Has no tool acted within reach of base x-y ``xy`` after world time ``t`` (:meth:`disturb`)?"""
        return not any(td > t and np.linalg.norm(xy - dxy) < dr for dxy, td, dr in self._disturbed)

    def _pole_axes(self) -> np.ndarray:
        """(P, 2) base x-y of the usable poles' axes. Asked for every ring pose a query looks at,
        so kept for the instant it was computed in (the poles change only with the clock and a
        commit)."""
        key = (self._clock(), self.frames_committed)
        if self._pole_axes_cache is None or self._pole_axes_cache[0] != key:
            axes = np.array([q.position[:2] for q in self.usable_poses("pole")]).reshape(-1, 2)
            self._pole_axes_cache = (key, axes)
        return self._pole_axes_cache[1]

    def _height(self, p_base: np.ndarray) -> float:
        """Height (m) of base-frame point ``p_base`` above the board plane."""
        T = self.T_base_board
        return float(T[:3, 2] @ (np.asarray(p_base) - T[:3, 3]))

    def resting(self, s: StoredPose) -> StoredPose | None:
        """``s`` as a ring at rest, its centre at the resting height (base frame), or None.

        At rest: lying flat on the board (centre within ``rest_height_tolerance_m`` of half a
        ring's height), or flat on a pole's axis (within ``seated_axis_m``) reading up to
        ``submerged_max_m`` higher: depth sees the blood's surface over a ring under it, and a
        ring on a pole that no tool holds has slid down it. A ring on a pole it sat on when the
        layout was placed, untouched since, is centred on that pole's axis (``seat_prior``).
        """
        if s.pose.category != "peg":
            return None
        T = self.T_base_board
        up = T[:3, 2]
        z = self._height(s.position)
        rest = self.config.peg_top_m / 2
        if float(up @ s.pose.rotation[:, 2]) < math.cos(math.radians(self.config.rest_tilt_deg)):
            return None
        if abs(z - rest) > self.config.rest_height_tolerance_m:
            if not (self.on_a_pole(s.position) and rest < z <= rest + self.config.submerged_max_m):
                return None
        position = s.position - up * (z - rest)
        seat = self._start_seat(position)
        if seat is not None:                # on the axis of the pole it sat on at the start (seat_prior)
            d = seat - position
            position = position + d - up * float(up @ d)
        pose = dataclasses.replace(s.pose, position=position)
        return dataclasses.replace(s, pose=pose)

    def _start_seat(self, p_base: np.ndarray) -> np.ndarray | None:
        """The layout pole (3,) base frame whose seat held a ring when the layout was placed and
        no tool has acted at since, within ``seated_axis_m`` (x-y) of ``p_base``; None when there
        is none or ``seat_prior`` is off."""
        if not self.config.seat_prior or self._start_seats is None or not len(self._start_seats[0]):
            return None
        seats, since = self._start_seats
        d = np.linalg.norm(seats[:, :2] - np.asarray(p_base)[:2], axis=1)
        k = int(np.argmin(d))
        if d[k] > self.config.seated_axis_m or not self._left_alone_since(seats[k, :2], since):
            return None
        return seats[k]

    def fair(self, s: StoredPose) -> bool:
        """Is ``s`` a fair sighting of a ring, confidence at least ``rest_min_confidence``? Only a
        fair one may be a ring to grasp (:meth:`graspable`), a ring that takes a pole
        (:meth:`free_poles`) or an old pose still standing (:meth:`usable`); a poorer one may be
        a pole's top or a glint fitted as a ring. (The drop's seated check still takes any: a
        ring just released onto a pole is expected there, and a poor view of it is a view of it.)"""
        return s.pose.confidence >= self.config.rest_min_confidence

    def graspable(self, s: StoredPose) -> bool:
        """Is ``s`` a ring to grasp: a fair sighting (:meth:`fair`) whose height was measured in
        depth, not the seated prior put in where depth failed? A ring in a tool's jaws seen with
        no depth under it gets that prior: "at rest" on the board by its numbers, where the jaws
        were (world 39415, transfer 5: the ring held at the hand-over left such a pose at the
        board's middle, 0.22, 62 mm from any ring; 3.8 s later the script took it for the last
        ring to move, the grasp closed on nothing). Such a sighting is kept out of the grasps'
        targets (:meth:`nearest` with ``resting``), the script's source rings and the operator's
        view; it still takes a pole (:meth:`free_poles`) and still shows a seated ring to the
        drop's check."""
        return self.fair(s) and s.pose.height_source != "prior"

    def on_a_pole(self, p_base: np.ndarray) -> bool:
        """Is ``p_base`` (a ring's centre, base frame) within ``seated_axis_m`` of a pole's axis
        (x-y)? A flat ring that near one is on it."""
        axes = self._pole_axes()
        return len(axes) > 0 and float(np.linalg.norm(axes - np.asarray(p_base)[:2], axis=1).min()) <= self.config.seated_axis_m

    def usable(self, s: StoredPose) -> bool:
        """May the robot act on ``s``? Poles: ``static_max_age_s``. Pegs: not taken before a tool
        acted near them, and either younger than ``max_pose_age_s`` or at rest on the board with
        its height from depth and at least ``rest_min_confidence`` (``undisturbed_max_age_s``): a
        ring nobody touched is where it was last seen. On a seat known empty (:meth:`on_emptied_seat`)
        only a sighting of ``emptied_seat_min_confidence`` or more; in a zone kept clear
        (:meth:`in_kept_clear`) none."""
        age = self._clock() - s.pose.timestamp        # now, not when ``s`` was looked up
        if s.pose.category == "pole":
            return age <= self.config.static_max_age_s
        if s.pose.category == "peg" and not self._left_alone_since(s.position[:2], s.pose.timestamp):
            return False
        if (s.pose.category == "peg" and s.pose.confidence < self.config.emptied_seat_min_confidence
                and self.on_emptied_seat(s)):
            return False        # a poor sighting on a seat known empty: a ghost, not a ring put there
        if s.pose.category == "peg" and self.in_kept_clear(s):
            return False        # where only a fall puts a ring, and none was seen to fall
        if age <= self.config.max_pose_age_s:
            return True
        # an old pose counts only as a ring at rest measured in depth: a "prior" height is the
        # seated height put in for depth that failed, which is also what a ring carried through
        # a spot leaves behind (seed 38556: a one-view ghost at rest, planned on 19 s later)
        return (s.pose.category == "peg" and age <= self.config.undisturbed_max_age_s
                and s.pose.height_source != "prior" and self.fair(s) and self.resting(s) is not None)

    def usable_poses(self, category: str) -> list[StoredPose]:
        """Poses of ``category`` the robot may act on (:meth:`usable`). Poles: the placed pole
        layout's twelve (:meth:`fit_pole_layout`), else the pole tracks'. Pegs: the tracks'
        latest poses and their last poses at rest, one per ring (a track lost under the blood
        and found again leaves its old id's pose behind; two rings' centres cannot lie within
        ``duplicate_m``): at rest first, then the newest."""
        if category == "pole" and self.pole_layout is not None:
            now = self._clock()
            return [StoredPose(pose=ObjectPose(category="pole", valid=True, position=p.copy(), rotation=self.T_base_board[:3, :3],
                                               confidence=1.0, timestamp=now, track_id=LAYOUT_ID + k),
                               key=LAYOUT_ID + k, age=0.0, stale=False) for k, p in enumerate(self.pole_layout)]
        usable = [s for s in self.store.all() if s.pose.category == category and self.usable(s)]
        if category != "peg":
            return usable
        now = self._clock()
        usable += [s for s in (StoredPose(pose=p, key=k, age=max(0.0, now - p.timestamp), stale=False)
                               for k, p in self._at_rest.items()) if self.usable(s)]
        kept: list[StoredPose] = []
        # a usable pose at rest wins over a newer one that is not (no tool acted there since, so
        # the newer one is spoilt), then the newest
        for s in sorted(usable, key=lambda s: (self.resting(s) is None, -s.pose.timestamp)):
            if all(np.linalg.norm(s.position[:2] - k.position[:2]) > self.config.duplicate_m for k in kept):
                kept.append(s)
        return sorted(kept, key=lambda s: s.key if s.key is not None else -1)

    def nearest(self, category: str, p_base: np.ndarray, *, exclude: set[int] = frozenset(),
                resting: bool = False, graspable: bool = True) -> StoredPose | None:
        """The usable pose of ``category`` nearest (in x, y) to ``p_base``, or None. With
        ``resting``: only rings at rest, at their resting height (:meth:`resting`), and, unless
        ``graspable`` is False, rings to grasp only (:meth:`graspable`)."""
        cands = [s for s in self.usable_poses(category) if s.key not in exclude]
        if resting:
            cands = [r for r in map(self.resting, cands) if r is not None and (self.graspable(r) or not graspable)]
        if not cands:
            return None
        p = np.asarray(p_base, float)
        return min(cands, key=lambda s: float(np.linalg.norm(s.position[:2] - p[:2])))

    def free_poles(self, *, min_gap: float = 0.008) -> list[StoredPose]:
        """The usable poles with no usable peg within ``min_gap`` (x-y) of their axis and low
        enough to be on the pole (centre at most ``pole_top_m + peg_top_m`` above the board: a
        "peg" higher up is in the air, e.g. a false detection on a raised tool: seed 38617's
        S6 found its target pole taken by a peg pose 140 mm above it and refused), counting
        only fair sightings (:meth:`fair`; world 39309: a 0.000-confidence "ring" 7 mm up the
        target pole, 4 s old, and S6 refused)."""
        pegs = [s.position[:2] for s in self.usable_poses("peg") if not self.in_the_air(s) and self.fair(s)]
        return [s for s in self.usable_poses("pole") if all(np.linalg.norm(s.position[:2] - q) > min_gap for q in pegs)]

    def free_pole_nearest(self, p_base: np.ndarray, *, min_gap: float = 0.008) -> StoredPose | None:
        """The free pole (:meth:`free_poles`) nearest to ``p_base``, or None."""
        free = self.free_poles(min_gap=min_gap)
        if not free:
            return None
        p = np.asarray(p_base, float)
        return min(free, key=lambda s: float(np.linalg.norm(s.position[:2] - p[:2])))

    def in_the_air(self, s: StoredPose) -> bool:
        """Is ``s`` a ring whose centre is higher above the board than a ring on a pole's top
        (``pole_top_m + peg_top_m``)? Only a tool can hold one there."""
        return s.pose.category == "peg" and self._height(s.position) > self.config.pole_top_m + self.config.peg_top_m

    def feedback_fields(self, now: float, *, tools: tuple[m.ToolState, ...] = (), holding: tuple[int, ...] = ()) -> dict:
        """``RobotSession.feedback_datagram`` fields of the current view (usable poses only; rings
        at rest reported at their resting height, rings to grasp only (:meth:`graspable`: what
        the robot would not grasp, the operator is not shown); a ring in the air only near the tip
        of a tool in ``holding``, indices into ``tools``: see :attr:`VisionConfig.held_ring_m`)."""
        held_tips = [np.asarray(tools[k].tip) for k in holding if k < len(tools)]

        def reported(s: StoredPose) -> bool:
            if self.in_the_air(s):
                return any(np.linalg.norm(s.position - tip) <= self.config.held_ring_m for tip in held_tips)
            return s.pose.category != "peg" or self.graspable(s)

        objects = []
        for category in CATEGORIES:
            poses = [s for s in self.usable_poses(category) if reported(s)]
            for s in poses[:m.MAX_OBJECTS - len(objects)]:
                s = (self.resting(s) or s) if category == "peg" else s     # rings at rest at their height
                yaw = float(s.pose.yaw) if math.isfinite(s.pose.yaw) else math.nan
                objects.append(m.FeedbackObject(track_id=int(s.key or 0), category=category,
                                                position=tuple(float(v) for v in s.position),
                                                yaw=yaw, confidence=float(np.clip(s.confidence, 0, 1)),
                                                shape=s.pose.shape if category == "peg" and s.pose.shape in m.SHAPES else ""))
        stamp = self.last.frame_time if self.last is not None else now
        return {"stamp": stamp, "objects": tuple(objects), "tools": tuple(tools)}


def _rigid_2d(a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(R (2, 2), t (2,)) minimising sum w |R a + t - b|^2 over paired 2-D points ``a``, ``b``
    (N, 2) with weights ``w`` (N,) (default 1; weighted Kabsch, no reflection)."""
    w = np.ones(len(a)) if w is None else np.asarray(w, float)
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    U, _, Vt = np.linalg.svd((w[:, None] * (a - ca)).T @ (b - cb))
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def _to_frame(pose: ObjectPose, T: np.ndarray) -> ObjectPose:
    """``pose`` (board frame) expressed in the frame T maps the board frame into."""
    R, t = T[:3, :3], T[:3, 3]
    tip = None if pose.tip is None else R @ pose.tip + t
    yaw = pose.yaw
    if math.isfinite(yaw):   # yaw about the board normal, re-measured in the new frame's x-y plane
        x_axis = R @ pose.rotation[:, 0]
        yaw = math.atan2(x_axis[1], x_axis[0])
    return dataclasses.replace(pose, position=R @ pose.position + t, rotation=R @ pose.rotation, tip=tip, yaw=yaw)
