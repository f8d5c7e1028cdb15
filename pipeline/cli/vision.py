"""``asap train detector|segmenter|refiner`` and ``asap detect``: the vision models' command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipeline.cli import recognition
from vision.detector import DEFAULT_CONF
from vision.training.assignment import ASSIGNERS


def add_detector_run_options(p: argparse.ArgumentParser) -> None:
    """The options ``asap detect`` and ``asap eval detection`` share: where masks come from and
    who runs the detector's network (choices spelled here, not imported: importing the vision
    modules at every ``asap`` start is not worth it; the run functions check them again)."""
    p.add_argument("--mask-source", choices=("boxes", "instances"), default="boxes",
                   help="with --masks: the segmenter's mask head on each detector box, or its own instances paired "
                        "with the boxes by IoU")
    p.add_argument("--backend", choices=("auto", "torch", "onnxruntime", "int8"), default="auto",
                   help="who runs the detector network: onnxruntime = its float32 ONNX twin (same detections as "
                        "torch, faster); int8 = its int8 twin (asap quantize detector; faster again, AP50 within "
                        "0.001); auto = int8 where the weights have a twin, else onnxruntime when installed, else torch")
    add_refiner_option(p)


def add_refiner_option(p: argparse.ArgumentParser) -> None:
    """``--refiner``, the detector's second stages on its pole and tool boxes (``Detector(refiner=...)``)."""
    p.add_argument("--refiner", nargs="+", default="auto", metavar="REFINER",
                   help="box refiners (second stages on the detector's pole and tool boxes): auto = the shipped "
                        "ones that were trained on these detector weights, off, or their weights files")


