"""Training the detector (ultralytics, from the model YAML, on our synthetic datasets) and
installing a run's weights as the shipped default. Inference (:class:`vision.detector.Detector`)
never imports this module."""

from __future__ import annotations

import os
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
    overwrite: bool = False        # a fresh run may replace an interrupted one in ``out``
    threads: int | None = None     # torch threads (default: every core; ultralytics' own is cores - 1)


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
    """A run's own settings, recorded when it began (``assign``, the dataset's identity, the model,
    the init weights and their provenance, the threads); a run from before they were recorded
    used the defaults and has no others."""
    return {"assign": "tal", **(read_json(out / _OPTIONS_FILE) if (out / _OPTIONS_FILE).is_file() else {})}


def _dataset_identity(meta: dict) -> dict:
    """What makes a dataset the same wherever its folder is (a resume on another machine finds it
    at another path): its seed, frames, size, turbulence, splits and generator config."""
    return _json_roundtrip({k: meta.get(k) for k in ("seed", "frames", "size", "turbulence", "splits", "config", "task")})


def _json_roundtrip(obj):
    """``obj`` as it reads back from JSON (tuples as lists), for comparing with a stored copy."""
    import json

    return json.loads(json.dumps(obj))


def _load_checkpoint(path: Path) -> dict | None:
    """An ultralytics checkpoint, or None when it does not load (ultralytics saves it in place,
    not atomically: a kill then leaves it torn)."""
    import pickle
    import zipfile

    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, EOFError, RuntimeError, pickle.UnpicklingError, zipfile.BadZipFile):
        return None


def _interrupted_state(out: Path) -> str | None:
    """What the interrupted run in ``out`` has (its last.pt and no train.json), in words; None
    when there is none or the run completed (train.json written). A last.pt without its
    optimizer is a run stopped in its wrap-up (ultralytics strips last.pt before it validates
    best.pt), one that does not load was torn by a kill while being saved: both are interrupted."""
    last = out / "weights" / "last.pt"
    if not last.is_file() or (out / "train.json").is_file():
        return None
    ckpt = _load_checkpoint(last)
    if ckpt is None:
        return "its last.pt does not load: torn while being saved"
    if ckpt.get("optimizer") is None or int(ckpt.get("epoch", -1)) < 0:
        return "every epoch trained, stopped in its wrap-up"
    return f"{int(ckpt['epoch']) + 1} epoch(s) trained"


def _check_resumable(req: TrainRequest, data: Path, meta: dict, out: Path) -> tuple[Path, bool]:
    """(the interrupted run's ``last.pt`` in ``out``, whether its epochs have all run), after
    checking that ``req`` asks for the same training (the same dataset, wherever it now is;
    epochs, size, batch, seed, assigner, model). All epochs run but no train.json: the run was
    stopped in its wrap-up (validating best.pt, stripping the optimizer), which only the record
    is missing from. ValueError/FileNotFoundError name what differs or is missing."""
    last = out / "weights" / "last.pt"
    if not last.is_file():
        raise FileNotFoundError(f"--resume: {last} does not exist (no interrupted run in {out})")
    if (out / "train.json").is_file():
        raise ValueError(f"--resume: the run in {out} is complete (train.json written); nothing to resume")
    ckpt = _load_checkpoint(last)
    if ckpt is None:
        raise ValueError(f"--resume: {last} does not load (torn while being saved, the run killed then): "
                         "nothing to go on from; start the run again with --overwrite")
    args = ckpt.get("train_args", {})
    stripped = ckpt.get("optimizer") is None or int(ckpt.get("epoch", -1)) < 0
    trained_all = stripped or int(ckpt["epoch"]) + 1 >= int(args.get("epochs", req.epochs))
    if trained_all and not (out / "weights" / "best.pt").is_file():
        raise ValueError(f"--resume: {last} holds no training state to go on from and {out} has no best.pt")
    wanted = {k: getattr(req, k) for k in _RESUME_KEYS}
    differ = [f"{k} {args.get(k)!r} (asked {v!r})" for k, v in wanted.items() if args.get(k) != v]
    options = _run_options(out)
    if "dataset" in options:        # the dataset's identity: its folder may have moved
        if options["dataset"] != _dataset_identity(meta):
            differ.append(f"the dataset (its seed, frames or config; {data} is seed {meta.get('seed')}, "
                          f"{meta.get('frames')} frames, the run's was seed {options['dataset'].get('seed')}, "
                          f"{options['dataset'].get('frames')} frames)")
    elif args.get("data") != str(data / "data.yaml"):
        differ.append(f"data {args.get('data')!r} (asked {str(data / 'data.yaml')!r})")
    if options["assign"] != req.assign:
        differ.append(f"assign {options['assign']!r} (asked {req.assign!r})")
    if options.get("model", req.model) != req.model:
        differ.append(f"model {options['model']!r} (asked {req.model!r})")
    if differ:
        raise ValueError(f"--resume: the interrupted run in {out} differs from this command: " + ", ".join(differ)
                         + "; repeat the run's own command with --resume")
    return last, trained_all


