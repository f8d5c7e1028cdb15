"""Detector and segmenter latency per 640x480 frame on this CPU.

Uses the shipped weights when present (else the same architectures, randomly initialised:
latency does not depend on the weight values). Prints a table, writes JSON (bench/vision.json).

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
            det = Detector(imgsz=imgsz)
        else:
            det = Detector.__new__(Detector)
            det.model, det.imgsz, det.conf, det.iou, det.max_det = YOLO(MODEL_YAMLS["yolov3-tiny"]), imgsz, 0.25, 0.6, 100
        rows.append({"model": "detector yolov3-tiny-asap",
                     "input": f"640x480 @ imgsz {imgsz}{' (default)' if imgsz == default else ''}",
                     "weights": "shipped" if trained else "random init", **_time(lambda: det.predict(frame), args.repeats)})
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
    print(f"vision latency, CPU threads {torch.get_num_threads()}, {platform.machine()}")
    print(f"{'model':<30} {'input':<22} {'weights':<12} {'median ms':>10} {'p90 ms':>8} {'fps':>7}")
    for r in rows:
        print(f"{r['model']:<30} {r['input']:<22} {r['weights']:<12} {r['median_ms']:>10.1f} {r['p90_ms']:>8.1f} {r['fps']:>7.1f}")
    print("goal: detector >= 20 frames/s")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"benchmark": "vision", "rows": rows, "cpus": os.cpu_count()}, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