def register(sub) -> None:
    train = sub.add_parser("train", help="train the vision models on a generated dataset",
                           description="Train the vision models from scratch on our synthetic data.")
    models = train.add_subparsers(dest="model_kind", metavar="MODEL")
    models.required = True
    p = models.add_parser("detector", help="YOLOv3-style detector (ultralytics)",
                          formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                          description="Train the YOLOv3-style detector from its model YAML (no "
                          "downloaded weights). Writes RUN/weights/best.pt and RUN/train.json.")
    p.add_argument("--data", type=Path, required=True, help="dataset folder from `asap generate peg`")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--model", choices=("yolov3-tiny", "yolov3"), default="yolov3-tiny")
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--imgsz", type=int, default=640, help="training size (multiple of 32)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="data-loader workers")
    p.add_argument("--fraction", type=float, default=1.0, help="fraction of the train split to use")
    p.add_argument("--init", type=Path, default=None, help="start from these weights (fine-tuning) instead of scratch")
    p.add_argument("--resume", action="store_true",
                   help="go on with the interrupted run in --out from its last saved epoch (repeat "
                   "the run's own command with --resume; train.json is written only when all epochs ran)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an interrupted run in --out (without it a fresh run refuses to: its epochs would be lost)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads (default: every core; ultralytics alone would leave one idle)")
    p.add_argument("--assign", choices=ASSIGNERS, default="tal",
                   help="label assignment: tal, ultralytics' task-aligned assigner; smallest, the same "
                   "with an anchor point two boxes claim given to the smaller box (FCOS's rule: tool "
                   "tips inside peg boxes, poles under rings; vision/training/assignment.py)")
    p.add_argument("--install", action="store_true",
                   help="copy the best weights and their provenance to vision/weights/ (the default weights)")
    p.add_argument("--inference-imgsz", type=int, default=None,
                   help="with --install: the size the installed weights predict at by default "
                   "(default: the training size)")
    p.set_defaults(func=run_train_detector)

    s = models.add_parser("segmenter", help="Mask R-CNN instance segmenter (torchvision)",
                          formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                          description="Train Mask R-CNN (no downloaded weights) on the dataset's COCO "
                          "annotations. The default backbone is our trained detector's, frozen "
                          "(its layers are copied into the checkpoint); mobilenet_v3 and resnet50 "
                          "train from scratch. Writes RUN/segmenter.pt and RUN/train.json after every "
                          "epoch (train.json's `complete` says whether all epochs ran).")
    s.add_argument("--data", type=Path, required=True, help="dataset folder from `asap generate peg`")
    s.add_argument("--out", type=Path, required=True, help="run folder")
    s.add_argument("--backbone", choices=("detector", "mobilenet_v3", "resnet50"), default="detector",
                   help="detector: the frozen features of --detector-weights")
    s.add_argument("--detector-weights", type=Path, default=None,
                   help="with --backbone detector: these detector weights (default: the shipped ones)")
    s.add_argument("--epochs", type=int, default=10)
    s.add_argument("--batch", type=int, default=2)
    s.add_argument("--lr", type=float, default=0.02)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--max-images", type=int, default=None, help="use at most this many train images")
    s.add_argument("--install", action="store_true", help="copy the weights to vision/weights/ (the default)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=run_train_segmenter)

    r = models.add_parser("refiner", help="pole or tool box refiner (a second stage on the detector's boxes)",
                          formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                          description="Train the small CNN that refines each pole (or tool tip) box of the "
                          "detector from the image around it (vision/box_refiner.py). Samples: the detector's "
                          "boxes on the dataset's annotated objects plus jittered true boxes and, for its "
                          "verification (the probability that a box lies on such an object: it multiplies a "
                          "pole's score, and replaces a tool tip's), the detector's boxes on none; the last "
                          "15 %% of the frames are held out and reported. Writes RUN/pole_refiner.pt (or "
                          "RUN/tool_refiner.pt) and RUN/train.json.")
    r.add_argument("--class", dest="cls", choices=("pole", "tool"), default="pole",
                   help="which class's boxes: pole (the detector's best box on each pole, scores multiplied) "
                   "or tool (its 16 best tool boxes a frame down to score 0.001, the network reading their "
                   "scores and giving new ones)")
    r.add_argument("--data", type=Path, nargs="+", required=True,
                   help="dataset folder(s) from `asap generate peg` (the held-out frames are the last one's end)")
    r.add_argument("--out", type=Path, required=True, help="run folder")
    r.add_argument("--detector-weights", type=Path, default=None,
                   help="the detector whose pole boxes it learns to correct (default: the shipped one)")
    r.add_argument("--epochs", type=int, default=8)
    r.add_argument("--lr", type=float, default=2e-3)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--no-verify", dest="verify", action="store_false",
                   help="boxes only: no verification logit, the poles' scores pass unchanged (the fifty-third "
                   "session's refiner)")
    r.add_argument("--install", action="store_true", help="copy the weights to vision/weights/ (the default)")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.set_defaults(func=run_train_refiner)
    recognition.register_train(models)

    q = sub.add_parser("quantize", help="make a model's int8 twin for faster CPU inference",
                       description="Make the int8 twin of the detector (ONNX Runtime static quantization, "
                       "calibrated on a dataset's frames) beside its weights (W.pt -> W_int8.onnx + W_int8.json), "
                       "where the detector's auto and int8 backends find it.")
    qm = q.add_subparsers(dest="model_kind", metavar="MODEL")
    qm.required = True
    qd = qm.add_parser("detector", help="the YOLOv3-style detector", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Statically quantize the detector's ONNX twin to int8 (QDQ; weights per channel, "
                       "activations per tensor; the Detect head's decoding left in float32), calibrated on "
                       "frames of the detector's training recipe (a dataset from `asap generate peg`). Check "
                       "the result with `asap eval detection --backend int8` against `--backend onnxruntime`.")
    qd.add_argument("--data", type=Path, required=True, help="calibration dataset folder (its frames at the size "
                    "the detector will see)")
    qd.add_argument("--split", default="train", help="which split's frames to calibrate on")
    qd.add_argument("--frames", type=int, default=48, help="calibration frames (the split's first N)")
    qd.add_argument("--weights", type=Path, default=None, help="detector weights (default: the shipped ones)")
    qd.add_argument("--imgsz", type=int, default=None, help="inference size (default: the weights' own)")
    qd.add_argument("--method", choices=("percentile", "minmax"), default="percentile",
                    help="activation range calibration: percentile (99.999 %%, robust to glints) or minmax")
    qd.set_defaults(func=run_quantize_detector)

    d = sub.add_parser("detect", help="detect pegs, poles and tools in images",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                       description="Run the detector on a dataset folder, an image folder or one image. "
                       "Writes detections.json (COCO results format) and overlay PNGs.")
    d.add_argument("--source", type=Path, required=True, help="dataset folder, image folder or image file")
    d.add_argument("--weights", type=Path, default=None, help="detector weights (default: the shipped ones of the dataset's task, meta.json \"task\": peg or skin)")
    d.add_argument("--split", default=None, help="with a dataset folder: which split (default: test, else all)")
    d.add_argument("--out", type=Path, default=Path("out/detect"), help="output folder")
    d.add_argument("--masks", action="store_true", help="add instance masks (RLE) from the segmenter")
    d.add_argument("--segmenter", type=Path, default=None, help="segmenter weights (default: the shipped ones of the dataset's task)")
    add_detector_run_options(d)
    d.add_argument("--conf", type=float, default=DEFAULT_CONF, help="score threshold")
    d.add_argument("--imgsz", type=int, default=None, help="inference size (default: the size recorded with installed weights, else the training size)")
    d.add_argument("--max-overlays", type=int, default=50, help="overlay PNGs to write (0 = none)")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=run_detect)


