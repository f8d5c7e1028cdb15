"""``asap eval ...``: evaluation commands, one sub-command per kind of result.

Each sub-command is one ``_register_*`` function listed in ``_SUBCOMMANDS``; adding a sibling
(``fp``, ``detection``, ``pose``) means writing its function and listing it there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.files import atomic_write_json
from pipeline.cli import loop, recognition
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
    p.add_argument("--segmenter", type=Path, default=None, help="segmenter weights (default: the shipped ones)")
    p.add_argument("--conf", type=float, default=0.001, help="score threshold (low, as for AP)")
    p.add_argument("--imgsz", type=int, default=None, help="inference size (default: the size recorded with installed weights, else the training size)")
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
            run = detect_source(data, out=out, weights=args.weights, split=args.split, masks=args.masks,
                                segmenter_weights=args.segmenter, conf=args.conf, imgsz=args.imgsz,
                                max_overlays=8, progress=not args.quiet)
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
    result["imgsz"] = run["imgsz"]     # the size used (the weights' default when --imgsz is left out)
    if args.masks:
        result["segmenter"] = str(args.segmenter) if args.segmenter else "default"
    write_reports(result, args.out, json_path=args.json)
    print(format_table(result, title=f"detection AP ({args.split}): {', '.join(map(str, args.data))}"))
    return 0


def _register_pose(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pose", help="3D pose error (mm, deg) of the pose estimator on a rendered dataset",
                       description="Estimate every annotated object's pose from the sensor depth and its mask "
                       "(ground truth, or the segmenter's matched by IoU) and compare with the exact ground "
                       "truth; prints a table per turbulence level, writes a histogram PNG.")
    p.add_argument("--data", required=True, type=Path, nargs="+",
                   help="dataset folder(s) (asap generate peg); several are pooled, grouped by turbulence")
    p.add_argument("--split", default=None, help="split to evaluate (default: every split present)")
    p.add_argument("--masks", choices=("gt", "pred"), default="gt", help="ground-truth masks or vision.segmenter's")
    p.add_argument("--segmenter", type=Path, default=None,
                   help="with --masks pred: segmenter weights (default: the shipped ones)")
    p.add_argument("--no-dilate", action="store_true", help="no mask dilation / hole filling: raw valid depth only")
    p.add_argument("--config", type=Path, default=None, help="pose YAML (default: vision/pose.yaml)")
    p.add_argument("--fail-mm", type=float, default=10.0, help="position error counted as a failure (mm)")
    p.add_argument("--max-frames", type=int, default=None, help="evaluate at most this many frames")
    p.add_argument("--json", type=Path, default=None, help="also write the summary (and per-object records) here")
    p.add_argument("--plot", type=Path, default=None,
                   help="histogram PNG (default: next to --json, else pose_errors.png)")
    p.set_defaults(func=_run_pose)


def _run_pose(args: argparse.Namespace) -> int:
    from common.config import ConfigError
    from evaluation.pose_metrics import PoseEvalError, evaluate_pose, format_table, plot_histogram, summarize
    from vision.pose import PoseEstimator, load_config

    plot = args.plot or (args.json.with_suffix(".png") if args.json is not None else Path("pose_errors.png"))
    try:
        for d in args.data:
            if not d.is_dir():
                raise ValueError(f"dataset folder {d} does not exist")
        if args.max_frames is not None and args.max_frames < 1:
            raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
        if args.fail_mm <= 0:
            raise ValueError(f"--fail-mm must be > 0, got {args.fail_mm}")
        for out in (args.json, plot):
            if out is not None and not out.resolve().parent.is_dir():
                raise ValueError(f"output folder {out.parent} does not exist")
        estimator = PoseEstimator(load_config(args.config))
        segmenter = None
        if args.masks == "pred":
            from evaluation.pose_metrics import load_segmenter

            segmenter = load_segmenter(args.segmenter)
        records, frames = [], 0
        for d in args.data:
            result = evaluate_pose(d, split=args.split, masks=args.masks, dilate=not args.no_dilate,
                                   estimator=estimator, segmenter=segmenter, fail_mm=args.fail_mm,
                                   max_frames=args.max_frames, progress=sys.stderr.isatty())
            records += [{**r, "data": str(d)} for r in result.records]
            frames += result.summary["frames"]
        summary = {**result.summary, **summarize(records, fail_mm=args.fail_mm), "frames": frames,
                   "data": [str(d) for d in args.data]}
        plot_histogram(records, plot, title=f"peg position error ({args.masks} masks"
                       f"{', no dilation' if args.no_dilate else ''})")
        if args.json is not None:
            atomic_write_json(args.json, {**summary, "plot": str(plot), "records": records})
    except (PoseEvalError, ConfigError, ValueError) as exc:
        print(f"asap eval pose: error: {exc}", file=sys.stderr)
        return 2
    mode = f"{args.masks} masks, {'no dilation' if args.no_dilate else 'dilate + fill'}"
    names = ", ".join(str(d) for d in args.data)
    print(format_table(summary, title=f"pose: {names} ({mode}; {frames} frames)"))
    print(f"histogram: {plot}" + (f"; json: {args.json}" if args.json is not None else ""))
    return 0


def _register_fp(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fp", help="false-positive rates under blood turbulence, stage by stage",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Generate (or read) test sequences per turbulence level, run the "
                       "detector and each stage (raw, score threshold, area filter, shape filter, "
                       "tracker presence), and report FP ratio, FP per frame, recall and precision.")
    p.add_argument("--weights", type=Path, default=None, help="detector weights (default: the shipped ones)")
    p.add_argument("--compare", type=Path, default=None,
                   help="a second detector's weights (e.g. trained on calm blood only), run on the same "
                   "sequences and reported side by side")
    p.add_argument("--turbulence", default="0,0.25,0.5,0.75,1", help="comma-separated levels in [0, 1]")
    p.add_argument("--sequences", type=int, default=2, help="sequences per level")
    p.add_argument("--frames", type=int, default=60, help="frames per sequence")
    p.add_argument("--seed", type=int, default=9000, help="test seed (training used others)")
    p.add_argument("--data", type=Path, default=None, help="read datasets (one per level) instead of generating")
    p.add_argument("--raw-conf", type=float, default=0.1, help="score threshold of the raw detector stage")
    p.add_argument("--filters", type=Path, default=None, help="filter YAML (default vision/filters.yaml)")
    p.add_argument("--workers", type=int, default=2, help="generator workers")
    p.add_argument("--out", type=Path, default=Path("out/eval_fp"), help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_fp)


def _run_fp(args: argparse.Namespace) -> int:
    from evaluation.fp_sweep import FpSweepRequest, run_fp_sweep
    from synthetic.generate import GenerateError
    from vision.detector import WeightsError

    try:
        levels = tuple(float(v) for v in args.turbulence.split(",") if v.strip())
        if not levels:
            raise ValueError("--turbulence needs at least one level")
        if args.sequences < 1 or args.frames < 2:
            raise ValueError("need --sequences >= 1 and --frames >= 2")
        if args.data is not None and (args.turbulence != "0,0.25,0.5,0.75,1" or args.seed != 9000
                                      or args.sequences != 2 or args.frames != 60):
            raise ValueError("--data reads existing datasets: --turbulence, --seed, --sequences and --frames "
                             "come from their meta.json and cannot be given too")
        result = run_fp_sweep(FpSweepRequest(out=args.out, levels=levels, sequences=args.sequences,
                                             frames=args.frames, seed=args.seed, weights=args.weights,
                                             compare=args.compare,
                                             data=args.data, raw_conf=args.raw_conf, workers=args.workers,
                                             filters=args.filters,
                                             progress=not args.quiet))
    except (ValueError, GenerateError, WeightsError, FileNotFoundError) as exc:
        print(f"asap eval fp: error: {exc}", file=sys.stderr)
        return 2
    print(f"{'turbulence':>10} " + " ".join(f"{s:>16}" for s in result["stages"]))
    for lv in result["levels"]:
        cells = [f"{result['metrics'][lv][s]['fp_ratio']:.3f}/{result['metrics'][lv][s]['recall']:.3f}"
                 for s in result["stages"]]
        print(f"{lv:>10} " + " ".join(f"{c:>16}" for c in cells))
    if result.get("compare"):
        other = result["compare"]
        print(f"compared: {other['label']} ({other['weights']}); raw FP ratio per level: "
              + ", ".join(f"{lv} {other['metrics'][lv]['raw']['fp_ratio']:.3f}" for lv in result["levels"])
              + " (main: " + ", ".join(f"{result['metrics'][lv]['raw']['fp_ratio']:.3f}" for lv in result["levels"])
              + ")")
    print(f"(FP ratio / recall per stage; {result['seconds']} s) -> {args.out / 'report.md'}")
    return 0


_SUBCOMMANDS = (_register_tracking, _register_detection, _register_fp, _register_pose)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``eval`` command group to the ``asap`` subparsers."""
    p = sub.add_parser("eval", help="evaluate results: tracking, detection AP, FP rates under turbulence, pose error, the loop under delay", description=__doc__)
    eval_sub = p.add_subparsers(dest="eval_command", metavar="WHAT")
    eval_sub.required = True
    for add in _SUBCOMMANDS:
        add(eval_sub)
    loop.register_eval(eval_sub)
    recognition.register_eval(eval_sub)
