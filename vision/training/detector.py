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
    resume: bool = False           # go on with the interrupted run in ``out`` (its weights/last.pt)
    assign: str = "tal"            # label assignment (vision.training.assignment.ASSIGNERS)


def _dataset_meta(data: Path) -> dict:
    from common.dataset_format import open_dataset

    meta = open_dataset(data).meta       # DatasetError (a ValueError) if it is not a dataset
    if "train" not in meta.get("splits", {"train": 1}) or "val" not in meta.get("splits", {"val": 1}):
        raise ValueError(f"dataset {data} needs both a train and a val split to train on")
    return meta


# what an interrupted run must share with the request that resumes it (ultralytics' train_args)
_RESUME_KEYS = ("epochs", "imgsz", "batch", "seed", "fraction", "close_mosaic", "warmup_epochs")


# our own settings of a run, which ultralytics' train_args cannot hold (its keys are fixed)
_OPTIONS_FILE = "options.json"


def _run_options(out: Path) -> dict:
    """A run's own settings (``assign``); a run from before they were recorded used the defaults."""
    return {"assign": "tal", **(read_json(out / _OPTIONS_FILE) if (out / _OPTIONS_FILE).is_file() else {})}


def _check_resumable(req: TrainRequest, data: Path, out: Path) -> Path:
    """The interrupted run's ``last.pt`` in ``out``, after checking that ``req`` asks for the
    same training (data, epochs, size, batch, seed, assigner...). ValueError/FileNotFoundError
    name what differs or is missing."""
    import torch

    last = out / "weights" / "last.pt"
    if not last.is_file():
        raise FileNotFoundError(f"--resume: {last} does not exist (no interrupted run in {out})")
    if (out / "train.json").is_file():
        raise ValueError(f"--resume: the run in {out} is complete (train.json written); nothing to resume")
    ckpt = torch.load(last, map_location="cpu", weights_only=False)
    if ckpt.get("optimizer") is None or int(ckpt.get("epoch", -1)) < 0:
        raise ValueError(f"--resume: {last} holds no training state (the run finished)")
    args = ckpt.get("train_args", {})
    wanted = {k: getattr(req, k) for k in _RESUME_KEYS}
    wanted["data"] = str(data / "data.yaml")
    differ = [f"{k} {args.get(k)!r} (asked {v!r})" for k, v in wanted.items() if args.get(k) != v]
    options = _run_options(out)
    if options["assign"] != req.assign:
        differ.append(f"assign {options['assign']!r} (asked {req.assign!r})")
    if differ:
        raise ValueError(f"--resume: the interrupted run in {out} differs from this command: " + ", ".join(differ)
                         + "; repeat the run's own command with --resume")
    return last


def _with_assigner(yolo, assign: str):
    """``yolo`` (an ultralytics YOLO about to train), its losses to use the assigner ``assign``:
    installed after the trainer's setup (its EMA copy taken, a resumed state loaded), before the
    first batch, in the EMA copy too (it computes the validation losses: train and val alike)."""
    from vision.training.assignment import install_assigner

    def install(trainer):
        from ultralytics.utils.torch_utils import unwrap_model

        for model in (unwrap_model(trainer.model), getattr(trainer.ema, "ema", None)):
            if model is not None:
                install_assigner(model, assign)

    yolo.add_callback("on_pretrain_routine_end", install)
    return yolo


def train_detector(req: TrainRequest) -> dict:
    """Train with ultralytics from the model YAML; returns the provenance record.

    Writes ``req.out/weights/best.pt`` (fp16, ultralytics' format), the ultralytics run files
    (results.csv, plots) and ``req.out/train.json`` (command, seed, dataset meta and config,
    final metrics, versions), the last only when every epoch has run. ``req.resume`` goes on
    from the epoch an interrupted run (same request) last saved, as if it had not stopped;
    ``train.json`` then keeps the first command as ``command`` and the later ones in ``resumed_by``.
    """
    from vision.training.assignment import check_assigner

    if req.model not in MODEL_YAMLS:
        raise ValueError(f"unknown model {req.model!r}; choose one of {', '.join(MODEL_YAMLS)}")
    check_assigner(req.assign)
    if req.epochs < 1 or req.imgsz < 32 or req.imgsz % 32 or req.batch < 1:
        raise ValueError(f"need --epochs >= 1, --batch >= 1 and --imgsz a positive multiple of 32, got "
                         f"{req.epochs}, {req.batch} and {req.imgsz}")
    data = Path(req.data).resolve()
    meta = _dataset_meta(data)
    from vision.ultralytics_env import import_ultralytics

    import_ultralytics()
    import torch
    from ultralytics import YOLO

    from common.files import atomic_write_json

    out = Path(req.out).resolve()
    commands_file = out / "commands.txt"   # every command that trained this run, for the provenance

    if req.resume:
        last = _check_resumable(req, data, out)
        _log_command(commands_file, req)
        _with_assigner(YOLO(str(last), task="detect"), req.assign).train(resume=True, data=str(data / "data.yaml"),
                                                                          workers=req.workers)
    else:
        # fine-tuning starts from weights that pass the same checks (exist, our classes) as for prediction
        model = load_yolo(Path(req.init)) if req.init is not None else YOLO(MODEL_YAMLS[req.model], task="detect")
        out.mkdir(parents=True, exist_ok=True)
        (out / "train.json").unlink(missing_ok=True)     # a rerun in the same folder is not complete yet
        (out / "weights" / "last.pt").unlink(missing_ok=True)   # nor may --resume take an older run's state
        atomic_write_json(out / _OPTIONS_FILE, {"assign": req.assign})
        commands_file.write_text("")
        _log_command(commands_file, req)
        _with_assigner(model, req.assign)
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
    commands = _logged_commands(commands_file) or [req.command]
    record = {
        "command": commands[0],
        "model": req.model, "model_yaml": Path(MODEL_YAMLS[req.model]).name, "epochs": req.epochs,
        "imgsz": req.imgsz, "batch": req.batch, "seed": req.seed, "fraction": req.fraction,
        "close_mosaic": req.close_mosaic, "warmup_epochs": req.warmup_epochs, "assign": req.assign,
        "init": str(req.init) if req.init else None,
        "init_provenance": provenance(req.init) if req.init is not None else None,
        "dataset": {"path": str(data), "seed": meta.get("seed"), "frames": meta.get("frames"),
                    "turbulence": meta.get("turbulence"), "size": meta.get("size"),
                    "splits": meta.get("splits"), "config": meta.get("config")},
        "final_metrics": metrics, "task": meta.get("task", "peg"),
        "resumed_by": commands[1:],
        "classes": list(dataset_categories(meta.get("task", "peg"))),
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "ultralytics": __import__("ultralytics").__version__},
    }
    atomic_write_json(out / "train.json", record)
    return record


def _log_command(path: Path, req: TrainRequest) -> None:
    with open(path, "a") as f:
        f.write((req.command or "(called from Python)") + "\n")


def _logged_commands(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.is_file() else []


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