def _with_callbacks(yolo, assign: str, threads: int):
    """``yolo`` (an ultralytics YOLO about to train), its losses to use the assigner ``assign``
    and torch ``threads`` threads. The assigner is installed after the trainer's setup (its EMA
    copy taken, a resumed state loaded), before the first batch, in the EMA copy too (it computes
    the validation losses: train and val alike). The threads: ultralytics' CPU set-up leaves
    ``cores - 1`` (one thread on 2 cores: half the machine idle), reset after it, each epoch and
    each validation."""
    import torch

    from vision.training.assignment import install_assigner

    def install(trainer):
        from ultralytics.utils.torch_utils import unwrap_model

        for model in (unwrap_model(trainer.model), getattr(trainer.ema, "ema", None)):
            if model is not None:
                install_assigner(model, assign)

    def pin_threads(trainer):
        torch.set_num_threads(threads)

    yolo.add_callback("on_pretrain_routine_start", pin_threads)
    yolo.add_callback("on_train_epoch_start", pin_threads)
    yolo.add_callback("on_val_start", pin_threads)      # the final validation of best.pt sets them up again
    yolo.add_callback("on_pretrain_routine_end", install)
    return yolo


def train_detector(req: TrainRequest) -> dict:
    """Train with ultralytics from the model YAML; returns the provenance record.

    Writes ``req.out/weights/best.pt`` (fp16, ultralytics' format), the ultralytics run files
    (results.csv, plots) and ``req.out/train.json`` (command, seed, dataset meta and config,
    final metrics, best.pt's own metrics, versions, threads), the last only when every epoch has
    run. ``req.resume`` goes on from the epoch an interrupted run (same request; its folder and
    dataset may have moved) last saved, with the optimizer, learning-rate schedule and EMA as
    they were; not bit for bit as if it had not stopped (ultralytics seeds its random draws
    afresh when it resumes), so ``train.json`` keeps the first command as ``command`` and the
    later ones in ``resumed_by``. A fresh run refuses to replace an interrupted one in ``out``
    unless ``req.overwrite`` (forgetting ``--resume`` would lose its epochs).
    """
    from vision.training.assignment import check_assigner

    if req.model not in MODEL_YAMLS:
        raise ValueError(f"unknown model {req.model!r}; choose one of {', '.join(MODEL_YAMLS)}")
    check_assigner(req.assign)
    if req.threads is not None and req.threads < 1:
        raise ValueError(f"need --threads >= 1, got {req.threads}")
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
    threads = req.threads or os.cpu_count() or 1

    if req.resume:
        last, trained_all = _check_resumable(req, data, meta, out)
        _log_command(commands_file, req)
        options = _run_options(out)        # a resume on another machine may train with other threads
        atomic_write_json(out / _OPTIONS_FILE, {**options, "resumed_threads": [*options.get("resumed_threads", []),
                                                                             threads]})
        if not trained_all:
            # save_dir: last.pt holds the folder it was written in, which may have moved since
            _with_callbacks(YOLO(str(last), task="detect"), req.assign, threads).train(
                resume=True, data=str(data / "data.yaml"), workers=req.workers, save_dir=str(out))
        elif torch.load(out / "weights" / "best.pt", map_location="cpu", weights_only=False).get("optimizer") is not None:
            from ultralytics.utils.torch_utils import strip_optimizer

            strip_optimizer(out / "weights" / "best.pt")    # stopped before ultralytics' own wrap-up did it
    else:
        state = None if req.overwrite else _interrupted_state(out)
        if state is not None:
            raise ValueError(f"{out} holds an interrupted run ({state}, no train.json): go on with it with "
                             "--resume, or replace it with --overwrite")
        # fine-tuning starts from weights that pass the same checks (exist, our classes) as for prediction
        model = load_yolo(Path(req.init)) if req.init is not None else YOLO(MODEL_YAMLS[req.model], task="detect")
        out.mkdir(parents=True, exist_ok=True)
        (out / "train.json").unlink(missing_ok=True)     # a rerun in the same folder is not complete yet
        (out / "weights" / "last.pt").unlink(missing_ok=True)   # nor may --resume take an older run's state
        atomic_write_json(out / _OPTIONS_FILE, {
            "assign": req.assign, "dataset": _dataset_identity(meta), "model": req.model, "threads": threads,
            "init": str(req.init) if req.init else None,
            # read now: the init file may be gone or replaced when a resumed run ends elsewhere
            "init_provenance": provenance(req.init) if req.init is not None else None})
        commands_file.write_text("")
        _log_command(commands_file, req)
        _with_callbacks(model, req.assign, threads)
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
    options = _run_options(out)
    best_metrics = torch.load(best, map_location="cpu", weights_only=False).get("train_metrics")
    record = {
        "command": commands[0],
        "model": options.get("model", req.model), "model_yaml": Path(MODEL_YAMLS[options.get("model", req.model)]).name,
        "epochs": req.epochs,
        "imgsz": req.imgsz, "batch": req.batch, "seed": req.seed, "fraction": req.fraction,
        "close_mosaic": req.close_mosaic, "warmup_epochs": req.warmup_epochs, "assign": req.assign,
        "init": options["init"] if "init" in options else (str(req.init) if req.init else None),
        "init_provenance": (options["init_provenance"] if "init_provenance" in options
                            else provenance(req.init) if req.init is not None else None),
        "threads": options.get("threads"), "resumed_threads": options.get("resumed_threads", []),
        "dataset": {"path": str(data), "seed": meta.get("seed"), "frames": meta.get("frames"),
                    "turbulence": meta.get("turbulence"), "size": meta.get("size"),
                    "splits": meta.get("splits"), "config": meta.get("config")},
        "final_metrics": metrics, "best_metrics": best_metrics, "task": meta.get("task", "peg"),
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
