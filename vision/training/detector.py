"""Training the detector (ultralytics, from the model YAML, on our synthetic datasets) and
installing a run's weights as the shipped default. Inference (:class:`vision.detector.Detector`)
never imports this module."""

from __future__ import annotations

import platform
from dataclasses import dataclass
from pathlib import Path

from common.files import read_json
from common.classes import dataset_categories
from vision.detector import MODEL_YAMLS, check_inference_imgsz, default_weights, load_yolo, provenance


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
        "final_metrics": metrics, "task": meta.get("task", "peg"),
        "classes": list(dataset_categories(meta.get("task", "peg"))),
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "ultralytics": __import__("ultralytics").__version__},
    }
    from common.files import atomic_write_json

    atomic_write_json(out / "train.json", record)
    return record


def install_weights(run: Path, target: Path | None = None, *, inference_imgsz: int | None = None) -> Path:
    """Copy a run's best weights and provenance to the shipped default location of its task
    (atomic; ``target`` overrides it); returns where they went.

    ``inference_imgsz`` (a multiple of 32) is recorded in the installed JSON as the size
    :class:`Detector` predicts at by default (else the training size): a detector trained at one
    size may be better at another (measure with ``asap eval detection --imgsz``)."""
    from common.files import atomic_write_json, install_file

    if inference_imgsz is not None:
        check_inference_imgsz(inference_imgsz)
    record = read_json(Path(run) / "train.json")
    target = Path(target) if target is not None else default_weights(record.get("task", "peg"))
    install_file(Path(run) / "weights" / "best.pt", target)
    if inference_imgsz is not None:
        record["inference_imgsz"] = int(inference_imgsz)
    atomic_write_json(target.with_suffix(".json"), record)
    return target
