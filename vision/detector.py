"""YOLOv3-style detector of pegs, poles and tool tips, through ultralytics.

Built from a model YAML (no downloaded weights) and trained on our synthetic datasets. The
default is ``vision/models/yolov3-tiny-asap.yaml`` (YOLOv3-tiny backbone, half width, three
scales); the full YOLOv3 (ultralytics' ``yolov3u.yaml``) is selectable. ``Detector.predict``
returns float32 (N, 6) ``[x1, y1, x2, y2, score, class]`` in pixels of the input image.
"""

from __future__ import annotations

import platform
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.classes import CATEGORIES
from common.files import first_line, read_json
from common.images import check_rgb

CLASS_NAMES = CATEGORIES  # the detector's class index = position in common.classes.CATEGORIES
MODELS_DIR = Path(__file__).parent / "models"
WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "detector.pt"
MODEL_YAMLS = {"yolov3-tiny": str(MODELS_DIR / "yolov3-tiny-asap.yaml"), "yolov3": "yolov3u.yaml"}
TRAIN_HINT = ("train them with `asap train detector --data DATASET --out RUN --install` "
              "(see README, 'Default weights')")


class WeightsError(RuntimeError):
    """Detector weights are missing or do not match our classes; the message names the fix."""


def check_weights_file(weights: Path) -> None:
    """WeightsError unless ``weights`` is a file in PyTorch's checkpoint format (a zip): cheap,
    before anything is loaded (else ultralytics answers with advice to download a model, which
    we never do)."""
    if not weights.is_file():
        raise WeightsError(f"no detector weights at {weights}; {TRAIN_HINT}")
    if not zipfile.is_zipfile(weights):
        raise WeightsError(f"{weights} is not a PyTorch checkpoint (.pt); {TRAIN_HINT}")


def load_yolo(weights: Path):
    """The ultralytics ``YOLO`` of ``weights``, offline; :class:`WeightsError` naming the training
    command when the file is missing, unreadable or for other classes."""
    from vision.ultralytics_env import import_ultralytics

    import_ultralytics()
    from ultralytics import YOLO

    check_weights_file(weights)
    try:
        model = YOLO(str(weights), task="detect")
    except Exception as exc:  # noqa: BLE001 - torch/ultralytics raise many kinds
        raise WeightsError(f"cannot load detector weights {weights}: {first_line(exc)}; {TRAIN_HINT}") from exc
    names = tuple(model.names[i] for i in sorted(model.names))
    if names != CLASS_NAMES:
        raise WeightsError(f"detector weights {weights} predict classes {names}, not {CLASS_NAMES}; {TRAIN_HINT}")
    return model


class Detector:
    """A trained detector.

    Args:
        weights: a ``.pt`` checkpoint from ``asap train detector``; default: the shipped weights.
        imgsz: inference size (pixels, longest side; a multiple of 32); default: the
            ``inference_imgsz`` recorded with installed weights (:func:`install_weights`), else
            the size the weights were trained at.
        conf: score threshold of the raw detector (the false-positive filters come after).
        iou: NMS IoU threshold.
        max_det: at most this many detections per image.
    """

    def __init__(self, weights: str | Path | None = None, *, imgsz: int | None = None, conf: float = 0.25,
                 iou: float = 0.6, max_det: int = 100) -> None:
        self.weights = Path(weights) if weights else DEFAULT_WEIGHTS
        self.model = load_yolo(self.weights)
        trained_at = (getattr(self.model, "ckpt", None) or {}).get("train_args", {}).get("imgsz", 640)
        self.imgsz = int(imgsz or (provenance(self.weights) or {}).get("inference_imgsz") or trained_at)
        self.conf, self.iou, self.max_det = conf, iou, max_det

    def predict(self, image: np.ndarray) -> np.ndarray:
        """Detect objects in one RGB uint8 (H, W, 3) image.

        Returns:
            float32 (N, 6) ``[x1, y1, x2, y2, score, class]``; class 0 peg, 1 pole, 2 tool.
        """
        return self.predict_batch([image])[0]

    def predict_batch(self, images: list[np.ndarray]) -> list[np.ndarray]:
        """:meth:`predict` over several images at once; one (N_i, 6) array each."""
        import torch

        bgr = [np.ascontiguousarray(check_rgb(im, f"image {i}")[..., ::-1]) for i, im in enumerate(images)]
        threads = torch.get_num_threads()
        try:
            with torch.inference_mode():
                results = self.model.predict(bgr, imgsz=self.imgsz, conf=self.conf, iou=self.iou,
                                             max_det=self.max_det, device="cpu", verbose=False)
        finally:
            # ultralytics' CPU device set-up leaves torch at cpu_count - 1 threads (one core spared
            # for its training data loaders): on 2 cores that halves inference speed, for this model
            # and for every torch model run after it in the process (the segmenter)
            torch.set_num_threads(threads)
        out = []
        for r in results:
            b = r.boxes
            out.append(np.column_stack([b.xyxy.numpy(), b.conf.numpy(), b.cls.numpy()]).astype(np.float32)
                       if len(b) else np.zeros((0, 6), np.float32))
        return out