def run_train_detector(args: argparse.Namespace) -> int:
    from vision.detector import check_inference_imgsz
    from vision.training.detector import TrainRequest, install_weights, train_detector

    # checked before training, not after hours of it
    if args.inference_imgsz is not None:
        try:
            if not args.install:
                raise ValueError("--inference-imgsz needs --install")
            check_inference_imgsz(args.inference_imgsz)
        except ValueError as exc:
            print(f"asap train detector: error: {exc}", file=sys.stderr)
            return 2
    try:
        record = train_detector(TrainRequest(data=args.data, out=args.out, model=args.model, epochs=args.epochs,
                                             imgsz=args.imgsz, batch=args.batch, seed=args.seed,
                                             workers=args.workers, fraction=args.fraction, init=args.init,
                                             resume=args.resume, assign=args.assign, overwrite=args.overwrite,
                                             threads=args.threads,
                                             command=" ".join(["asap", *sys.argv[1:]])))
    except (FileNotFoundError, ValueError) as exc:
        print(f"asap train detector: error: {exc}", file=sys.stderr)
        return 2
    m = record["final_metrics"]
    print(f"trained {args.model} for {args.epochs} epochs: mAP50 {m.get('metrics/mAP50(B)', float('nan')):.3f}, "
          f"mAP50-95 {m.get('metrics/mAP50-95(B)', float('nan')):.3f} (val); weights {args.out / 'weights' / 'best.pt'}")
    if args.install:
        target = install_weights(args.out, inference_imgsz=args.inference_imgsz)
        print(f"installed as the default detector weights of its task ({target})")
    return 0


