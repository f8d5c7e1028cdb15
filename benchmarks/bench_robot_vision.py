"""The robot's vision step (``VisionService.process``) per frame of the robot's world, two ways
in one process on the same frames, interleaved.

``segmenter``: the mask head on the segmenter's own backbone pass over the frame (before the
fifteenth session); ``detector``: on the detector's own feature maps (its float32 ONNX twin
returns them; ``VisionConfig.mask_features``); ``int8``: the same on the detector's int8 twin
(the default since the thirty-second session, where the weights have one: vision/quantize.py);
``int8_float32_masks``: the same with the segmenter's FPN and mask head in float32 (where the
default runs them in bfloat16, ``Segmenter.precision``: the forty-ninth session);
``int8_reuse``: the int8 way with static objects' views reused for up to ``--reuse`` frames
(``VisionConfig.reuse_static_frames``: the fifty-second session), with the share of tracked
objects reused per frame. The services are calibrated once in the
world (board plane, hand-eye), then see the same frames of a trial's opening (the board at
rest, tools parked, blood moving); each keeps its own tracker. Reports the median and p90
milliseconds per frame of each and their ratio, each stage's median (detect, filters, track,
masks, refine, pose: ``Observation.stages_s``, where the time goes), and the OpenMP wait policy in effect (torch's
threads sleep when idle unless ``OMP_WAIT_POLICY`` says otherwise: vision/torch_env.py; run
with ``OMP_WAIT_POLICY=ACTIVE`` to measure the spinning threads). Writes JSON (default
bench/robot_vision.json).

    python benchmarks/bench_robot_vision.py [--frames 20] [--warmup 8] [--seed 39600] [--turbulence 1.0]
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
    ap.add_argument("--warmup", type=int, default=8,
                    help="frames before the timed ones (0.2 s apart): the tracker confirms the objects, then "
                         "the pole layout is placed, as a trial does before it acts (default 8)")
    ap.add_argument("--seed", type=int, default=39600)
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--reuse", type=int, default=None,
                    help="frames a static object's view is reused in the int8_reuse way (default: VisionConfig's "
                         "reuse_static_frames, or 4 where that is 0)")
    ap.add_argument("--json", type=Path, default=Path("bench/robot_vision.json"))
    args = ap.parse_args(argv)
    if args.warmup < 1 or args.frames < 1:
        ap.error("--warmup and --frames must be >= 1 (the layout is placed from the warm-up's tracks)")
    if args.reuse is not None and args.reuse < 1:
        ap.error("--reuse must be >= 1 (the int8 way itself is the step without reuse)")
    from vision.torch_env import import_torch

    torch = import_torch()      # first: the OpenMP policy is read when torch loads
    from pipeline.robot.calibrate import calibrate_in_world
    from pipeline.robot.run import place_pole_layout
    from pipeline.robot.vision_service import VisionConfig, VisionService
    from synthetic.peg_world import PegWorld
    from vision.detector import Detector
    from vision.segmenter import Segmenter

    from vision.quantize import twin_paths

    world = PegWorld()
    float32, segmenter = Detector(backend="onnxruntime", refiner="off"), Segmenter.load_default()   # as the robot runs it (pipeline/robot/assemble.py)
    reuse = args.reuse or VisionConfig().reuse_static_frames or 4
    ways = {"segmenter": (float32, "segmenter", segmenter, 0), "detector": (float32, "detector", segmenter, 0)}
    if twin_paths(float32.weights)[0].is_file():
        ways["int8"] = (Detector(backend="int8", refiner="off"), "detector", segmenter, 0)
        if segmenter.precision != "float32":
            ways["int8_float32_masks"] = (ways["int8"][0], "detector", Segmenter(precision="float32"), 0)
        ways["int8_reuse"] = (ways["int8"][0], "detector", segmenter, reuse)
    services = {w: VisionService(detector=det, segmenter=seg, clock=lambda: world.time,
                                 config=VisionConfig(mask_features=feats, reuse_static_frames=n))
                for w, (det, feats, seg, n) in ways.items()}
    reused_share: list[float] = []
    spent: dict[str, list[float]] = {w: [] for w in ways}
    stages: dict[str, list[dict[str, float]]] = {w: [] for w in ways}
    n_poses: list[int] = []
    try:
        world.reset(args.seed, turbulence=args.turbulence)
        first = services["detector"]
        calibrate_in_world(world, first)
        for w in ways:
            if w != "detector":
                services[w].T_cam_board = first.T_cam_board.copy()
                services[w].set_extrinsics(first.T_base_cam)
        shared = bool(first._detect(world.render().rgb)[1] is not None)
        ways = tuple(ways)
        counted = "int8" if "int8" in ways else ways[-1]      # the default way's poses
        layouts = {}
        for k in range(args.warmup + args.frames):
            if k == args.warmup:          # a trial's steady state: the poles are the placed layout's, no pose
                layouts = {w: place_pole_layout(world, services[w]) for w in ways}
            world.step(0.2)
            frame = world.render()
            for w in (ways if k % 2 else ways[::-1]):      # interleaved: the machine's noise falls on both
                t0 = time.perf_counter()
                obs = services[w].process(dataclasses.replace(frame))
                services[w].commit(obs)
                if k >= args.warmup:
                    spent[w].append(time.perf_counter() - t0)
                    stages[w].append(obs.stages_s)
                    if w == counted:
                        n_poses.append(len(obs.poses))
                    if w == "int8_reuse":
                        reused_share.append(len(obs.reused) / max(1, int((obs.tracks[:, 7] >= 0).sum())))
    finally:
        world.close()
    rows = {w: {"median_ms": round(1000 * float(np.median(v)), 1), "p90_ms": round(1000 * float(np.percentile(v, 90)), 1)}
            for w, v in spent.items()}
    for w in ways:      # where the time goes: each stage's median (the medians need not sum to the step's)
        rows[w]["stage_median_ms"] = {st: round(1000 * float(np.median([d[st] for d in stages[w]])), 1)
                                      for st in stages[w][0]}
    ratio = rows["segmenter"]["median_ms"] / rows["detector"]["median_ms"]
    int8 = rows["detector"]["median_ms"] / rows["int8"]["median_ms"] if "int8" in rows else None
    half = (rows["int8_float32_masks"]["median_ms"] / rows["int8"]["median_ms"]) if "int8_float32_masks" in rows else None
    reused = rows["int8"]["median_ms"] / rows["int8_reuse"]["median_ms"] if "int8_reuse" in rows else None
    out = {"benchmark": "robot_vision", "frames": args.frames, "warmup": args.warmup, "seed": args.seed, "turbulence": args.turbulence,
           "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"), "torch_threads": torch.get_num_threads(),
           "features_shared": shared, "segmenter_precision": segmenter.precision,
           "pole_layout_placed": {w: bool(r.get("used")) for w, r in layouts.items()}, "poses_per_frame_median": float(np.median(n_poses)),
           "poses_counted_on": counted, "ms_per_frame": rows, "speedup_detector_vs_segmenter": round(ratio, 3),
           "speedup_int8_vs_float32": None if int8 is None else round(int8, 3),
           "speedup_masks_in_precision_vs_float32": None if half is None else round(half, 3),
           "reuse_static_frames": reuse if reused is not None else None,
           "reused_share_mean": round(float(np.mean(reused_share)), 3) if reused_share else None,
           "speedup_reuse_vs_int8": None if reused is None else round(reused, 3)}
    print(f"robot vision step per frame, {args.frames} frames after {args.warmup}, torch threads "
          f"{torch.get_num_threads()}, OMP_WAIT_POLICY={out['omp_wait_policy']}; pole layout placed: "
          f"{out['pole_layout_placed']}; poses per frame (median) {out['poses_per_frame_median']:g}")
    said = {"segmenter": "masks on the segmenter's features", "detector": "masks on the detector's features (float32)",
            "int8": f"masks on the detector's features (int8 twin), mask head in {segmenter.precision}",
            "int8_float32_masks": "the same, mask head in float32",
            "int8_reuse": f"int8, static objects' views reused up to {reuse} frames"}
    for w in ways:
        print(f"  {said[w]}: median {rows[w]['median_ms']:.0f} ms, p90 {rows[w]['p90_ms']:.0f} ms; stages (median ms): "
              + ", ".join(f"{st} {v:.1f}" for st, v in rows[w]["stage_median_ms"].items()))
    print(f"  speed-up, shared features: {ratio:.2f}x" + ("" if shared else " (features NOT shared: the torch backend, or other layers)"))
    if int8 is not None:
        print(f"  speed-up, int8 twin over float32: {int8:.2f}x")
    if half is not None:
        print(f"  speed-up of the whole step, mask head in {segmenter.precision} over float32: {half:.2f}x")
    if reused is not None:
        print(f"  speed-up of the whole step, static views reused ({out['reused_share_mean']:.0%} of tracked objects "
              f"a frame) over every object every frame: {reused:.2f}x")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
