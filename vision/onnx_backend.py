"""The detector's ONNX twins: exported once per weights file and input shape, run by ONNX Runtime.

ONNX Runtime runs the shipped detector's whole predict ~1.1x faster than torch on this 2-core
CPU (forward 1.05x; thirteenth session, ``benchmarks/bench_vision.py``) with the same detections
(AP50 equal on 300 fresh frames: ``asap eval detection --backend torch|onnxruntime``; README).
The export is ultralytics' own (``YOLO.export(format="onnx")``, a static input shape, no graph
simplifier) and the pre- and post-processing stay ultralytics' (letterbox, NMS), so only the
network's forward pass changes hands.

Twins live in ``$ASAP_CACHE/onnx`` (default ~/.cache/asap-vision/onnx), named by the SHA-256 of
the weights file, the input shape and the versions of the exporting stack (ultralytics, torch,
onnx), so a retrained or replaced ``.pt`` or an upgraded exporter never meets a stale twin. An
export writes into a private temporary folder and is renamed into place whole: a crashed export
never leaves a file that looks complete. Exports of one twin are serialised by a lock file
(parallel workers starting on a cold cache export it once, the others wait and load it), and
temporary folders left by a killed export are removed by the next export.

The twin also returns the feature maps the Detect head reads (:class:`Features`): the
segmenter's mask head was trained on these very layers (vision/detector_backbone.py), so the
robot's vision runs them once per frame for both models instead of twice.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import tempfile
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from common.files import cache_dir as project_cache

STRIDE = 32     # the detector's largest stride: letterboxed sides are multiples of it
EXPORTERS = ("ultralytics", "torch", "onnx")    # their versions name the twin too
STALE_EXPORT_S = 3600.0                         # a temporary export folder older than this was killed
GRAPH_FORMAT = "taps1"                          # the twin's graph: detections, then the Detect head's inputs
INT8_USES = ("off", "prefer", "require")        # OnnxRunner: whether it runs the int8 twin (vision/quantize.py)


@dataclass(frozen=True)
class Features:
    """The detector's feature maps of one image, as its Detect head read them.

    ``maps``: float32 arrays (1, C, h / stride, w / stride) in the head's input order (its
    ``f``, e.g. layers 23, 19, 15: strides 8, 16, 32); ``input_hw``: the letterboxed network
    input (h, w) px; the image went in scaled by ``ratio`` and shifted by ``pad`` (left, top)
    px, so an image point (x, y) is (x * ratio + left, y * ratio + top) on the input."""

    maps: tuple
    input_hw: tuple[int, int]
    ratio: float
    pad: tuple[int, int]

    def to_input(self, boxes: np.ndarray) -> np.ndarray:
        """float32 (N, 4) xyxy image boxes -> the same boxes on the network input."""
        left, top = self.pad
        return (np.asarray(boxes, np.float32) * self.ratio + np.array([left, top, left, top], np.float32)).astype(np.float32)


def available() -> bool:
    """True when ONNX Runtime and the ONNX exporter (the ``onnx`` package) are importable."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def cache_dir() -> Path:
    """Where the twins are kept (``$ASAP_CACHE/onnx``, common.files.cache_dir)."""
    return project_cache("onnx")


def letterbox(image: np.ndarray, imgsz: int) -> np.ndarray:
    """``image`` letterboxed as ultralytics' predictor does for a torch model: the longest side
    scaled to ``imgsz``, the other padded (grey, centred) up to a multiple of :data:`STRIDE`."""
    from vision.ultralytics_env import import_ultralytics

    import_ultralytics()
    from ultralytics.data.augment import LetterBox

    return LetterBox((imgsz, imgsz), auto=True, stride=STRIDE)(image=image)


def letterbox_shape(height: int, width: int, imgsz: int) -> tuple[int, int]:
    """(h, w) network input for an image of ``height`` x ``width`` pixels at inference size
    ``imgsz`` (640x480 at 608 -> (480, 608))."""
    return tuple(letterbox(np.zeros((height, width, 3), np.uint8), imgsz).shape[:2])


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _exporter_versions() -> str:
    versions = []
    for name in EXPORTERS:
        try:
            versions.append(f"{name}={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{name}=none")
    return ",".join(versions)


def twin_path(weights: Path, shape: tuple[int, int]) -> Path:
    """The cache file of the twin of ``weights`` for network input ``shape`` (h, w): named by
    the weights' SHA-256 and a digest of the exporting stack's versions."""
    stack = hashlib.sha256(f"{_exporter_versions()},{GRAPH_FORMAT}".encode()).hexdigest()[:8]
    return cache_dir() / f"{Path(weights).stem}-{sha256(Path(weights))[:16]}-{shape[0]}x{shape[1]}-{stack}.onnx"


