"""``asap eval ...``: evaluation commands, one sub-command per kind of result.

Each sub-command is one ``_register_*`` function listed in ``_SUBCOMMANDS``; adding a sibling
(``fp``, ``detection``, ``pose``) means writing its function and listing it there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.files import atomic_write_json
from tracking.mot import MotFormatError, read_mot


def _register_tracking(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tracking", help="HOTA, MOTA, IDF1, ID switches of a MOTChallenge result",
                       description="Compare a tracker result with ground truth (both MOTChallenge "
                       "files); CLEAR/identity matches need IoU >= 0.5, HOTA averages 0.05-0.95.")
    p.add_argument("--gt", required=True, type=Path, help="ground truth gt.txt")
    p.add_argument("--res", required=True, type=Path, help="tracker results res.txt")
    p.add_argument("--json", type=Path, default=None, help="also write the metrics to this JSON file")
    p.add_argument("--frames", type=int, default=None, help="sequence length (default: last frame in either file)")
    p.set_defaults(func=_run_tracking)


def _run_tracking(args: argparse.Namespace) -> int:
    from evaluation.tracking_metrics import evaluate_tracking, format_table

    try:
        gt = read_mot(args.gt)
        res = read_mot(args.res)
        if len(gt) == 0:
            raise ValueError(f"ground truth {args.gt} has no rows")
        if args.frames is not None and args.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {args.frames}")
        metrics = evaluate_tracking(gt, res, num_frames=args.frames)
        if args.json is not None:
            if not args.json.parent.is_dir():
                raise ValueError(f"output folder {args.json.parent} does not exist")
            atomic_write_json(args.json, {**metrics, "gt": str(args.gt), "res": str(args.res)})
    except (MotFormatError, ValueError) as exc:
        print(f"asap eval tracking: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(metrics, title=f"tracking: {args.res} vs {args.gt}"))
    return 0


_SUBCOMMANDS = (_register_tracking,)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``eval`` command group to the ``asap`` subparsers."""
    p = sub.add_parser("eval", help="evaluate results (tracking, ...)", description=__doc__)
    eval_sub = p.add_subparsers(dest="eval_command", metavar="WHAT")
    eval_sub.required = True
    for add in _SUBCOMMANDS:
        add(eval_sub)
