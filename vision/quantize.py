"""The detector's int8 twin: its ONNX twin statically quantized for ONNX Runtime's integer kernels.

On this project's CPUs (x86-64 with AVX-512 VNNI) ONNX Runtime runs int8 convolutions ~1.3-1.8x
faster than float32 ones, and the shipped detector's AP50 on 300 fresh frames at turbulence 1
stays within 0.001 per class (README, "Default weights"). On an x86 CPU without VNNI (AVX2
alone) its uint8 x int8 kernels saturate and the detections drift: the detector's ``auto``
backend then runs the float32 twin (:func:`int8_is_exact`). The quantization is ONNX Runtime's
own (``quantize_static``, QDQ format, weights int8 per output channel, activations uint8 per
tensor), calibrated on frames of the detector's training recipe with the percentile method
(99.999 %: a glint's few saturated activations do not stretch the scale of every other pixel).
The Detect head's decoding is left in float32: its output concatenates box coordinates (up to
~600 px) with class scores (0-1), and one 8-bit scale for both loses the scores; only the head
branches' first two convolutions per scale are quantized.

The twin sits beside its weights (``detector.pt`` -> ``detector_int8.onnx`` and
``detector_int8.json``); the JSON names the SHA-256 of the weights it was made from and its
input shape, so a retrained ``.pt`` never runs a stale twin (:func:`find_twin`).

    asap quantize detector --data DIR [--weights W] [--frames 48] [--install]
"""

from __future__ import annotations

import json
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from common.files import atomic_write_json

METHODS = ("percentile", "minmax")
SUFFIX = "_int8"
# the Detect head's branch convolutions that are quantized (ultralytics' names: cv2 boxes, cv3
# classes; .0 and .1 are the conv + SiLU blocks, .2 the plain conv whose output is decoded)
_BRANCH_CONV = re.compile(r"/cv[23]\.\d+/cv[23]\.\d+\.[01]/")


def twin_paths(weights: Path) -> tuple[Path, Path]:
    """(model, provenance JSON) of the int8 twin of ``weights``, beside it."""
    weights = Path(weights)
    stem = weights.with_name(weights.stem + SUFFIX)
    return stem.with_suffix(".onnx"), stem.with_suffix(".json")


