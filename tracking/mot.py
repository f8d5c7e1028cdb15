"""MOTChallenge text files: ``det.txt``, ``gt.txt`` and tracker results.

One comma-separated row per box: ``frame, id, bb_left, bb_top, bb_width, bb_height, conf,
c8, c9, c10`` (frames from 1, pixels, boxes as x, y, w, h). Detections carry id -1. The meaning
of columns 8-10 differs by edition: MOT15 puts world coordinates (-1 when unknown) there,
MOT16/17 ground truth puts ``class, visibility``. This module reads column 8 as the class only
when every row holds a non-negative integer there (else every class is -1, "unknown") and
column 9 as visibility when present (else -1).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from common.boxes import xywh_to_xyxy

from common.files import atomic_write_text


class MotFormatError(ValueError):
    """A MOTChallenge file could not be parsed; the message names the file and line."""


@dataclass(frozen=True)
class MotTable:
    """Rows of a MOTChallenge file, column by column (all arrays length N, file order).

    Attributes:
        frame: int64 frame numbers (>= 1).
        id: int64 object / track ids (-1 for detections).
        xywh: float64 (N, 4) ``[left, top, width, height]`` pixels.
        conf: float64 detection score, or the ground truth's "consider" flag (0 = ignore).
        cls: int64 class (-1 when the file has none).
        visibility: float64 visible fraction (-1 when the file has none).
    """

    frame: np.ndarray
    id: np.ndarray
    xywh: np.ndarray
    conf: np.ndarray
    cls: np.ndarray
    visibility: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def xyxy(self) -> np.ndarray:
        """float64 (N, 4) ``[x1, y1, x2, y2]``."""
        return xywh_to_xyxy(self.xywh)

    @property
    def num_frames(self) -> int:
        """The last frame number (0 for an empty table)."""
        return int(self.frame.max()) if len(self.frame) else 0

    def select(self, mask: np.ndarray) -> "MotTable":
        """The rows where bool (N,) ``mask`` is true."""
        return MotTable(self.frame[mask], self.id[mask], self.xywh[mask], self.conf[mask],
                        self.cls[mask], self.visibility[mask])

    @classmethod
    def empty(cls) -> "MotTable":
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0),
                   np.zeros(0, np.int64), np.zeros(0))

    @classmethod
    def from_tracks(cls, frames: Iterable[tuple[int, np.ndarray]], *, with_class: bool = True) -> "MotTable":
        """Results table from ``(frame, tracks)`` pairs.

        Args:
            frames: frame number and float (M, 8) ``[x1, y1, x2, y2, track_id, score, class,
                det_index]`` rows (e.g. ``TrackResult.tracks``) per frame.
            with_class: keep the class (False writes -1, the MOTChallenge results convention).
        """
        parts = [(f, np.asarray(t, dtype=np.float64).reshape(-1, 8)) for f, t in frames]
        parts = [(f, t) for f, t in parts if len(t)]
        if not parts:
            return cls.empty()
        tracks = np.concatenate([t for _, t in parts])
        frame = np.concatenate([np.full(len(t), f, dtype=np.int64) for f, t in parts])
        xywh = np.concatenate([tracks[:, :2], tracks[:, 2:4] - tracks[:, :2]], axis=1)
        klass = tracks[:, 6].astype(np.int64) if with_class else np.full(len(tracks), -1, np.int64)
        return cls(frame, tracks[:, 4].astype(np.int64), xywh, tracks[:, 5], klass, np.full(len(tracks), -1.0))


def _fail(path: Path, line_no: int, message: str) -> MotFormatError:
    return MotFormatError(f"{path}:{line_no}: {message}")


def read_mot(path: str | Path) -> MotTable:
    """Read a MOTChallenge ``det.txt`` / ``gt.txt`` / results file.

    Blank lines and lines starting with ``#`` are skipped. Fields are separated by commas
    (whitespace is accepted too).

    Raises:
        MotFormatError: the file is missing or unreadable, a row has fewer than 6 fields, a
            field is not a finite number, the frame is not an integer >= 1, the id is not an
            integer, or the box has non-positive width or height; the message names the line.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise MotFormatError(f"cannot read MOT file {path}: {exc}") from exc
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f for f in (line.split(",") if "," in line else line.split()) if f.strip() != ""]
        if len(fields) < 6:
            raise _fail(path, line_no, f"expected at least 6 fields (frame, id, x, y, w, h), got {len(fields)}")
        try:
            values = [float(f) for f in fields[:10]]
        except ValueError:
            raise _fail(path, line_no, f"not a number in {line!r}") from None
        if not all(np.isfinite(values)):
            raise _fail(path, line_no, f"NaN or infinite value in {line!r}")
        frame, ident, _, _, w, h = values[:6]
        if frame != int(frame) or frame < 1:
            raise _fail(path, line_no, f"frame must be an integer >= 1, got {fields[0]!r}")
        if ident != int(ident):
            raise _fail(path, line_no, f"id must be an integer, got {fields[1]!r}")
        if w <= 0 or h <= 0:
            raise _fail(path, line_no, f"box width and height must be positive, got w={w:g}, h={h:g}")
        rows.append(values + [np.nan] * (10 - len(values)))
        line_numbers.append(line_no)
    if not rows:
        return MotTable.empty()
    a = np.array(rows, dtype=np.float64)
    conf = np.where(np.isnan(a[:, 6]), 1.0, a[:, 6])
    col8 = a[:, 7]
    has_class = bool(np.all(np.isfinite(col8) & (col8 >= 0) & (col8 == np.round(col8))))
    cls = col8.astype(np.int64) if has_class else np.full(len(a), -1, dtype=np.int64)
    # Column 9 is visibility only in files that carry classes (MOT16/17 ground truth).
    visibility = np.where(np.isnan(a[:, 8]), -1.0, a[:, 8]) if has_class else np.full(len(a), -1.0)
    return MotTable(a[:, 0].astype(np.int64), a[:, 1].astype(np.int64), a[:, 2:6].copy(), conf, cls, visibility)


