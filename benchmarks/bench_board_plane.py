"""How far off the robot's board plane is at the rings, world by world, for each pole-mask growth.

For each seed: reset the robot's world, lift both tools out of the view (as the calibration
does), take one frame and fit the board plane from the ring and pole tops
(``VisionService.fit_board``) once per ``--dilate`` value (``VisionConfig.board_pole_dilate_px``:
how much the pole masks grow before a ring's top is read outside them). The error is the
estimated plane's height over the true board top, in the camera's true frame, averaged over
the six rings' positions (mm; + means the plane lies above the board, and grasps planned on it
close above the rings). The truth is read for scoring only. Writes JSON (default
bench/board_plane.json).

    python benchmarks/bench_board_plane.py [--seeds 9605-9636] [--dilate 0,2] [--turbulence 1.0]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from common.files import atomic_write_json


def _seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="9605-9636", help="world seeds: A-B (inclusive), one, or a comma list of those")
    ap.add_argument("--dilate", default="0,2", help="pole-mask growths (px) to compare, comma-separated")
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--json", type=Path, default=Path("bench/board_plane.json"))
    args = ap.parse_args(argv)
    growths = [int(x) for x in args.dilate.split(",")]
    from vision.torch_env import import_torch

    import_torch()
    from calibration.transforms import invert
    from pipeline.robot.calibrate import _wait
    from pipeline.robot.assemble import world_and_vision
    from pipeline.robot.vision_service import VisionError

    world, vision = world_and_vision()
    config = vision.config
    trials = []
    try:
        for seed in _seeds(args.seeds):
            world.reset(seed, turbulence=args.turbulence)
            vision.reset()
            for tool in (1, 0):
                world.command(tool, tip=world.tool_reading(tool)[0] + np.array([0.0, 0.0, 0.25]))
                _wait(world, tool)
            frame = world.render()
            board_top = min(p.T_world_peg[2, 3] for p in world.truth()) - world.config.board.peg_height / 2
            T_cam_world = invert(frame.T_world_cam)
            errors = {}
            for px in growths:
                vision.config = dataclasses.replace(config, board_pole_dilate_px=px)
                try:
                    vision.fit_board(frame)
                except VisionError:
                    errors[px] = None
                    continue
                T_board_cam = invert(vision.T_cam_board)
                heights = [-(T_board_cam @ T_cam_world @ np.r_[p.T_world_peg[:2, 3], board_top, 1.0])[2]
                           for p in world.truth()]
                errors[px] = round(1000.0 * float(np.mean(heights)), 3)
            trials.append({"seed": seed, "board_offset_error_mm": {str(k): v for k, v in errors.items()}})
            print(f"seed {seed}: board plane over the true board at the rings, by pole-mask growth (px): {errors} mm",
                  flush=True)
    finally:
        vision.config = config
        world.close()
    summary = []
    for px in growths:
        e = np.array([t["board_offset_error_mm"][str(px)] for t in trials if t["board_offset_error_mm"][str(px)] is not None])
        summary.append({"dilate_px": px, "worlds": len(e), "refused": len(trials) - len(e),
                        "mean_mm": round(float(e.mean()), 3), "abs_mean_mm": round(float(np.abs(e).mean()), 3),
                        "abs_p95_mm": round(float(np.percentile(np.abs(e), 95)), 3), "worst_mm": round(float(e[np.argmax(np.abs(e))]), 3)})
        print("dilate {dilate_px} px: mean {mean_mm:+.2f} mm, |error| mean {abs_mean_mm:.2f}, p95 {abs_p95_mm:.2f}, "
              "worst {worst_mm:+.2f} over {worlds} worlds ({refused} refused)".format(**summary[-1]))
    out = {"benchmark": "board_plane", "seeds": args.seeds, "turbulence": args.turbulence, "summary": summary,
           "trials": trials}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