def find_twin(weights: Path, shape: tuple[int, int]) -> tuple[Path | None, str]:
    """(the int8 twin of ``weights`` for network input ``shape`` (h, w), or None; why not).

    None when there is none beside the weights, when it was made from other weights (its JSON's
    ``source_sha256``) or for another input shape."""
    from vision.onnx_backend import sha256

    model, meta_path = twin_paths(weights)
    if not model.is_file() or not meta_path.is_file():
        return None, f"no int8 twin beside {weights} (make one: asap quantize detector --weights {weights} --data DIR)"
    try:
        meta = json.loads(meta_path.read_text())
        source, twin_shape = str(meta["source_sha256"]), tuple(int(v) for v in meta["input_shape"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return None, f"{meta_path} is unreadable ({exc})"
    if source != sha256(Path(weights)):
        return None, (f"{model} was made from other weights than {weights} (its source_sha256 differs): make it "
                      "again with asap quantize detector")
    if twin_shape != tuple(shape):
        return None, f"{model} takes {twin_shape[0]}x{twin_shape[1]} inputs, this image needs {shape[0]}x{shape[1]}"
    return model, ""


#: CPU flags (Linux /proc/cpuinfo) of x86 integer dot-product instructions: with one of them ONNX
#: Runtime's uint8 x int8 kernels accumulate exactly; without (AVX2 alone) they use VPMADDUBSW,
#: whose int16 pair sums saturate (ONNX Runtime's quantization docs), and the twin's detections
#: drift from float32's (seen on an AVX2-only AMD EPYC, thirty-fourth session)
EXACT_INT8_FLAGS = ("avx512_vnni", "avx_vnni", "amx_int8")


def int8_is_exact(cpuinfo: str | None = None) -> tuple[bool, str]:
    """(whether this CPU runs the int8 twin without saturating, why not).

    True on an x86 CPU with one of ``EXACT_INT8_FLAGS``, and on other architectures (ARM's dot
    products accumulate in int32); False on x86 without them. ``cpuinfo``: the text of
    /proc/cpuinfo (read when None; on x86 without one: False, the instruction set unknown)."""
    import platform

    if platform.machine().lower() not in ("x86_64", "amd64", "i386", "i686"):
        return True, ""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False, "this CPU's instruction set is unknown (no /proc/cpuinfo)"
    flags = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.partition(":")[2].split())
    if flags & set(EXACT_INT8_FLAGS):
        return True, ""
    return False, ("this CPU has no VNNI/AMX int8 instructions: ONNX Runtime's int8 kernels saturate on it "
                   "(detections drift from float32's)")


def nodes_left_in_float(graph_nodes, head: int) -> list[str]:
    """Names of the Detect head's nodes (layer ``head``) to leave in float32: all but its
    branches' first two convolutions per scale (or the whole head if none is found by name)."""
    inside = [n.name for n in graph_nodes if n.name.startswith(f"/model.{head}/")]
    branch = [n for n in inside if _BRANCH_CONV.search(n)]
    return [n for n in inside if n not in branch] if branch else inside


def quantize_detector(weights: Path, images: list[Path], out: Path, *, imgsz: int | None = None,
                      method: str = "percentile", record: dict | None = None) -> dict:
    """Write the int8 twin of ``weights`` to ``out`` (.onnx) and its provenance beside it (.json),
    calibrated on ``images`` (RGB frames of one size); the provenance (``record`` merged in).

    Both are written under temporary names and renamed into place, the JSON last, so an
    interrupted run never leaves a twin that looks complete."""
    import cv2
    import onnx
    import onnxruntime
    from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from vision import onnx_backend
    from vision.detector import Detector

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if not images:
        raise ValueError("no calibration images")
    weights, out = Path(weights), Path(out)
    det = Detector(weights, imgsz=imgsz, backend="torch", refiner=None)

    def load(path: Path) -> np.ndarray:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"calibration image {path} is unreadable")
        boxed = onnx_backend.letterbox(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), det.imgsz)
        return np.ascontiguousarray(boxed.transpose(2, 0, 1))[None].astype(np.float32) / 255.0

    first = load(images[0])
    shape = tuple(int(v) for v in first.shape[2:])

    class Frames(CalibrationDataReader):
        def __init__(self) -> None:
            self._paths = iter(images)

        def get_next(self):
            path = next(self._paths, None)
            if path is None:
                return None
            x = load(path)
            if tuple(x.shape[2:]) != shape:
                raise ValueError(f"calibration image {path} letterboxes to {x.shape[2]}x{x.shape[3]}, the first to "
                                 f"{shape[0]}x{shape[1]}: calibrate on frames of one size")
            return {name: x}

    source = onnx_backend.export_twin(weights, shape)
    name = onnx.load(str(source), load_external_data=False).graph.input[0].name
    t0 = time.perf_counter()
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=f".{out.stem}.partial-") as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(source), str(pre), skip_symbolic_shape=True)
        left = nodes_left_in_float(onnx.load(str(pre)).graph.node, int(det.model.model.model[-1].i))   # the Detect head
        model = Path(tmp) / "int8.onnx"
        quantize_static(str(pre), str(model), Frames(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, nodes_to_exclude=left,
                        calibrate_method=CalibrationMethod.Percentile if method == "percentile" else CalibrationMethod.MinMax)
        meta = {"source_weights": weights.name, "source_sha256": onnx_backend.sha256(weights),
                "input_shape": list(shape), "imgsz": det.imgsz, "method": method,
                "calibration_images": len(images), "format": "QDQ, int8 weights per channel, uint8 activations",
                "float_nodes": len(left), "onnxruntime": onnxruntime.__version__,
                "seconds": round(time.perf_counter() - t0, 1), **(record or {})}
        # the model first: a twin counts only beside a JSON naming its weights, so one killed
        # between the two renames is never taken for the twin of other weights
        model.replace(out)
        atomic_write_json(out.with_suffix(".json"), meta)
    return meta