def write_mot(path: str | Path, table: MotTable) -> None:
    """Write ``table`` as a MOTChallenge file (atomically: temp file, then rename).

    Rows are ``frame,id,x,y,w,h,conf,cls,visibility,-1`` when the table has classes and
    ``frame,id,x,y,w,h,conf,-1,-1,-1`` (the results format) when every class is -1; boxes get
    3 decimals.
    """
    has_class = bool(len(table) and np.all(table.cls >= 0))
    lines = []
    for i in range(len(table)):
        x, y, w, h = table.xywh[i]
        tail = f"{table.cls[i]},{table.visibility[i]:.6g},-1" if has_class else "-1,-1,-1"
        lines.append(f"{table.frame[i]},{table.id[i]},{x:.3f},{y:.3f},{w:.3f},{h:.3f},{table.conf[i]:.6g},{tail}")
    atomic_write_text(path, "".join(line + "\n" for line in lines))


def detections_by_frame(table: MotTable, *, num_frames: int | None = None,
                        quiet_after: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Tracker input for every frame from 1 to ``num_frames``, empty frames included.

    Args:
        table: detections (e.g. from :func:`read_mot` of a ``det.txt``).
        num_frames: last frame to yield; default the table's last frame.
        quiet_after: if given, a run of empty frames is cut short after this many (and after
            the first ``quiet_after`` frames of the sequence): once a tracker has seen more
            empty frames than its ``max_age`` and ``min_hits``, no track is left and more empty
            frames change nothing, so time follows the detections, not the largest frame
            number (a hostile frame of 1e9 took ~600 MB/s and never ended).

    Yields:
        ``(frame, dets)`` with dets float64 (N, 6) ``[x1, y1, x2, y2, score, class]`` in file
        order; an unknown class (-1) becomes class 0.
    """
    last = table.num_frames if num_frames is None else num_frames
    order = np.argsort(table.frame, kind="stable")
    frames = table.frame[order]
    dets = np.concatenate([table.xyxy, table.conf[:, None], np.maximum(table.cls, 0)[:, None]], axis=1)[order]
    busy = np.unique(frames[frames <= last])
    f = 1
    for b in np.append(busy, last + 1):
        # the empty frames before busy frame b: all of them, or the first quiet_after
        gap_end = int(b) if quiet_after is None else int(min(b, f + quiet_after))
        for g in range(f, gap_end):
            yield g, dets[:0]
        if b > last:
            return
        lo, hi = np.searchsorted(frames, b), np.searchsorted(frames, b, side="right")
        yield int(b), dets[lo:hi]
        f = int(b) + 1