@contextmanager
def _export_lock(target: Path):
    """Hold ``target``'s lock file (exclusive, blocking) while exporting it."""
    with open(target.with_suffix(".lock"), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _remove_stale_exports(folder: Path) -> None:
    """Temporary export folders a killed process left (older than ``STALE_EXPORT_S``)."""
    for d in folder.glob(".export-*"):
        try:
            if d.is_dir() and time.time() - d.stat().st_mtime > STALE_EXPORT_S:
                shutil.rmtree(d, ignore_errors=True)
        except OSError:
            pass


def export_twin(weights: Path, shape: tuple[int, int]) -> Path:
    """The ONNX twin of ``weights`` for input ``shape`` (h, w), exported if not cached yet."""
    target = twin_path(weights, shape)
    if target.is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with _export_lock(target):
        if target.is_file():            # another process exported it while this one waited
            return target
        _remove_stale_exports(target.parent)
        _export(weights, shape, target)
    return target


def _export(weights: Path, shape: tuple[int, int], target: Path) -> None:
    """Export ``weights`` for ``shape`` into ``target`` (through a private temporary folder)."""
    from common.files import first_line
    from vision.detector import WeightsError, load_yolo

    with tempfile.TemporaryDirectory(dir=target.parent, prefix=".export-") as tmp:
        # ultralytics writes the export beside the weights: export a private copy
        local = Path(tmp) / "model.pt"
        shutil.copyfile(weights, local)
        import torch

        threads = torch.get_num_threads()
        try:
            yolo = load_yolo(local)
            head = yolo.model.model[-1]
            with warnings.catch_warnings():     # torch.jit.trace's deprecation and constant-folding notes
                warnings.simplefilter("ignore")
                out = yolo.export(format="onnx", imgsz=list(shape), simplify=False, dynamic=False,
                                  half=False, batch=1, device="cpu", verbose=False)
            _add_tap_outputs(Path(out), head=int(head.i), taps=[int(i) for i in head.f])
        except WeightsError:
            raise
        except Exception as exc:  # noqa: BLE001 - the exporter raises many kinds
            raise WeightsError(f"cannot export {weights} to ONNX for input {shape[0]}x{shape[1]}: {first_line(exc)}; "
                               "the torch backend still works (backend='torch', --backend torch)") from exc
        finally:
            torch.set_num_threads(threads)      # ultralytics' CPU set-up leaves cpu_count - 1
        os.replace(out, target)


def _add_tap_outputs(path: Path, *, head: int, taps: list[int]) -> None:
    """Make the exported graph at ``path`` also output the tensors its Detect head (layer
    ``head``) reads from layers ``taps``, in that order (found by the exporter's node names,
    ``/model.<layer>/...``: the head's inputs produced by each tap layer's nodes)."""
    import onnx

    model = onnx.load(str(path))
    graph = model.graph
    producer = {o: n.name for n in graph.node for o in n.output}
    inside = f"/model.{head}/"
    read = [i for n in graph.node if n.name.startswith(inside) for i in n.input
            if i in producer and not producer[i].startswith(inside)]
    names = []
    for tap in taps:
        found = sorted({i for i in read if producer[i].startswith(f"/model.{tap}/")})
        if len(found) != 1:
            raise ValueError(f"the exported graph's Detect head (layer {head}) reads {len(found)} tensors of layer {tap}, "
                             "expected 1 (an exporter whose node names differ?)")
        names.append(found[0])
    for name in names:
        graph.output.append(onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, None))
    onnx.save(model, str(path))


