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


def _register_detection(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("detection", help="detector mAP50, mAP50-95 (and mask AP) per class and turbulence",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Run the detector on one or more dataset folders and score it with "
                       "pycocotools, per class and per turbulence level.")
    p.add_argument("--data", type=Path, nargs="+", required=True, help="dataset folder(s) from asap generate")
    p.add_argument("--split", default="test", help="split to evaluate")
    p.add_argument("--weights", type=Path, default=None, help="detector weights (default: the shipped ones)")
    p.add_argument("--masks", action="store_true", help="also score masks from the segmenter")
    p.add_argument("--conf", type=float, default=0.001, help="score threshold (low, as for AP)")
    p.add_argument("--out", type=Path, default=Path("out/eval_detection"), help="output folder")
    p.add_argument("--json", type=Path, default=None, help="JSON path (default OUT/detection.json)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_detection)


def _run_detection(args: argparse.Namespace) -> int:
    import json

    from evaluation.detection_metrics import evaluate_detections, format_table, write_reports
    from vision.detect_run import DetectError, detect_source

    try:
        merged = {"images": [], "annotations": [], "categories": None}
        dets = []
        offset = 0
        for data in args.data:
            ann = data / "annotations" / f"{args.split}.json"
            if not ann.is_file():
                raise DetectError(f"{data} has no {args.split} split ({ann} missing)")
            gt = json.loads(ann.read_text())
            out = args.out / data.name
            detect_source(data, out=out, weights=args.weights, split=args.split, masks=args.masks,
                          conf=args.conf, max_overlays=8, progress=not args.quiet)
            for im in gt["images"]:
                merged["images"].append({**im, "id": im["id"] + offset})
            for a in gt["annotations"]:
                merged["annotations"].append({**a, "id": len(merged["annotations"]) + 1,
                                              "image_id": a["image_id"] + offset})
            merged["categories"] = gt["categories"]
            for d in json.loads((out / "detections.json").read_text()):
                dets.append({**d, "image_id": d["image_id"] + offset})
            offset += max((im["id"] for im in gt["images"]), default=0)
        result = evaluate_detections(merged, dets, masks=args.masks)
    except (DetectError, ValueError) as exc:
        print(f"asap eval detection: error: {exc}", file=sys.stderr)
        return 2
    result["data"] = [str(d) for d in args.data]
    result["split"] = args.split
    result["weights"] = str(args.weights) if args.weights else "default"
    write_reports(result, args.out, json_path=args.json)
    print(format_table(result, title=f"detection AP ({args.split}): {', '.join(map(str, args.data))}"))
    return 0


_SUBCOMMANDS = (_register_tracking, _register_detection)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``eval`` command group to the ``asap`` subparsers."""
    p = sub.add_parser("eval", help="evaluate results (tracking, ...)", description=__doc__)
    eval_sub = p.add_subparsers(dest="eval_command", metavar="WHAT")
    eval_sub.required = True
    for add in _SUBCOMMANDS:
        add(eval_sub)