def run_quantize_detector(args: argparse.Namespace) -> int:
    from common.dataset_format import DatasetError, open_dataset
    from vision.detector import DEFAULT_WEIGHTS, WeightsError
    from vision.quantize import quantize_detector, twin_paths

    prog = "asap quantize detector"
    weights = args.weights or DEFAULT_WEIGHTS
    try:
        if not 1 <= args.frames <= 10000:
            raise ValueError(f"--frames must be in 1..10000, got {args.frames}")
        if not weights.is_file():
            raise ValueError(f"--weights {weights} does not exist")
        ds = open_dataset(args.data, split=args.split)
        frames = ds.frames(args.split)[: args.frames]
        out, meta_path = twin_paths(weights)
        print(f"{prog}: calibrating on {len(frames)} frames of {args.data} ({args.split}); writing {out}", file=sys.stderr)
        meta = quantize_detector(weights, [f.image_path for f in frames], out, imgsz=args.imgsz, method=args.method,
                                 record={"command": " ".join(["asap", *sys.argv[1:]]),
                                         "calibration_data": {"folder": str(args.data), "split": args.split,
                                                              "seed": ds.meta.get("seed"), "frames": len(frames)}})
    except (DatasetError, ValueError, WeightsError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    print(f"{prog}: wrote {out} and {meta_path.name} (input {meta['input_shape'][0]}x{meta['input_shape'][1]}, "
          f"{meta['seconds']:.0f} s); the detector's auto backend now runs it for these weights")
    return 0


def run_train_segmenter(args: argparse.Namespace) -> int:
    from vision.detector import WeightsError
    from vision.segmenter import Segmenter, default_segmenter_weights
    from vision.training.segmenter import SegmenterTrainRequest, install_segmenter, train_segmenter

    try:
        meta = train_segmenter(SegmenterTrainRequest(data=args.data, out=args.out, backbone=args.backbone,
                                                     detector_weights=args.detector_weights,
                                                     epochs=args.epochs, batch=args.batch, lr=args.lr,
                                                     seed=args.seed, max_images=args.max_images,
                                                     progress=not args.quiet,
                                                     command=" ".join(["asap", *sys.argv[1:]])))
    except (FileNotFoundError, ValueError, WeightsError) as exc:
        print(f"asap train segmenter: error: {exc}", file=sys.stderr)
        return 2
    print(f"trained Mask R-CNN ({args.backbone}) on {meta['train_images']} images: final loss "
          f"{meta['final_loss']:.3f}; weights {args.out / 'segmenter.pt'}")
    if args.install:
        run = Segmenter(args.out / "segmenter.pt")    # the run's weights load (checked) before they are installed
        target = default_segmenter_weights(run.task)
        install_segmenter(args.out / "segmenter.pt", target)
        print(f"installed as the default segmenter weights of its task ({target})")
    return 0


def run_train_refiner(args: argparse.Namespace) -> int:
    from common.files import install_file
    from vision.box_refiner import CLASS_NAMES, REFINER_FILES, WEIGHTS_DIR, BoxRefiner
    from vision.detector import WeightsError
    from vision.training.refiner import train_refiner

    name = args.cls
    cls = next(k for k, v in CLASS_NAMES.items() if v == name)
    try:
        meta = train_refiner(args.data, args.out, seed=args.seed, epochs=args.epochs, lr=args.lr, cls=cls,
                             detector_weights=args.detector_weights, verify=args.verify, progress=not args.quiet,
                             command=" ".join(["asap", *sys.argv[1:]]))
    except (FileNotFoundError, ValueError, WeightsError) as exc:
        print(f"asap train refiner: error: {exc}", file=sys.stderr)
        return 2
    last, weights = meta["history"][-1], args.out / REFINER_FILES[cls]
    print(f"trained the {name} refiner on {meta['train_samples']} samples; held-out detector boxes at IoU >= 0.5 "
          f"{last['det_hit_before']:.3f} -> {last['det_hit_after']:.3f}, mean IoU {last['det_iou_before']:.3f} -> "
          f"{last['det_iou_after']:.3f}; weights {weights}")
    if args.verify:
        print(f"held-out detector {name} boxes the score filter keeps: on {name}s "
              f"{last[f'on_{name}_kept_before']:.3f} -> {last[f'on_{name}_kept_after']:.3f}, off {name}s "
              f"{last[f'off_{name}_kept_before']:.3f} -> {last[f'off_{name}_kept_after']:.3f}")
    if args.install:
        BoxRefiner(weights)           # the run's weights load (checked) before they are installed
        target = WEIGHTS_DIR / REFINER_FILES[cls]
        install_file(weights, target)
        install_file(args.out / "train.json", target.with_suffix(".json"))
        print(f"installed as the default {name} refiner ({target})")
    return 0


def run_detect(args: argparse.Namespace) -> int:
    from vision.detect_run import DetectError, detect_source

    try:
        summary = detect_source(args.source, out=args.out, weights=args.weights, split=args.split, refiner=args.refiner,
                                masks=args.masks, segmenter_weights=args.segmenter, mask_source=args.mask_source,
                                conf=args.conf, imgsz=args.imgsz, backend=args.backend,
                                max_overlays=args.max_overlays, progress=not args.quiet)
    except DetectError as exc:
        print(f"asap detect: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0
