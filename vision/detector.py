"""YOLOv3-style detector of pegs, poles and tool tips (peg task) or skin, burns and tools (skin
task), through ultralytics.

Built from a model YAML (no downloaded weights) and trained on our synthetic datasets. The
default is ``vision/models/yolov3-tiny-asap.yaml`` (YOLOv3-tiny backbone, half width, three
scales); the full YOLOv3 (ultralytics' ``yolov3u.yaml``) is selectable. ``Detector.predict``
returns a :class:`~vision.detections.Detections` record (boxes in pixels of the input image).
"""

from __future__ import annotations

import warnings
import zipfile
from pathlib import Path

import numpy as np

from common.classes import CATEGORIES, TASK_CATEGORIES, dataset_categories
from common.files import first_line, read_json
from common.images import check_rgb
from vision.detections import Detections

CLASS_NAMES = CATEGORIES  # the peg task's classes; a class index is global (common.classes.ALL_CATEGORIES)
MODELS_DIR = Path(__file__).parent / "models"
WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "detector.pt"
DEFAULT_CONF = 0.25     # the detector's score threshold unless told otherwise (Detector, asap detect --conf)


def default_weights(task: str = "peg") -> Path:
    """The shipped detector weights of ``task``: ``detector.pt`` (peg), ``<task>_detector.pt``."""
    if task not in TASK_CATEGORIES:
        raise ValueError(f"unknown task {task!r}; one of {', '.join(TASK_CATEGORIES)}")
    return DEFAULT_WEIGHTS if task == "peg" else WEIGHTS_DIR / f"{task}_detector.pt"


def task_of_classes(names: tuple[str, ...]) -> str | None:
    """The task whose dataset class list is ``names`` (global ids), or None."""
    return next((t for t in TASK_CATEGORIES if dataset_categories(t) == tuple(names)), None)
MODEL_YAMLS = {"yolov3-tiny": str(MODELS_DIR / "yolov3-tiny-asap.yaml"), "yolov3": "yolov3u.yaml"}
#: ``Detector(backend=...)``: "auto" is onnxruntime when installed (the int8 twin where the weights have one and the
#: CPU runs it exactly, :func:`vision.quantize.int8_is_exact`), else torch.
BACKENDS = ("auto", "torch", "onnxruntime", "int8")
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
    if task_of_classes(names) is None:
        known = "; ".join(f"{t}: {list(dataset_categories(t))}" for t in TASK_CATEGORIES)
        raise WeightsError(f"detector weights {weights} predict classes {list(names)}, not one of our tasks' "
                           f"({known}); {TRAIN_HINT}")
    return model


