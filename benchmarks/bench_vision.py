"""Detector and segmenter latency per 640x480 frame on this CPU, and the detector's backends.

Uses the shipped weights when present (else the same architectures, randomly initialised:
latency does not depend on the weight values). The detector's backends (torch, ONNX Runtime's
float32 twin, its int8 twin when the weights have one (``asap quantize detector``), and
OpenVINO when installed: ``pip install openvino``; it is measured, not shipped) run the same
frames in one process, interleaved, best of ``--repeats``: the network's forward pass alone and
the whole ``predict`` (letterbox, forward, NMS), with the largest box difference between them.
Prints a table, writes JSON (bench/vision.json).

    python benchmarks/bench_vision.py [--repeats 20] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def _time(fn, repeats: int) -> dict:
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    ms = np.array(ts) * 1e3
    return {"median_ms": round(float(np.median(ms)), 2), "p90_ms": round(float(np.percentile(ms, 90)), 2),
            "fps": round(1000.0 / float(np.median(ms)), 2)}


def _backends(frame: np.ndarray, repeats: int) -> list[dict]:
    """Forward pass and whole predict of the shipped detector per backend, interleaved in
    rounds so that the machine's noise falls on all of them alike; best of ``repeats``."""
    import torch
    from vision import onnx_backend
    from vision.detector import Detector

    torch_det = Detector(backend="torch")
    shape = onnx_backend.letterbox_shape(*frame.shape[:2], torch_det.imgsz)
    torch_det.predict(frame)
    net = torch_det.model.predictor.model                    # ultralytics' fused AutoBackend
    x = torch.rand(1, 3, *shape)
    runs = {"torch": (lambda: net(x), lambda: torch_det.predict(frame))}
    if onnx_backend.available():
        ort_det = Detector(backend="onnxruntime")
        ort_det.predict(frame)
        session = ort_det._onnx.session(shape, torch.get_num_threads())
        xn = x.numpy()
        runs["onnxruntime"] = (lambda: session.run(None, {session.get_inputs()[0].name: xn}),
                               lambda: ort_det.predict(frame))
        from vision.quantize import find_twin

        if find_twin(torch_det.weights, shape)[0] is not None:       # the int8 twin (asap quantize detector)
            int8_det = Detector(backend="int8")
            int8_det.predict(frame)
            int8_session = int8_det._onnx.session(shape, torch.get_num_threads())
            runs["int8"] = (lambda: int8_session.run(None, {int8_session.get_inputs()[0].name: xn}),
                            lambda: int8_det.predict(frame))
    os.environ["OPENVINO_TELEMETRY_OPTOUT"] = "1"      # no network at run time
    try:
        import openvino as ov

        folder = onnx_backend.twin_path(torch_det.weights, shape).with_suffix(".openvino")
        if not (folder / "model.xml").is_file():
            folder.mkdir(parents=True, exist_ok=True)
            ov.save_model(ov.convert_model(str(onnx_backend.export_twin(torch_det.weights, shape))), str(folder / "model.xml"))
        core = ov.Core()
        # CPU pinning off: two pinned processes (a sweep's workers) would share one core
        compiled = core.compile_model(core.read_model(str(folder / "model.xml")), "CPU",
                                      {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": torch.get_num_threads(),
                                       "ENABLE_CPU_PINNING": False})
        xn = x.numpy()
        runs["openvino"] = (lambda: compiled(xn), None)
    except ImportError:
        pass
    best = {k: [np.inf, np.inf] for k in runs}
    with torch.inference_mode():
        for _ in range(repeats):
            for k, (forward, predict) in runs.items():
                for j, fn in enumerate((forward, predict)):
                    if fn is None:
                        continue
                    t = time.perf_counter()
                    fn()
                    best[k][j] = min(best[k][j], (time.perf_counter() - t) * 1e3)
    ref = torch_det.predict(frame).boxes
    out = []
    for k in runs:
        diff = np.nan
        if k == "onnxruntime":      # int8 rounds otherwise: its detections are compared by AP (README), not here
            got = ort_det.predict(frame).boxes
            diff = float(np.abs(got - ref).max()) if got.shape == ref.shape and len(ref) else np.nan
        elif k == "torch":
            diff = 0.0
        out.append({"backend": k, "forward_ms": round(best[k][0], 2),
                    "predict_ms": round(best[k][1], 2) if np.isfinite(best[k][1]) else None,
                    "speedup_vs_torch": round(best["torch"][0] / best[k][0], 3), "max_box_diff_px": diff,
                    "input": f"{shape[0]}x{shape[1]}", "threads": torch.get_num_threads()})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", type=Path, default=Path("bench/vision.json"))
    args = ap.parse_args(argv)
    from vision.detector import DEFAULT_WEIGHTS, MODEL_YAMLS, Detector
    from vision.torch_env import import_torch
    from vision.ultralytics_env import import_ultralytics

    torch = import_torch()
    import_ultralytics()
    from ultralytics import YOLO

    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    rows = []
    trained = DEFAULT_WEIGHTS.is_file()
    default = Detector().imgsz if trained else 640
    for imgsz in sorted({480, default, 640}):
        if trained:
            det = Detector(imgsz=imgsz, refiner="off")      # the network alone; the refiners' rows follow
        else:
            det = Detector.__new__(Detector)
            det.model, det.imgsz, det.conf, det.iou, det.max_det = YOLO(MODEL_YAMLS["yolov3-tiny"]), imgsz, 0.25, 0.6, 100
            det.backend, det._onnx, det.refiners = "torch", None, ()
        timing = _time(lambda: det.predict(frame), args.repeats)
        rows.append({"model": f"detector ({det.backend_in_use})",
                     "input": f"640x480 @ imgsz {imgsz}{' (default)' if imgsz == default else ''}",
                     "weights": "shipped" if trained else "random init", **timing})
    from vision.box_refiner import DEFAULT_REFINER, DEFAULT_TOOL_REFINER, BoxRefiner

    if DEFAULT_REFINER.is_file():
        # a board's worth of pole boxes (12, ~10 x 20 px), each refined from its own crop
        refiner = BoxRefiner()
        poles = np.array([[60 + 45 * (k % 6), 150 + 120 * (k // 6), 70 + 45 * (k % 6), 170 + 120 * (k // 6)]
                          for k in range(12)], np.float64)
        rows.append({"model": "pole box refiner (12 boxes)", "input": "640x480", "weights": "shipped",
                     **_time(lambda: refiner.predict(frame, poles), args.repeats)})
    if DEFAULT_TOOL_REFINER.is_file():
        # its most candidates a frame (16 tool boxes, ~27 px), each judged from its own crop
        tool = BoxRefiner(DEFAULT_TOOL_REFINER)
        n = tool.max_candidates or 16
        tips = np.array([[40 * k, 200, 40 * k + 27, 227] for k in range(n)], np.float64)
        rows.append({"model": f"tool box refiner ({n} boxes)", "input": "640x480", "weights": "shipped",
                     **_time(lambda: tool.predict(frame, tips, np.full(n, 0.1)), args.repeats)})
    from vision.segmenter import DEFAULT_WEIGHTS as SEG_WEIGHTS, Segmenter, build_maskrcnn

    if SEG_WEIGHTS.is_file():
        seg = Segmenter()
        backbone = seg.meta["backbone"]
        run = lambda: seg.predict(frame)  # noqa: E731
    else:
        backbone = "detector" if trained else "mobilenet_v3"
        model = build_maskrcnn(backbone=backbone, detector_weights=DEFAULT_WEIGHTS if trained else None).eval()
        x = torch.from_numpy(frame).permute(2, 0, 1).float() / 255

        def run():
            with torch.inference_mode():
                model([x])
    rows.append({"model": f"Mask R-CNN ({backbone} backbone)", "input": "640x480",
                 "weights": "shipped" if SEG_WEIGHTS.is_file() else "random heads",
                 **_time(run, max(3, args.repeats // 4))})
    backends = _backends(frame, args.repeats) if trained else []
    print(f"vision latency, CPU threads {torch.get_num_threads()}, {platform.machine()}")
    print(f"{'model':<30} {'input':<22} {'weights':<12} {'median ms':>10} {'p90 ms':>8} {'fps':>7}")
    for r in rows:
        print(f"{r['model']:<30} {r['input']:<22} {r['weights']:<12} {r['median_ms']:>10.1f} {r['p90_ms']:>8.1f} {r['fps']:>7.1f}")
    print("goal: detector >= 20 frames/s")
    if backends:
        print(f"\ndetector backends, 640x480 at imgsz {default}, same frame, interleaved (best of {args.repeats})")
        print(f"{'backend':<14} {'forward ms':>11} {'predict ms':>11} {'vs torch':>9} {'max box diff px':>16}")
        for b in backends:
            predict = f"{b['predict_ms']:.1f}" if b["predict_ms"] is not None else "-"
            diff = "-" if not np.isfinite(b["max_box_diff_px"]) else f"{b['max_box_diff_px']:.3f}"
            print(f"{b['backend']:<14} {b['forward_ms']:>11.1f} {predict:>11} "
                  f"{b['speedup_vs_torch']:>8.2f}x {diff:>16}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"benchmark": "vision", "rows": rows, "backends": backends,
                                     "cpus": os.cpu_count()}, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
