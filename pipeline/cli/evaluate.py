"""``asap eval ...``: evaluation commands, one sub-command per kind of result.

Each sub-command is one ``_register_*`` function listed in ``_SUBCOMMANDS``; adding a sibling
(``fp``, ``detection``, ``pose``) means writing its function and listing it there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.dataset_format import dataset_problem, open_dataset
from common.files import atomic_write_json, output_file_problem, output_folder_problem, read_json
from pipeline.cli import loop, recognition
from pipeline.cli.vision import add_detector_run_options, add_refiner_option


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
    from tracking.mot import MotFormatError, read_mot   # here: the tracking package imports scipy (~1 s)

    try:
        gt = read_mot(args.gt)
        res = read_mot(args.res)
        if len(gt) == 0:
            raise ValueError(f"ground truth {args.gt} has no rows")
        if args.frames is not None and args.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {args.frames}")
        if args.frames is not None and args.frames < max(gt.num_frames, res.num_frames):
            raise ValueError(f"--frames {args.frames} but the files have rows up to frame "
                             f"{max(gt.num_frames, res.num_frames)}: they would be left out silently")
        bad = output_file_problem(args.json, "--json")
        if bad:
            raise ValueError(bad)
        metrics = evaluate_tracking(gt, res, num_frames=args.frames)
        if args.json is not None:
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
    p.add_argument("--weights", type=Path, default=None, help="detector weights (default: the shipped ones of the datasets' task)")
    p.add_argument("--masks", action="store_true", help="also score masks from the segmenter")
    p.add_argument("--segmenter", type=Path, default=None, help="segmenter weights (default: the shipped ones of the datasets' task)")
    add_detector_run_options(p)
    p.add_argument("--conf", type=float, default=0.001, help="score threshold (low, as for AP)")
    p.add_argument("--imgsz", type=int, default=None, help="inference size (default: the size recorded with installed weights, else the training size)")
    p.add_argument("--out", type=Path, default=Path("out/eval_detection"), help="output folder")
    p.add_argument("--json", type=Path, default=None, help="JSON path (default OUT/detection.json)")
    p.add_argument("--bootstrap", type=int, default=200,
                   help="bootstrap resamples (by sequence, else by image) for 95 %% intervals on AP50; 0 = none")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap's resampling")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_detection)


def _run_detection(args: argparse.Namespace) -> int:
    from evaluation.detection_metrics import evaluate_detections, format_table, merge_coco, write_reports
    from vision.detect_run import DetectError, check_detect_options, detect_source

    try:
        # the flags first: a typo must not cost a dataset's worth of detection
        check_detect_options(conf=args.conf, imgsz=args.imgsz, weights=args.weights)
        if args.bootstrap < 0:
            raise ValueError(f"--bootstrap must be >= 0, got {args.bootstrap}")
        tasks = {open_dataset(d).meta.get("task", "peg") for d in args.data}
        if len(tasks) > 1:
            raise ValueError(f"the datasets are of different tasks ({', '.join(sorted(tasks))}): evaluate each task apart")
        parts = []
        for data in args.data:
            gt = open_dataset(data, split=args.split).coco(args.split)
            out = args.out / data.name
            run = detect_source(data, out=out, weights=args.weights, split=args.split, masks=args.masks, refiner=args.refiner,
                                segmenter_weights=args.segmenter, mask_source=args.mask_source, conf=args.conf,
                                imgsz=args.imgsz, max_overlays=8, progress=not args.quiet, backend=args.backend)
            if run["skipped"]:
                # an image left out would count as all its objects missed: a wrong AP, not a smaller test
                names = ", ".join(s["file"] for s in run["skipped"][:5])
                raise DetectError(f"{len(run['skipped'])} of {len(gt['images'])} images of {data} could not be "
                                  f"read ({names}): {run['skipped'][0]['error']}")
            parts.append((gt, read_json(out / "detections.json")))
        merged, dets = merge_coco(parts)
        result = evaluate_detections(merged, dets, masks=args.masks, bootstrap=args.bootstrap, seed=args.seed)
    except (DetectError, ValueError) as exc:
        print(f"asap eval detection: error: {exc}", file=sys.stderr)
        return 2
    result["data"] = [str(d) for d in args.data]
    result["split"] = args.split
    result["weights"] = str(args.weights) if args.weights else "default"
    result["imgsz"] = run["imgsz"]     # the size used (the weights' default when --imgsz is left out)
    result["backend"] = run["backend"]
    if args.masks:
        result["segmenter"] = str(args.segmenter) if args.segmenter else "default"
        result["mask_source"] = args.mask_source
    write_reports(result, args.out, json_path=args.json)
    print(format_table(result, title=f"detection AP ({args.split}): {', '.join(map(str, args.data))}"))
    return 0


def _register_pose(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pose", help="3D pose error (mm, deg) of the pose estimator on a rendered dataset",
                       description="Estimate every annotated object's pose from the sensor depth and its mask "
                       "(ground truth, or the segmenter's matched by IoU) and compare with the exact ground "
                       "truth; prints a table per turbulence level, writes a histogram PNG.")
    p.add_argument("--data", required=True, type=Path, nargs="+",
                   help="dataset folder(s) (asap generate peg); several are pooled, grouped by turbulence; "
                   "a skin dataset (asap generate skin): its burns' centroid and boundary, as `asap eval burns`")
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
    from vision.detect_run import source_task
    from vision.pose import PoseEstimator, load_config

    tasks = {source_task(d) for d in args.data}
    if "skin" in tasks:
        # a skin dataset's "pose" is its burns' 3D centroid and boundary (``asap eval burns``)
        if len(args.data) > 1:
            print("asap eval pose: error: skin datasets are evaluated one at a time (the burns' geometry: "
                  f"`asap eval burns`); got {len(args.data)} folders ({', '.join(sorted(tasks))})", file=sys.stderr)
            return 2
        return _run_burns(argparse.Namespace(data=args.data[0], split=args.split, masks=args.masks,
                                             segmenter=args.segmenter, max_frames=args.max_frames, no_refine=False, track=False,
                                             weights=None, tracker_config=None, json=args.json))
    plot = args.plot or (args.json.with_suffix(".png") if args.json is not None else Path("pose_errors.png"))
    try:
        if args.max_frames is not None and args.max_frames < 1:
            raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
        if args.fail_mm <= 0:
            raise ValueError(f"--fail-mm must be > 0, got {args.fail_mm}")
        for flag, out in (("--json", args.json), ("--plot", plot)):
            bad = output_file_problem(out, flag)
            if bad:
                raise ValueError(bad)
        for d in args.data:
            bad = dataset_problem(d, split=args.split)
            if bad:
                raise ValueError(bad)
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
                       "detector and each stage (raw, score threshold, area filter, shape filter, overlap filter, "
                       "tracker presence), and report FP ratio, FP per frame, recall and precision.")
    p.add_argument("--weights", type=Path, default=None, help="detector weights (default: the shipped ones)")
    p.add_argument("--compare", type=Path, default=None,
                   help="a second detector's weights (e.g. trained on calm blood only), run on the same "
                   "sequences and reported side by side")
    add_refiner_option(p)
    p.add_argument("--turbulence", default=None, help="comma-separated levels in [0, 1] (default 0,0.25,0.5,0.75,1)")
    p.add_argument("--sequences", type=int, default=None, help="sequences per level (default 10; the intervals resample them)")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (default 60)")
    p.add_argument("--seed", type=int, default=None, help="test seed, training used others (default 9000)")
    p.add_argument("--data", type=Path, default=None, help="read datasets (one per level) instead of generating")
    p.add_argument("--raw-conf", type=float, default=None, help="score threshold of the raw detector stage (default 0.1)")
    p.add_argument("--filters", type=Path, default=None, help="filter YAML (default vision/filters.yaml)")
    p.add_argument("--tracker", type=Path, default=None,
                   help="tracker YAML for the presence stage (default tracking/sort.yaml; 'off' is it with presence: false)")
    p.add_argument("--workers", type=int, default=None, help="generator workers (default 2)")
    p.add_argument("--out", type=Path, default=Path("out/eval_fp"), help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_fp)


def _run_fp(args: argparse.Namespace) -> int:
    from evaluation.fp_sweep import FpSweepRequest, run_fp_sweep
    from synthetic.generate import GenerateError
    from vision.detector import WeightsError, check_weights_file

    # flags left out keep FpSweepRequest's defaults (the one source); --data's datasets say
    # their own levels, seed, sequences and frames
    given = {name: getattr(args, name) for name in ("sequences", "frames", "seed", "raw_conf", "workers")
             if getattr(args, name) is not None}
    try:
        if args.turbulence is not None:
            try:
                given["levels"] = tuple(float(v) for v in args.turbulence.split(",") if v.strip())
            except ValueError:
                raise ValueError(f"--turbulence {args.turbulence!r} must be comma-separated levels in [0, 1]") from None
            if not given["levels"] or not all(0.0 <= v <= 1.0 for v in given["levels"]):
                raise ValueError(f"--turbulence {args.turbulence!r} must be comma-separated levels in [0, 1]")
        if args.tracker is not None:
            from common.config import ConfigError
            from tracking.sort import load_config

            try:
                load_config(args.tracker)
            except ConfigError as exc:
                raise ValueError(f"--tracker: {exc}") from None
        req = FpSweepRequest(out=args.out, weights=args.weights, compare=args.compare, data=args.data, refiner=args.refiner,
                             filters=args.filters, tracker=args.tracker, progress=not args.quiet,
                             command=" ".join(["asap", *sys.argv[1:]]), **given)
        if req.sequences < 1 or req.frames < 2:
            raise ValueError(f"need --sequences >= 1 and --frames >= 2, got {req.sequences} and {req.frames}")
        if not 0.0 <= req.raw_conf <= 1.0:
            raise ValueError(f"--raw-conf must lie in [0, 1], got {req.raw_conf}")
        if req.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {req.workers}")
        for flag, w in (("--weights", args.weights), ("--compare", args.compare)):
            if w is not None:
                try:
                    check_weights_file(w)
                except WeightsError as exc:
                    raise ValueError(f"{flag}: {exc}") from None
        if args.data is not None:
            clash = sorted(k for k in ("levels", "seed", "sequences", "frames") if k in given)
            if clash:
                raise ValueError("--data reads existing datasets: their meta.json gives " + ", ".join(clash)
                                 + "; do not pass them too")
            if not args.data.is_dir():
                raise ValueError(f"--data {args.data} is not a folder of datasets (or a dataset)")
        # an earlier sweep's folder (fp.json, or the generated datasets it reuses, data/) is ours
        bad = output_folder_problem(args.out, overwrite=True, marker="fp.json", what="FP sweep")
        if bad and not (args.out / "data").is_dir():
            raise ValueError(bad)
        result = run_fp_sweep(req)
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


def _register_burns(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("burns", help="3D burn centroid and boundary error (mm) on a skin dataset",
                       description="Find every annotated burn's 3D centroid and boundary from its mask "
                       "(ground truth, or the skin segmenter's matched by IoU >= 0.5) and the sensor depth "
                       "(vision.burn_geometry), and compare with the exact ground truth; groups: all, "
                       "deforming (burn lifted > 3 mm), flat, blood levels.")
    p.add_argument("--data", required=True, type=Path, help="skin dataset folder (asap generate skin)")
    p.add_argument("--split", default=None, help="split to evaluate (default: every split present)")
    p.add_argument("--masks", choices=("gt", "pred"), default="gt", help="ground-truth masks or the segmenter's")
    p.add_argument("--segmenter", type=Path, default=None,
                   help="with --masks pred: segmenter weights (default: the shipped skin ones)")
    p.add_argument("--max-frames", type=int, default=None, help="evaluate at most this many frames")
    p.add_argument("--no-refine", action="store_true",
                   help="with --masks pred: use the segmenter's masks as they are (default: their edges "
                   "sharpened by colour, vision.mask_refine)")
    p.add_argument("--track", action="store_true",
                   help="sequence datasets: also run detector -> tracker on each sequence and count the burns' "
                   "identity switches (goal: none in >= 95 %% of sequences)")
    p.add_argument("--weights", type=Path, default=None,
                   help="with --track: detector weights (default: the shipped skin ones)")
    p.add_argument("--tracker-config", type=Path, default=None,
                   help="with --track: the tracker's YAML (default: tracking/burns.yaml)")
    p.add_argument("--json", type=Path, default=None, help="also write the summary and per-burn records here")
    p.set_defaults(func=_run_burns)


def _run_burns(args: argparse.Namespace) -> int:
    from evaluation.burn_metrics import evaluate_burns, format_table
    from vision.detector import WeightsError

    try:
        if args.max_frames is not None and args.max_frames < 1:
            raise ValueError(f"--max-frames must be >= 1, got {args.max_frames}")
        bad = dataset_problem(args.data, split=args.split) or output_file_problem(args.json, "--json")
        if bad:
            raise ValueError(bad)
        segmenter = None
        if args.masks == "pred":
            from vision.segmenter import Segmenter, default_segmenter_weights

            segmenter = Segmenter(args.segmenter or default_segmenter_weights("skin"))
        result = evaluate_burns(args.data, split=args.split, masks=args.masks, segmenter=segmenter,
                                max_frames=args.max_frames, refine=not args.no_refine,
                                progress=sys.stderr.isatty())
        tracking = None
        if args.track:
            from evaluation.burn_metrics import burn_detector_conf, burn_tracker_config, evaluate_burn_tracking
            from vision.detector import Detector, default_weights

            tracker = burn_tracker_config(args.tracker_config)
            detector = Detector(args.weights or default_weights("skin"), conf=burn_detector_conf(tracker))
            tracking = evaluate_burn_tracking(args.data, detector, tracker_config=tracker, progress=sys.stderr.isatty())
        if args.json is not None:
            atomic_write_json(args.json, {**result.summary, "tracking": tracking, "records": result.records})
    except (ValueError, WeightsError) as exc:        # a bad --tracker-config is a ConfigError (ValueError)
        print(f"asap eval burns: error: {exc}", file=sys.stderr)
        return 2
    refined = ", edges sharpened by colour" if result.summary["refined"] else ""
    print(format_table(result.summary, title=f"burns: {args.data} ({args.masks} masks{refined}; "
                                               f"{result.summary['frames']} frames)"))
    if tracking is not None:
        lo, hi = tracking["no_id_switch_ci95"]
        print(f"burn tracking (detector -> tracker): {tracking['no_id_switch']}/{tracking['sequences']} sequences "
              f"without an identity switch ({tracking['no_id_switch_rate']:.2f}, 95 % CI {lo:.2f}-{hi:.2f}); "
              f"IDSW total {tracking['IDSW_total']}, MOTA mean {tracking['MOTA_mean']:.3f}, "
              f"HOTA mean {tracking['HOTA_mean']:.3f}")
    return 0


_SUBCOMMANDS = (_register_tracking, _register_detection, _register_fp, _register_pose, _register_burns)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``eval`` command group to the ``asap`` subparsers."""
    p = sub.add_parser("eval", help="evaluate results: tracking, detection AP, FP rates under turbulence, pose error, the loop under delay",
                       description="Evaluate results: a tracker's MOTChallenge output, the detector's AP on a "
                       "dataset, false-positive rates under blood turbulence, 3D pose error, the loop's delay "
                       "sweep, surgeme recognition. `asap eval WHAT --help` for each.")
    eval_sub = p.add_subparsers(dest="eval_command", metavar="WHAT")
    eval_sub.required = True
    for add in _SUBCOMMANDS:
        add(eval_sub)
    loop.register_eval(eval_sub)
    recognition.register_eval(eval_sub)
    recognition.register_eval_cross_robot(eval_sub)
    recognition.register_eval_task_transfer(eval_sub)