class Detector:
    """A trained detector.

    Args:
        weights: a ``.pt`` checkpoint from ``asap train detector``; default: the shipped weights.
        imgsz: inference size (pixels, longest side; a multiple of 32); default: the
            ``inference_imgsz`` recorded with installed weights (:func:`vision.training.detector.install_weights`), else
            the size the weights were trained at.
        conf: score threshold of the raw detector (the false-positive filters come after).
        iou: NMS IoU threshold.
        max_det: at most this many detections per image.
        backend: who runs the network (:data:`BACKENDS`): "torch" (ultralytics' PyTorch model),
            "onnxruntime" (the weights' float32 ONNX twin, :mod:`vision.onnx_backend`: ~1.1x
            faster on CPU, the same detections), "int8" (the int8 twin made by ``asap quantize
            detector`` and kept beside the weights, :mod:`vision.quantize`: ~1.3-1.8x faster
            than float32 on a VNNI CPU, AP50 within 0.001) or "auto" (int8 when the weights have
            a twin made from them, for input shapes it takes, on a CPU with VNNI/AMX or not x86,
            else the float32 twin; onnxruntime
            needs its packages and a size that is a multiple of 32, else torch; torch too if
            the twin cannot be made, with a warning). Pre- and post-processing are
            ultralytics' either way.
        refiner: the second stages (:class:`vision.box_refiner.BoxRefiner`, applied after NMS,
            each to its class's boxes): "auto" the shipped pole refiner and tool refiner, each
            when it was trained on these weights' boxes (its record's ``detector_sha256``);
            None or "off": none; a path, or a list of paths: those refiners, whatever the
            detector. A refiner that verifies rescores its class (``conf`` then applies to the
            new score); one that replaces the scores has the network run down to its
            ``candidate_conf`` for its class.
    """

    def __init__(self, weights: str | Path | None = None, *, imgsz: int | None = None, conf: float = DEFAULT_CONF,
                 iou: float = 0.6, max_det: int = 100, backend: str = "auto",
                 refiner: str | Path | None = "auto") -> None:
        from vision import onnx_backend

        if backend not in BACKENDS:
            raise ValueError(f"detector backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if backend in ("onnxruntime", "int8") and not onnx_backend.available():
            raise ValueError(f"detector backend {backend} needs the onnx and onnxruntime packages "
                             "(pip install onnx onnxruntime; `make setup` installs them)")
        self.weights = Path(weights) if weights else DEFAULT_WEIGHTS
        self.model = load_yolo(self.weights)
        self.class_names = tuple(self.model.names[i] for i in sorted(self.model.names))
        self.task = task_of_classes(self.class_names)
        trained_at = (getattr(self.model, "ckpt", None) or {}).get("train_args", {}).get("imgsz", 640)
        self.imgsz = int(imgsz or (provenance(self.weights) or {}).get("inference_imgsz") or trained_at)
        self.conf, self.iou, self.max_det = conf, iou, max_det
        if backend in ("onnxruntime", "int8") and self.imgsz % onnx_backend.STRIDE:
            raise ValueError(f"detector backend {backend} needs an inference size that is a multiple of "
                             f"{onnx_backend.STRIDE}, got {self.imgsz}")
        if backend == "int8":
            from vision.quantize import twin_paths

            twin = twin_paths(self.weights)[0]
            if not twin.is_file():
                raise ValueError(f"detector backend int8 needs the int8 twin of {self.weights} beside it "
                                 f"({twin.name}): make it with asap quantize detector "
                                 f"--weights {self.weights} --data DIR")
        # auto: onnxruntime when installed and the size suits a static twin (its int8 twin where
        # one was made from these weights); torch otherwise
        self.backend = backend if backend != "auto" else (
            "onnxruntime" if onnx_backend.available() and self.imgsz % onnx_backend.STRIDE == 0 else "torch")
        self._auto = backend == "auto"
        int8 = {"int8": "require", "onnxruntime": "prefer" if self._auto else "off"}.get(self.backend, "off")
        self._onnx = (onnx_backend.OnnxRunner(self.weights, int8=int8) if self.backend in ("onnxruntime", "int8")
                      else None)
        self.refiners = _load_refiners(refiner, self.weights)

    @property
    def refiner_in_use(self) -> str | None:
        """The weights of the box refiners this detector applies (" + " between two), or None."""
        return " + ".join(str(r.weights) for r in self.refiners) or None

    def _raw_conf(self, conf: float) -> float:
        """The network's score floor for a final threshold ``conf``: lower where a refiner
        rescores a class from its candidates (:meth:`_refined` applies ``conf`` after it)."""
        return min([conf] + [r.candidate_conf for r in self.refiners if r.reads_scores])

    @property
    def backend_in_use(self) -> str:
        """Who ran the network so far: "torch", or "onnxruntime" with the graphs its sessions ran
        ("onnxruntime (int8)", "onnxruntime (float32)"; nothing added before the first image)."""
        if self._onnx is None:
            return "torch"
        kinds = sorted(set(self._onnx.models.values()))
        return "onnxruntime" + (f" ({', '.join(kinds)})" if kinds else "")

    def predict(self, image: np.ndarray, *, conf: float | None = None) -> Detections:
        """Detect objects in one RGB uint8 (H, W, 3) image (:class:`~vision.detections.Detections`,
        no masks; global class ids: 0 peg, 1 pole, 2 tool, 3 skin, 4 burn). ``conf``: this
        call's score threshold instead of the detector's own."""
        return self.predict_batch([image], conf=conf)[0]

    def predict_with_features(self, image: np.ndarray, *, conf: float | None = None):
        """(:meth:`predict`'s detections, the detector's feature maps of the image as
        :class:`vision.onnx_backend.Features`, or None when the torch backend ran it)."""
        import torch

        check_rgb(image)
        conf = self.conf if conf is None else conf
        if self._onnx is not None:
            try:
                *dets, feats = self._onnx(image, self.imgsz, conf=self._raw_conf(conf), iou=self.iou, max_det=self.max_det,
                                          threads=torch.get_num_threads(), features=True)
                return self._refined(image, Detections(*dets), conf), feats
            except WeightsError as exc:
                if not self._auto:
                    raise
                warnings.warn(f"{exc}; the detector falls back to torch", RuntimeWarning, stacklevel=2)
                self._onnx, self.backend = None, "torch"
        return self.predict(image, conf=conf), None

    def predict_batch(self, images: list[np.ndarray], *, conf: float | None = None) -> list[Detections]:
        """:meth:`predict` over several images at once; one record each."""
        import torch

        for i, im in enumerate(images):
            check_rgb(im, f"image {i}")
        conf = self.conf if conf is None else conf
        threads = torch.get_num_threads()
        if self._onnx is not None:
            try:
                return [self._refined(im, Detections(*self._onnx(im, self.imgsz, conf=self._raw_conf(conf), iou=self.iou,
                                                                 max_det=self.max_det, threads=threads)), conf)
                        for im in images]
            except WeightsError as exc:
                if not self._auto:
                    raise
                # auto: the twin cannot be made or run here; torch gives the same detections
                warnings.warn(f"{exc}; the detector falls back to torch", RuntimeWarning, stacklevel=2)
                self._onnx, self.backend = None, "torch"
        bgr = [np.ascontiguousarray(im[..., ::-1]) for im in images]
        try:
            with torch.inference_mode():
                results = self.model.predict(bgr, imgsz=self.imgsz, conf=self._raw_conf(conf), iou=self.iou,
                                             max_det=self.max_det, device="cpu", verbose=False)
        finally:
            # ultralytics' CPU device set-up leaves torch at cpu_count - 1 threads (one core spared
            # for its training data loaders): on 2 cores that halves inference speed, for this model
            # and for every torch model run after it in the process (the segmenter)
            torch.set_num_threads(threads)
        return [self._refined(im, Detections(r.boxes.xyxy.numpy(), r.boxes.conf.numpy(), r.boxes.cls.numpy()), conf)
                for im, r in zip(images, results)]

    def _refined(self, image: np.ndarray, dets: Detections, conf: float) -> Detections:
        """``dets`` (the network's, down to :meth:`_raw_conf`) through the refiners; the rows
        under ``conf`` are dropped, after the refiners for the classes they rescore (the
        threshold is on the final score), before them for the others."""
        if not self.refiners:
            return dets
        rescored = [r.cls for r in self.refiners if r.verifies]
        dets = dets.select((dets.scores >= conf) | np.isin(dets.classes, [r.cls for r in self.refiners if r.reads_scores]))
        for r in self.refiners:
            dets = r.refine(image, dets, nms_iou=self.iou)
        return dets.select((dets.scores >= conf) | ~np.isin(dets.classes, rescored)) if rescored else dets


def _load_refiners(refiner, weights: Path) -> tuple:
    """The :class:`~vision.box_refiner.BoxRefiner` s a :class:`Detector` of ``weights`` applies
    (its ``refiner`` argument: "auto", "off", None, a path or a list of paths), in order."""
    if isinstance(refiner, (list, tuple)) and len(refiner) == 1:     # the command line's one word
        refiner = refiner[0]
    if refiner is None or refiner == "off":
        return ()
    from vision.box_refiner import DEFAULT_REFINER, DEFAULT_TOOL_REFINER, BoxRefiner

    if refiner != "auto":
        paths = [refiner] if isinstance(refiner, (str, Path)) else list(refiner)
        out = tuple(BoxRefiner(p) for p in paths)
        classes = [r.cls for r in out]
        if len(set(classes)) < len(classes):
            raise ValueError(f"two refiners for one class: {', '.join(map(str, paths))}")
        return out
    shipped = [BoxRefiner(p) for p in (DEFAULT_REFINER, DEFAULT_TOOL_REFINER) if p.is_file()]
    if not shipped:
        return ()
    from vision.onnx_backend import sha256

    digest = sha256(Path(weights))
    return tuple(r for r in shipped if r.meta.get("detector_sha256") == digest)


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
