"""SORT (Bewley et al., ICIP 2016) with class-aware association and a presence confidence.

Each frame: predict every track with its constant-velocity Kalman filter, match detections to
the predicted boxes (IoU, optimal assignment, same class only), correct the matched filters,
start tentative tracks from unmatched detections, and drop tracks unmatched for more than
``max_age`` frames.

Presence confidence (the extension for turbulent scenes): the evidence a track has gathered
over the last ``presence_window`` frames (frames before the track existed count nothing, so a
new track has to earn it). Two rules (``presence_rule``):

- ``score`` (default): every matched frame adds ``-ln(1 - score)`` (the detection's score read
  as the probability it is real: 0.9 adds 2.3, 0.5 adds 0.69, 0.3 adds 0.36), every missed
  frame takes ``presence_miss_cost`` away. A track is confirmed (gets an id) when it is matched
  and its evidence reaches ``presence_evidence`` (1.6: a detection of 0.8 or more confirms at
  once, a 0.5 one needs three frames in a row, a 0.3 flicker five). SORT's ``min_hits`` does
  not apply: the evidence replaces it, so a confident object costs no frames.
- ``count``: the number of matched frames in the window; a track is confirmed once it has
  ``min_hits`` consecutive matches and ``presence_min`` matches in the window. Scores play no
  part; every new object costs ``presence_min - 1`` frames.

A confirmed track keeps its id through misses up to ``max_age`` frames (coasting). It is
reported in a frame when it is matched, and while coasting only for its first
``coast_report`` misses and while its presence holds (default 0: a coasting track is not
reported, as in SORT; in our scenes an object the detector misses is mostly one hidden by
blood or a tool, and a predicted box there is a false positive). A matched track is reported
with its matched detection's box (``report_box: detection``, the default: the Kalman state
lags a carried object by a frame or two) or its filtered state (``filter``, SORT's choice); a
coasting one with the prediction. Measurements behind these defaults: docs/tracking.md.

Low-score detections (``low_below`` > 0; ByteTrack, Zhang et al., ECCV 2022, and its order of
rounds): the confident detections are matched to the confirmed tracks first; a detection
scoring below ``low_below`` never starts a track, but may then be matched (IoU >= ``low_iou``,
same class) to a confirmed track that no confident detection took; the confident detections
left over go to the tentative tracks, then start new ones. The second round keeps a track
alive through frames where the object only half looks itself (a burn lifted and carried by
the grasper scores 0.1-0.25 at the right place for 10-16 frames, longer than ``max_age``; on
the burns it cut misses, not identity switches: docs/skin.md, "Burn identities"). Unlike
ByteTrack, every confirmed track that is still alive takes part in the second round, not only
those matched in the frame before. 0 (the default) treats every detection alike, as SORT.

Recovery by last observation (``recover_iou`` > 0; OC-SORT's observation-centric recovery,
Cao et al., CVPR 2023): a confirmed track that no detection took this frame gets a second chance
against the detections left over, matched to the box it was last *seen* at instead of its
prediction (a coasting constant-velocity prediction runs off while the object is hidden or
stands still). A recovered track is put at its detection, at rest, and goes on as matched. It
is what keeps a burn's identity through a long occlusion by the grasper (``tracking/burns.yaml``
with a long ``max_age``); 0 (the default) is SORT's single round.

With presence off the reporting rule is SORT's: a track is reported in a frame only when it
was matched in that frame and has ``min_hits`` consecutive matches (or the sequence is still
in its first ``min_hits`` frames); coasting tracks are never reported.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.config import ConfigError, from_dict, load_yaml
from tracking.assignment import SOLVERS, associate
from common.boxes import check_detections, row_problems, xyxy_to_z, z_to_xyxy
from tracking.kalman import KALMAN_BANKS, box_model

DEFAULT_CONFIG_PATH = Path(__file__).with_name("sort.yaml")

#: Columns of a track row returned by :meth:`Sort.update`.
TRACK_COLUMNS = ("x1", "y1", "x2", "y2", "track_id", "score", "class", "det_index")

# The presence history is a bit mask per track; 64 frames is the most a uint64 holds.
_MAX_PRESENCE_WINDOW = 64
PRESENCE_RULES = ("score", "count")
REPORT_BOXES = ("detection", "filter")
# a score of 1 would be infinite evidence: scores are read as at most this
_MAX_SCORE = 0.999


@dataclass(frozen=True)
class SortConfig:
    """Tracker settings; the defaults equal ``tracking/sort.yaml`` (see its comments).

    Attributes:
        max_age: frames a track survives without a matched detection (>= 0).
        min_hits: consecutive matches before a track is reported (>= 0).
        iou_threshold: minimum IoU of an accepted detection-track match (0-1).
        presence: use the presence confidence to confirm tracks (and to report coasting ones).
        presence_rule: "score" (evidence from the detections' scores) or "count" (matches).
        presence_window: frames the presence confidence looks back over (1-64).
        presence_evidence: score rule: evidence (nats) to confirm / keep reporting (> 0).
        presence_miss_cost: score rule: evidence a missed frame takes away (>= 0).
        presence_min: count rule: matches within the window needed to confirm / keep reporting.
        report_box: "detection" (a matched track's matched box) or "filter" (its Kalman state).
        coast_report: presence on: a confirmed coasting track is reported for its first
            ``coast_report`` missed frames while its presence holds (>= 0; 0: never, as SORT).
        low_below: detections scoring below this are low (ByteTrack's second round; 0: off).
        low_iou: minimum IoU of a low detection's match to a confirmed track (0-1).
        recover_iou: minimum IoU between a confirmed track's last matched box and a detection
            left unmatched for the track to be recovered there (0-1; 0: off, SORT's one round).
        centre_accel_px: the Kalman filter's white-noise acceleration of the box centre,
            px/frame^2 (:func:`tracking.kalman.box_model`; > 0): how fast an object may change
            its image velocity. 0.5 suits pegs moved slowly by a tool; a burn the grasper
            carries away speeds up by ~4 px/frame^2 (``tracking/burns.yaml``).
        on_invalid: "raise" (ValueError on any bad detection row) or "drop" (skip and count).
        kalman: "vectorised" (batched numpy) or "filterpy" (one KalmanFilter per track).
        solver: assignment solver, "auto" (lap if installed), "lap" or "scipy".
    """

    max_age: int = 10
    min_hits: int = 3
    iou_threshold: float = 0.3
    presence: bool = True
    presence_rule: str = "score"
    presence_window: int = 10
    presence_evidence: float = 1.6
    presence_miss_cost: float = 0.5
    presence_min: int = 5
    report_box: str = "detection"
    coast_report: int = 0
    low_below: float = 0.0
    low_iou: float = 0.5
    recover_iou: float = 0.0
    centre_accel_px: float = 0.5
    on_invalid: str = "raise"
    kalman: str = "vectorised"
    solver: str = "auto"

    def __post_init__(self) -> None:
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ConfigError(message)

        for name in ("max_age", "min_hits", "presence_window", "presence_min", "coast_report"):
            value = getattr(self, name)
            need(isinstance(value, (int, np.integer)) and not isinstance(value, bool),
                 f"{name} must be an integer, got {value!r}")
        need(isinstance(self.presence, bool), f"presence must be true or false, got {self.presence!r}")
        need(self.max_age >= 0, f"max_age must be >= 0, got {self.max_age}")
        need(self.min_hits >= 0, f"min_hits must be >= 0, got {self.min_hits}")
        need(self.coast_report >= 0, f"coast_report must be >= 0, got {self.coast_report}")
        need(isinstance(self.iou_threshold, (int, float)) and 0.0 <= self.iou_threshold <= 1.0,
             f"iou_threshold must be in [0, 1], got {self.iou_threshold!r}")
        need(1 <= self.presence_window <= _MAX_PRESENCE_WINDOW,
             f"presence_window must be in [1, {_MAX_PRESENCE_WINDOW}], got {self.presence_window}")
        need(1 <= self.presence_min <= self.presence_window,
             f"presence_min must be in [1, presence_window={self.presence_window}], got {self.presence_min}")
        need(self.presence_rule in PRESENCE_RULES,
             f"presence_rule must be one of {', '.join(PRESENCE_RULES)}, got {self.presence_rule!r}")
        for name, lowest in (("presence_evidence", 0.0), ("presence_miss_cost", 0.0)):
            value = getattr(self, name)
            need(isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)
                 and (value > lowest if name == "presence_evidence" else value >= lowest),
                 f"{name} must be a number {'>' if name == 'presence_evidence' else '>='} {lowest:g}, got {value!r}")
        need(isinstance(self.centre_accel_px, (int, float)) and not isinstance(self.centre_accel_px, bool)
             and np.isfinite(self.centre_accel_px) and self.centre_accel_px > 0,
             f"centre_accel_px must be a number > 0, got {self.centre_accel_px!r}")
        for name in ("low_below", "low_iou", "recover_iou"):
            value = getattr(self, name)
            need(isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 <= value <= 1.0,
                 f"{name} must be in [0, 1], got {value!r}")
        need(self.report_box in REPORT_BOXES, f"report_box must be one of {', '.join(REPORT_BOXES)}, got {self.report_box!r}")
        need(self.on_invalid in ("raise", "drop"), f"on_invalid must be 'raise' or 'drop', got {self.on_invalid!r}")
        need(self.kalman in KALMAN_BANKS, f"kalman must be one of {sorted(KALMAN_BANKS)}, got {self.kalman!r}")
        need(self.solver == "auto" or self.solver in SOLVERS,
             f"solver must be 'auto' or one of {SOLVERS}, got {self.solver!r}")

    @property
    def forget_after(self) -> int:
        """Empty frames after which no track is left and the first-frames rule (``min_hits``)
        no longer applies, so that more empty frames change nothing
        (:func:`tracking.mot.detections_by_frame`'s ``quiet_after``)."""
        return max(self.max_age, self.min_hits, self.presence_window) + 2


def _score_evidence(scores: np.ndarray) -> np.ndarray:
    """Evidence (nats) a matched detection of each score gives: ``-ln(1 - score)``."""
    return -np.log1p(-np.clip(np.asarray(scores, float), 0.0, _MAX_SCORE))


def load_config(path: str | Path | None = None, **overrides: Any) -> SortConfig:
    """Read a tracker YAML (default ``tracking/sort.yaml``) and apply keyword overrides.

    Raises:
        ConfigError: unreadable file, unknown key (naming the nearest valid one), bad value.
    """
    config = load_yaml(SortConfig, path or DEFAULT_CONFIG_PATH)
    return replace_config(config, **overrides)


def replace_config(config: SortConfig, **overrides: Any) -> SortConfig:
    """``config`` with some fields replaced; unknown names raise :class:`ConfigError`."""
    checked = from_dict(SortConfig, {**dataclasses.asdict(config), **overrides})
    return checked


@dataclass(frozen=True)
class TrackResult:
    """The tracks reported for one frame, rows sorted by track id.

    Attributes:
        tracks: float64 (M, 8) ``[x1, y1, x2, y2, track_id, score, class, det_index]``; box in
            pixels (the matched detection's or the filtered state, per ``report_box``; the
            prediction when coasting), score of the last matched detection, det_index the row
            of this frame's input matched to the track or -1 when coasting.
        presence: float64 (M,) presence confidence in [0, 1]: score rule ``1 - exp(-evidence)``
            (0.9 for the evidence of one 0.9 detection), count rule the fraction of the window's
            frames matched (see module docstring).
        coasting: bool (M,) true where the track was not matched this frame.
    """

    tracks: np.ndarray
    presence: np.ndarray
    coasting: np.ndarray

    def __len__(self) -> int:
        return len(self.tracks)

    @property
    def boxes(self) -> np.ndarray:
        """float64 (M, 4) ``[x1, y1, x2, y2]``."""
        return self.tracks[:, :4]

    @property
    def ids(self) -> np.ndarray:
        """int64 (M,) track ids (1, 2, ... per tracker instance)."""
        return self.tracks[:, 4].astype(np.int64)

    @property
    def det_index(self) -> np.ndarray:
        """int64 (M,) matched input row, -1 when coasting."""
        return self.tracks[:, 7].astype(np.int64)


class Sort:
    """Multi-object tracker: ``Sort(max_age=1, min_hits=3, iou_threshold=0.3, presence=False)``.

    Call :meth:`update` once per frame, in order, also for frames without detections.

    Args:
        config: a :class:`SortConfig`; None uses the defaults (those of ``sort.yaml``).
        **overrides: any :class:`SortConfig` field, e.g. ``max_age=1``; an unknown name raises
            :class:`~common.config.ConfigError` naming the nearest valid one.
    """

    def __init__(self, config: SortConfig | None = None, **overrides: Any):
        self.config = replace_config(config or SortConfig(), **overrides)
        self._model = box_model(centre_accel_std=self.config.centre_accel_px)
        self._solver = None if self.config.solver == "auto" else self.config.solver
        self._window_mask = np.uint64((1 << self.config.presence_window) - 1)
        self.reset()

    @classmethod
    def from_yaml(cls, path: str | Path | None = None, **overrides: Any) -> "Sort":
        """A tracker configured from a YAML file (default ``tracking/sort.yaml``)."""
        return cls(load_config(path, **overrides))

    def reset(self) -> None:
        """Forget all tracks; the next confirmed track gets id 1 again."""
        self._filters = KALMAN_BANKS[self.config.kalman](self._model)
        self._ids = np.zeros(0, dtype=np.int64)  # 0 until the track is confirmed
        self._cls = np.zeros(0)
        self._score = np.zeros(0)
        self._history = np.zeros(0, dtype=np.uint64)  # bit i set: matched i frames ago
        self._evidence = np.zeros((0, self.config.presence_window))  # per-frame evidence, newest last
        self._streak = np.zeros(0, dtype=np.int64)
        self._misses = np.zeros(0, dtype=np.int64)  # frames since the last match
        self._last_box = np.zeros((0, 4))  # xyxy px of each track's last matched detection
        self._next_id = 1
        self._frame_count = 0
        self._dropped_rows = 0

    @property
    def frame_count(self) -> int:
        """Frames processed since construction or :meth:`reset`."""
        return self._frame_count

    @property
    def num_tracks(self) -> int:
        """Live tracks, tentative ones included."""
        return len(self._ids)

    @property
    def dropped_rows(self) -> int:
        """Detection rows skipped as invalid (``on_invalid="drop"``) since the last reset."""
        return self._dropped_rows

    def track_box(self, track_id: int) -> np.ndarray | None:
        """float (4,) xyxy box of the confirmed track ``track_id`` as its filter holds it now
        (the last frame's estimate), or None if there is no such live track."""
        rows = np.flatnonzero(self._ids == track_id)
        return z_to_xyxy(self._filters.x[rows[:1]])[0] if track_id > 0 and len(rows) else None

    def move_track(self, track_id: int, box: np.ndarray) -> bool:
        """Put the confirmed track ``track_id`` at ``box`` (xyxy px), at rest: its object was
        moved by a known amount (a robot lifted it), so that the next frame's detection of it
        matches the track instead of starting a new one, which would be reported only
        ``min_hits`` frames later. False (nothing changed) if there is no such live track."""
        rows = np.flatnonzero(self._ids == track_id)
        if track_id <= 0 or not len(rows):
            return False
        self._filters.place(int(rows[0]), xyxy_to_z(np.asarray(box, float)[None])[0])
        self._last_box[rows[0]] = box
        return True

    def update(self, dets: np.ndarray) -> TrackResult:
        """Process one frame.

        Args:
            dets: float (N, 6) ``[x1, y1, x2, y2, score, class]`` in pixels, N >= 0 (pass
                ``np.empty((0, 6))`` for a frame without detections). Integer dtypes are
                accepted; class must hold non-negative integers.

        Returns:
            :class:`TrackResult` with the tracks reported in this frame.

        Raises:
            ValueError: wrong type, dtype or shape; or (``on_invalid="raise"``) a row with
                NaN/inf, non-positive width or height, or a bad class. The tracker is left
                exactly as it was before the call.
        """
        dets, row_ok = check_detections(dets)
        if not row_ok.all():
            bad = np.flatnonzero(~row_ok)
            if self.config.on_invalid == "raise":
                problem = row_problems(dets[bad[:1]])[0]
                raise ValueError(
                    f"detection row {bad[0]} is invalid: {problem} ({len(bad)} bad row(s) of "
                    f"{len(dets)}; row {bad[0]} = {dets[bad[0]].tolist()})"
                )
            self._dropped_rows += len(bad)
        rows = np.flatnonzero(row_ok)
        dets = dets[row_ok]
        # Validation is complete: nothing above has touched the tracker state.
        return self._step(dets, rows)

    def _step(self, dets: np.ndarray, rows: np.ndarray) -> TrackResult:
        cfg = self.config
        self._frame_count += 1
        self._filters.predict()
        predicted = z_to_xyxy(self._filters.x)

        det_i, trk_i = self._associate(dets, predicted)
        if cfg.recover_iou > 0:
            det_i, trk_i = self._recover(dets, det_i, trk_i)
        matched = np.zeros(len(self._ids), dtype=bool)
        matched[trk_i] = True
        self._filters.update(trk_i, xyxy_to_z(dets[det_i, :4]))
        self._score[trk_i] = dets[det_i, 4]
        self._last_box[trk_i] = dets[det_i, :4]
        self._misses = np.where(matched, 0, self._misses + 1)
        self._streak = np.where(matched, self._streak + 1, 0)
        self._history = ((self._history << np.uint64(1)) | matched.astype(np.uint64)) & self._window_mask
        gained = np.where(matched, _score_evidence(self._score), -cfg.presence_miss_cost)
        self._evidence = np.concatenate([self._evidence[:, 1:], gained[:, None]], axis=1)
        det_index = np.full(len(self._ids), -1, dtype=np.int64)
        det_index[trk_i] = rows[det_i]
        det_box = np.full((len(self._ids), 4), np.nan)
        det_box[trk_i] = dets[det_i, :4]

        unmatched = np.ones(len(dets), dtype=bool)
        unmatched[det_i] = False
        new = np.flatnonzero(unmatched & (dets[:, 4] >= cfg.low_below))      # a low detection starts nothing
        if len(new):
            self._filters.add(xyxy_to_z(dets[new, :4]))
            self._ids = np.concatenate([self._ids, np.zeros(len(new), dtype=np.int64)])
            self._cls = np.concatenate([self._cls, dets[new, 5]])
            self._score = np.concatenate([self._score, dets[new, 4]])
            self._history = np.concatenate([self._history, np.ones(len(new), dtype=np.uint64)])
            first = np.zeros((len(new), cfg.presence_window))
            first[:, -1] = _score_evidence(dets[new, 4])
            self._evidence = np.concatenate([self._evidence, first])
            self._streak = np.concatenate([self._streak, np.ones(len(new), dtype=np.int64)])
            self._misses = np.concatenate([self._misses, np.zeros(len(new), dtype=np.int64)])
            self._last_box = np.concatenate([self._last_box, dets[new, :4]])
            matched = np.concatenate([matched, np.ones(len(new), dtype=bool)])
            det_index = np.concatenate([det_index, rows[new]])
            det_box = np.concatenate([det_box, dets[new, :4]])

        alive = self._misses <= cfg.max_age
        if not alive.all():
            self._keep(alive)
            matched, det_index, det_box = matched[alive], det_index[alive], det_box[alive]

        hits = np.bitwise_count(self._history).astype(np.int64)
        # SORT reports tracks at once during the first min_hits frames of a sequence, so the
        # objects present at the start are not missing from the first frames of the output.
        streak_ok = (self._streak >= cfg.min_hits) | (self._frame_count <= cfg.min_hits)
        if not cfg.presence:
            present, passes = None, matched & streak_ok
        elif cfg.presence_rule == "score":
            evidence = self._evidence.sum(axis=1)
            present = evidence >= cfg.presence_evidence - 1e-9
            passes = matched & present
        else:
            present = hits >= cfg.presence_min
            passes = matched & streak_ok & present
        newly = np.flatnonzero(passes & (self._ids == 0))
        self._ids[newly] = self._next_id + np.arange(len(newly))
        self._next_id += len(newly)
        # a coasting track keeps its id up to max_age frames, but is reported only for its first
        # coast_report misses: in our scenes a missed object is mostly a hidden one (blood, a
        # tool), and a predicted box there is a false positive (docs/tracking.md)
        if present is None:
            report = passes
        else:
            report = (self._ids > 0) & (matched | (present & (self._misses <= cfg.coast_report)))
        if cfg.presence and cfg.presence_rule == "score":
            confidence = 1.0 - np.exp(-np.maximum(evidence, 0.0))
        else:
            confidence = hits / cfg.presence_window
        return self._result(report, matched, det_index, confidence, det_box)

    def _associate(self, dets: np.ndarray, predicted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(det_idx, track_idx) matched this frame. SORT (``low_below`` 0): every detection to
        every track, one round. ByteTrack's order otherwise (module docstring): the confident
        detections to the confirmed tracks, the low ones to the confirmed tracks left over, the
        confident ones left to the tentative tracks."""
        cfg = self.config
        if cfg.low_below <= 0:
            return associate(dets[:, :4], dets[:, 5], predicted, self._cls, cfg.iou_threshold, solver=self._solver)
        det_left = np.ones(len(dets), dtype=bool)
        trk_left = np.ones(len(self._ids), dtype=bool)
        high = dets[:, 4] >= cfg.low_below
        confirmed = self._ids > 0
        pairs = []
        for det_ok, trk_ok, iou in ((high, confirmed, cfg.iou_threshold), (~high, confirmed, cfg.low_iou),
                                    (high, ~confirmed, cfg.iou_threshold)):
            d = np.flatnonzero(det_ok & det_left)
            t = np.flatnonzero(trk_ok & trk_left)
            di, ti = associate(dets[d, :4], dets[d, 5], predicted[t], self._cls[t], iou, solver=self._solver)
            det_left[d[di]] = False
            trk_left[t[ti]] = False
            pairs.append((d[di], t[ti]))
        det_i = np.concatenate([p[0] for p in pairs])
        trk_i = np.concatenate([p[1] for p in pairs])
        order = np.argsort(det_i, kind="stable")
        return det_i[order], trk_i[order]

    def _recover(self, dets: np.ndarray, det_i: np.ndarray, trk_i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(det_i, trk_i)`` with the recovered pairs added (module docstring): the confirmed
        tracks left unmatched against the detections left over (those that may start a track),
        by IoU with each track's last matched box; a recovered filter is put at its detection."""
        cfg = self.config
        d = np.setdiff1d(np.flatnonzero(dets[:, 4] >= cfg.low_below), det_i)
        t = np.setdiff1d(np.flatnonzero(self._ids > 0), trk_i)
        if not len(d) or not len(t):
            return det_i, trk_i
        di, ti = associate(dets[d, :4], dets[d, 5], self._last_box[t], self._cls[t], cfg.recover_iou,
                           solver=self._solver)
        for row, box in zip(t[ti], dets[d[di], :4]):
            self._filters.place(int(row), xyxy_to_z(box[None])[0])
        det_i, trk_i = np.concatenate([det_i, d[di]]), np.concatenate([trk_i, t[ti]])
        order = np.argsort(det_i, kind="stable")
        return det_i[order], trk_i[order]

    def _keep(self, mask: np.ndarray) -> None:
        self._filters.keep(mask)
        for name in ("_ids", "_cls", "_score", "_history", "_evidence", "_streak", "_misses", "_last_box"):
            setattr(self, name, getattr(self, name)[mask])

    def _result(self, report: np.ndarray, matched: np.ndarray, det_index: np.ndarray,
                confidence: np.ndarray, det_box: np.ndarray) -> TrackResult:
        idx = np.flatnonzero(report)
        idx = idx[np.argsort(self._ids[idx], kind="stable")]
        tracks = np.empty((len(idx), len(TRACK_COLUMNS)))
        tracks[:, :4] = z_to_xyxy(self._filters.x[idx])
        if self.config.report_box == "detection":
            use = matched[idx]
            tracks[use, :4] = det_box[idx[use]]
        tracks[:, 4] = self._ids[idx]
        tracks[:, 5] = self._score[idx]
        tracks[:, 6] = self._cls[idx]
        tracks[:, 7] = det_index[idx]
        return TrackResult(tracks=tracks, presence=confidence[idx], coasting=~matched[idx])
