"""``asap track``: run the tracker over a MOTChallenge ``det.txt`` and write results.

Frames are numbered as in the file (1..last frame; frames without detections are still fed to
the tracker), boxes are x, y, w, h pixels. Settings come from ``tracking/sort.yaml`` (or
``--config``), then the flags.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.config import ConfigError
from common.files import output_file_problem

# Flag name -> SortConfig field; flags left unset keep the YAML value.
_OVERRIDES = {"max_age": "max_age", "min_hits": "min_hits", "iou": "iou_threshold",
              "presence_rule": "presence_rule", "presence_window": "presence_window",
              "presence_evidence": "presence_evidence", "presence_miss_cost": "presence_miss_cost",
              "presence_min": "presence_min", "report_box": "report_box", "coast_report": "coast_report",
              "on_invalid": "on_invalid", "kalman": "kalman"}


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``track`` command to the ``asap`` subparsers."""
    p = sub.add_parser("track", help="track MOTChallenge detections (SORT + presence confidence)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dets", required=True, type=Path, help="MOTChallenge det.txt (frame,id,x,y,w,h,score,...)")
    p.add_argument("--out", required=True, type=Path, help="results file to write (MOTChallenge format)")
    p.add_argument("--config", type=Path, default=None, help="tracker YAML (default: tracking/sort.yaml)")
    p.add_argument("--max-age", type=int, help="frames a track survives unmatched")
    p.add_argument("--min-hits", type=int, help="consecutive matches before a track is reported")
    p.add_argument("--iou", type=float, help="minimum IoU of a detection-track match")
    p.add_argument("--presence-rule", choices=("score", "count"),
                   help="presence evidence: the detections' scores (-ln(1 - score) per match) or the match count")
    p.add_argument("--presence-window", type=int, help="frames the presence confidence looks back over")
    p.add_argument("--presence-evidence", type=float, help="score rule: evidence (nats) to confirm / keep a track")
    p.add_argument("--presence-miss-cost", type=float, help="score rule: evidence a missed frame takes away")
    p.add_argument("--presence-min", type=int, help="count rule: matches within the window to confirm / keep a track")
    p.add_argument("--report-box", choices=("detection", "filter"),
                   help="a matched track's box: its matched detection's or its Kalman state")
    p.add_argument("--coast-report", type=int,
                   help="frames a confirmed track is still reported while unmatched (0: never, as SORT)")
    p.add_argument("--no-presence", action="store_true", help="plain SORT: no presence gate, no coasting output")
    p.add_argument("--on-invalid", choices=("raise", "drop"), help="bad detection rows: fail, or drop and count")
    p.add_argument("--kalman", choices=("vectorised", "filterpy"), help="Kalman implementation")
    p.add_argument("--frames", type=int, default=None, help="sequence length (default: last frame in --dets)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Track; 0 on success, 2 on bad input (message on stderr)."""
    # imported here: the tracking package imports filterpy and scipy (~1 s), which every other
    # asap command would pay for at start-up
    from tracking.mot import MotFormatError, MotTable, detections_by_frame, read_mot, write_mot
    from tracking.sort import Sort, load_config

    overrides = {field: getattr(args, flag) for flag, field in _OVERRIDES.items() if getattr(args, flag) is not None}
    if args.no_presence:
        overrides["presence"] = False
    try:
        bad = output_file_problem(args.out, "--out")
        if bad:
            raise ValueError(bad)
        tracker = Sort(load_config(args.config, **overrides))
        dets = read_mot(args.dets)
        if args.frames is not None and args.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {args.frames}")
        if args.frames is not None and args.frames < dets.num_frames:
            raise ValueError(f"--frames {args.frames} but {args.dets} has detections up to frame {dets.num_frames}: "
                             "they would be dropped silently")
        frames = []
        last = args.frames or dets.num_frames
        for frame, d in detections_by_frame(dets, num_frames=args.frames, quiet_after=tracker.config.forget_after):
            try:
                frames.append((frame, tracker.update(d).tracks))
            except ValueError as exc:
                raise ValueError(f"{args.dets}: frame {frame}: {exc}") from None
        results = MotTable.from_tracks(frames, with_class=bool(len(dets) and (dets.cls >= 0).all()))
        write_mot(args.out, results)
    except (ConfigError, MotFormatError, ValueError) as exc:
        print(f"asap track: error: {exc}", file=sys.stderr)
        return 2
    dropped = f", {tracker.dropped_rows} invalid detection rows dropped" if tracker.dropped_rows else ""
    print(f"asap track: {last} frames, {len(dets)} detections -> {len(results)} track boxes, "
          f"{len(set(results.id.tolist()))} tracks{dropped}; wrote {args.out}")
    return 0