class OnnxRunner:
    """The forward pass of one weights file on ONNX Runtime, with ultralytics' own letterbox,
    NMS and box scaling around it (``DetectionPredictor``'s steps, so the detections match the
    torch path's). ``int8``: "off" runs the float32 twin, "prefer" the int8 twin beside the
    weights where one matches the input shape and the CPU runs it exactly
    (:func:`vision.quantize.int8_is_exact`; float32 elsewhere), "require" only the int8 twin
    (with a warning on a CPU where it saturates).
    Sessions are made per input shape and thread count: ``threads`` follows
    torch's setting at each call, which the parallel workers pin (common.parallel), since ONNX
    Runtime would otherwise take every core in every worker."""

    def __init__(self, weights: Path, *, int8: str = "off") -> None:
        if int8 not in INT8_USES:
            raise ValueError(f"int8 must be one of {', '.join(INT8_USES)}, got {int8!r}")
        self.weights = Path(weights)
        self.int8 = int8
        self.models: dict[tuple[int, int], str] = {}    # per input shape: "int8" or "float32", as run
        self._sessions: dict[tuple[tuple[int, int], int], object] = {}

    def model_for(self, shape: tuple[int, int]) -> Path:
        """The graph this runner runs for input ``shape``: the int8 twin beside the weights
        (:mod:`vision.quantize`) when ``int8`` is "prefer" or "require" and one matches ("prefer":
        and the CPU runs it exactly, :func:`vision.quantize.int8_is_exact`), else the float32 twin
        ("require" raises :class:`~vision.detector.WeightsError` instead)."""
        if self.int8 != "off":
            from vision.quantize import find_twin, int8_is_exact

            twin, why = find_twin(self.weights, shape)
            exact, inexact_why = int8_is_exact() if twin is not None else (True, "")
            if not exact:
                if self.int8 == "prefer":           # auto: float32's detections rather than drifted ones
                    twin, why = None, inexact_why
                elif shape not in self.models:
                    warnings.warn(f"int8 backend: {inexact_why}", RuntimeWarning, stacklevel=2)
            if twin is not None:
                self.models[shape] = "int8"
                return twin
            if self.int8 == "require":
                from vision.detector import WeightsError

                raise WeightsError(f"int8 backend: {why}")
        self.models[shape] = "float32"
        return export_twin(self.weights, shape)

    def session(self, shape: tuple[int, int], threads: int):
        key = (shape, threads)
        if key not in self._sessions:
            import onnxruntime as ort
            from common.files import first_line
            from vision.detector import WeightsError

            path = self.model_for(shape)
            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            options.inter_op_num_threads = 1
            # no busy-waiting between frames: the segmenter's torch threads run next on the same cores
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
            try:
                self._sessions[key] = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own pybind kinds
                if self.models[shape] == "int8" and self.int8 == "prefer":     # auto: the float32 twin instead
                    warnings.warn(f"ONNX Runtime cannot load the int8 twin {path} ({first_line(exc)}); the detector "
                                  "runs its float32 twin", RuntimeWarning, stacklevel=2)
                    self.int8 = "off"
                    return self.session(shape, threads)
                raise WeightsError(f"ONNX Runtime cannot load {path}: {first_line(exc)}; delete it to export it "
                                   "again, or use the torch backend") from exc
        return self._sessions[key]

    def __call__(self, rgb: np.ndarray, imgsz: int, *, conf: float, iou: float, max_det: int,
                 threads: int, features: bool = False) -> tuple:
        """Detections of one RGB uint8 (H, W, 3) image: float32 boxes (N, 4) xyxy in its pixels,
        scores (N,), classes (N,); with ``features``, also its :class:`Features`."""
        import torch
        from ultralytics.utils import nms, ops

        # the letterbox pads with grey (114, 114, 114): RGB in, RGB out, as the network wants
        boxed = letterbox(rgb, imgsz)
        shape = boxed.shape[:2]
        x = np.ascontiguousarray(boxed.transpose(2, 0, 1))[None].astype(np.float32) / 255.0
        session = self.session(shape, threads)
        outputs = session.run(None, {session.get_inputs()[0].name: x})
        pred = nms.non_max_suppression(torch.from_numpy(outputs[0]), conf, iou, None, False, max_det=max_det, nc=0,
                                       end2end=False)[0]
        pred[:, :4] = ops.scale_boxes(shape, pred[:, :4], rgb.shape)
        pred = pred.numpy()
        if not features:
            return pred[:, :4], pred[:, 4], pred[:, 5]
        return pred[:, :4], pred[:, 4], pred[:, 5], _features(outputs[1:], rgb.shape[:2], shape, imgsz)


def _features(maps: list, image_hw: tuple[int, int], input_hw: tuple[int, int], imgsz: int) -> Features:
    """:class:`Features` of an image of ``image_hw`` letterboxed to ``input_hw`` at ``imgsz``
    (the geometry of ultralytics' LetterBox: scale, then centre with the padding's rounding)."""
    (H, W), (h, w) = image_hw, input_hw
    ratio = min(imgsz / H, imgsz / W)
    left = int(round((w - int(round(W * ratio))) / 2 - 0.1))
    top = int(round((h - int(round(H * ratio))) / 2 - 0.1))
    return Features(maps=tuple(maps), input_hw=(int(h), int(w)), ratio=float(ratio), pad=(left, top))