@dataclass(frozen=True)
class TrainRequest:
    data: Path
    out: Path
    model: str = "yolov3-tiny"
    epochs: int = 30
    imgsz: int = 640
    batch: int = 16
    seed: int = 0
    workers: int = 2
    patience: int = 50
    fraction: float = 1.0
    close_mosaic: int = 2          # last epochs without mosaic augmentation
    warmup_epochs: float = 1.0
    init: Path | None = None       # start from these weights (a previous run) instead of the YAML
    command: str | None = None     # the command line that asked for this run (provenance)


def _dataset_meta(data: Path) -> dict:
    from common.dataset_format import open_dataset

    meta = open_dataset(data).meta       # DatasetError (a ValueError) if it is not a dataset
    if "train" not in meta.get("splits", {"train": 1}) or "val" not in meta.get("splits", {"val": 1}):
        raise ValueError(f"dataset {data} needs both a train and a val split to train on")
    return meta


def train_detector(req: TrainRequest) -> dict:
    """Train with ultralytics from the model YAML; returns the provenance record.

    Writes ``req.out/weights/best.pt`` (fp16, ultralytics' format), the ultralytics run files
    (results.csv, plots) and ``req.out/train.json`` (command, seed, dataset meta and config,
    final metrics, versions).
    """
    if req.model not in MODEL_YAMLS:
        raise ValueError(f"unknown model {req.model!r}; choose one of {', '.join(MODEL_YAMLS)}")
    if req.epochs < 1 or req.imgsz < 32 or req.imgsz % 32 or req.batch < 1:
        raise ValueError(f"need --epochs >= 1, --batch >= 1 and --imgsz a positive multiple of 32, got "
                         f"{req.epochs}, {req.batch} and {req.imgsz}")
    data = Path(req.data).resolve()
    meta = _dataset_meta(data)
    from vision.ultralytics_env import import_ultralytics

    import_ultralytics()
    import torch
    from ultralytics import YOLO

    out = Path(req.out).resolve()
    # fine-tuning starts from weights that pass the same checks (exist, our classes) as for prediction
    model = load_yolo(Path(req.init)) if req.init is not None else YOLO(MODEL_YAMLS[req.model], task="detect")
    model.train(data=str(data / "data.yaml"), epochs=req.epochs, imgsz=req.imgsz, batch=req.batch,
                seed=req.seed, deterministic=True, device="cpu", workers=req.workers,
                project=str(out.parent), name=out.name, exist_ok=True, patience=req.patience,
                amp=False, plots=True, verbose=False, fraction=req.fraction,
                close_mosaic=req.close_mosaic, warmup_epochs=req.warmup_epochs)
    best = out / "weights" / "best.pt"
    if not best.is_file():
        raise RuntimeError(f"training finished without {best}")
    metrics = {}
    csv = out / "results.csv"
    if csv.is_file():
        lines = [ln.split(",") for ln in csv.read_text().strip().splitlines()]
        metrics = {k.strip(): float(v) for k, v in zip(lines[0], lines[-1])}
    record = {
        "command": req.command,
        "model": req.model, "model_yaml": Path(MODEL_YAMLS[req.model]).name, "epochs": req.epochs,
        "imgsz": req.imgsz, "batch": req.batch, "seed": req.seed, "fraction": req.fraction,
        "close_mosaic": req.close_mosaic, "warmup_epochs": req.warmup_epochs,
        "init": str(req.init) if req.init else None,
        "init_provenance": provenance(req.init) if req.init is not None else None,
        "dataset": {"path": str(data), "seed": meta.get("seed"), "frames": meta.get("frames"),
                    "turbulence": meta.get("turbulence"), "size": meta.get("size"),
                    "splits": meta.get("splits"), "config": meta.get("config")},
        "final_metrics": metrics, "classes": list(CLASS_NAMES),
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "ultralytics": __import__("ultralytics").__version__},
    }
    from common.files import atomic_write_json

    atomic_write_json(out / "train.json", record)
    return record


def provenance(weights: Path) -> dict | None:
    """The training record of ``weights``: the JSON next to installed weights
    (vision/weights/detector.json), or RUN/train.json for RUN/weights/*.pt; None when there is none."""
    weights = Path(weights)
    for rec in (weights.with_suffix(".json"), weights.resolve().parent.parent / "train.json"):
        if rec.is_file():
            return read_json(rec)
    return None


def check_inference_imgsz(imgsz: int) -> None:
    """ValueError unless ``imgsz`` is a positive multiple of 32 (the detector's largest stride)."""
    if imgsz < 32 or imgsz % 32:
        raise ValueError(f"inference_imgsz must be a positive multiple of 32, got {imgsz}")


def install_weights(run: Path, target: Path = DEFAULT_WEIGHTS, *, inference_imgsz: int | None = None) -> None:
    """Copy a run's best weights and provenance to the shipped default location (atomic).

    ``inference_imgsz`` (a multiple of 32) is recorded in the installed JSON as the size
    :class:`Detector` predicts at by default (else the training size): a detector trained at one
    size may be better at another (measure with ``asap eval detection --imgsz``)."""
    from common.files import atomic_write_json, install_file

    if inference_imgsz is not None:
        check_inference_imgsz(inference_imgsz)
    install_file(Path(run) / "weights" / "best.pt", target)
    record = read_json(Path(run) / "train.json")
    if inference_imgsz is not None:
        record["inference_imgsz"] = int(inference_imgsz)
    atomic_write_json(target.with_suffix(".json"), record)
