"""The robot's vision step (``VisionService.process``) per frame of the robot's world, two ways
in one process on the same frames, interleaved.

``segmenter``: the mask head on the segmenter's own backbone pass over the frame (before the
fifteenth session); ``detector``: on the detector's own feature maps (its ONNX twin returns
them; the default, ``VisionConfig.mask_features``). Both services are calibrated once in the
world (board plane, hand-eye), then see the same frames of a trial's opening (the board at
rest, tools parked, blood moving); each keeps its own tracker. Reports the median and p90
milliseconds per frame of each and their ratio, and the OpenMP wait policy in effect (torch's
threads sleep when idle unless ``OMP_WAIT_POLICY`` says otherwise: vision/torch_env.py; run
with ``OMP_WAIT_POLICY=ACTIVE`` to measure the spinning threads). Writes JSON (default
bench/robot_vision.json).

    python benchmarks/bench_robot_vision.py [--frames 20] [--seed 39600] [--turbulence 1.0]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seed", type=int, default=39600)
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--json", type=Path, default=Path("bench/robot_vision.json"))
    args = ap.parse_args(argv)
    from vision.torch_env import import_torch

    torch = import_torch()      # first: the OpenMP policy is read when torch loads
    from pipeline.robot.calibrate import calibrate_in_world
    from pipeline.robot.vision_service import VisionConfig, VisionService
    from synthetic.peg_world import PegWorld
    from vision.detector import Detector
    from vision.segmenter import Segmenter

    world = PegWorld()
    detector, segmenter = Detector(), Segmenter.load_default()
    ways = ("segmenter", "detector")
    services = {w: VisionService(detector=detector, segmenter=segmenter, clock=lambda: world.time,
                                 config=VisionConfig(mask_features=w)) for w in ways}
    spent: dict[str, list[float]] = {w: [] for w in ways}
    try:
        world.reset(args.seed, turbulence=args.turbulence)
        first = services["detector"]
        calibrate_in_world(world, first)
        for w in ways[:1]:
            services[w].T_cam_board = first.T_cam_board.copy()
            services[w].set_extrinsics(first.T_base_cam)
        shared = bool(first._detect(world.render().rgb)[1] is not None)
        for k in range(args.frames + 1):
            world.step(0.2)
            frame = world.render()
            for w in (ways if k % 2 else ways[::-1]):      # interleaved: the machine's noise falls on both
                t0 = time.perf_counter()
                services[w].commit(services[w].process(dataclasses.replace(frame)))
                if k:                                        # frame 0 warms both up
                    spent[w].append(time.perf_counter() - t0)
    finally:
        world.close()
    rows = {w: {"median_ms": round(1000 * float(np.median(v)), 1), "p90_ms": round(1000 * float(np.percentile(v, 90)), 1)}
            for w, v in spent.items()}
    ratio = rows["segmenter"]["median_ms"] / rows["detector"]["median_ms"]
    out = {"benchmark": "robot_vision", "frames": args.frames, "seed": args.seed, "turbulence": args.turbulence,
           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), "torch_threads": torch.get_num_threads(),
           "features_shared": shared, "ms_per_frame": rows, "speedup_detector_vs_segmenter": round(ratio, 3)}
    print(f"robot vision step per frame, {args.frames} frames, torch threads {torch.get_num_threads()}, "
          f"OMP_WAIT_POLICY={out['omp_wait_policy']}")
    for w in ways:
        print(f"  masks on the {w}'s features: median {rows[w]['median_ms']:.0f} ms, p90 {rows[w]['p90_ms']:.0f} ms")
    print(f"  speed-up: {ratio:.2f}x" + ("" if shared else " (features NOT shared: the torch backend, or other layers)"))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
