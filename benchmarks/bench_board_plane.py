"""How far off the robot's board plane is at the rings, world by world, for each pole-mask growth
and each number of pooled frames.

For each seed: reset the robot's world, lift both tools out of the view (as the calibration
does), take ``calibrate.BOARD_VIEWS``-spaced frames (``calibrate.board_frames``, the most
``--views`` asks for) and fit the board plane from the ring and pole tops
(``VisionService.fit_board``) once per ``--dilate`` value (``VisionConfig.board_pole_dilate_px``:
how much the pole masks grow before a ring's top is read outside them) and per ``--views``
value (the first K of those frames, their tops pooled). The error is the estimated plane's
height over the true board top, in the camera's true frame, averaged over the six rings'
positions (mm; + means the plane lies above the board, and grasps planned on it close above
the rings); also its tilt against the true board (deg) and its worst height error at the
twelve poles. The truth is read for scoring only. Writes JSON (default bench/board_plane.json).

    python benchmarks/bench_board_plane.py [--seeds 9605-9636] [--dilate 0,2] [--views 1,5] [--turbulence 1.0]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from _args import seeds  # noqa: E402 (benchmarks/, the script's own folder)
from common.files import atomic_write_json


def _key(px: int, views: int) -> str:
    return f"{px}px/{views}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="9605-9636", help="world seeds: A-B (inclusive), one, or a comma list of those")
    ap.add_argument("--dilate", default="0,2", help="pole-mask growths (px) to compare, comma-separated")
    ap.add_argument("--views", default=None, help="frames pooled per fit to compare, comma-separated "
                    "(default: the calibration's own, calibrate.BOARD_VIEWS)")
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--json", type=Path, default=Path("bench/board_plane.json"))
    args = ap.parse_args(argv)
    from pipeline.robot.calibrate import BOARD_VIEWS, _wait, board_frames

    growths = [int(x) for x in args.dilate.split(",")]
    views = [int(x) for x in args.views.split(",")] if args.views else [BOARD_VIEWS]
    variants = [(px, k) for px in growths for k in views]
    from vision.torch_env import import_torch

    import_torch()
    from calibration.transforms import invert
    from pipeline.robot.assemble import world_and_vision
    from synthetic import mjcf
    from pipeline.robot.vision_service import VisionError

    world, vision = world_and_vision()
    config = vision.config
    trials = []
    try:
        for seed in seeds(args.seeds):
            world.reset(seed, turbulence=args.turbulence)
            vision.reset()
            for tool in (1, 0):
                world.command(tool, tip=world.tool_reading(tool)[0] + np.array([0.0, 0.0, 0.25]))
                _wait(world, tool)
            frames = board_frames(world, frames=max(views))
            board_top = min(p.T_world_peg[2, 3] for p in world.truth()) - world.config.board.peg_height / 2
            T_cam_world = invert(frames[0].T_world_cam)
            errors, tilts, far = {}, {}, {}
            for px, k in variants:
                key = _key(px, k)
                vision.config = dataclasses.replace(config, board_pole_dilate_px=px)
                try:
                    vision.fit_board(frames[:k])
                except VisionError:
                    errors[key] = tilts[key] = far[key] = None
                    continue
                T_board_cam = invert(vision.T_cam_board)
                def height(xy):
                    return -(T_board_cam @ T_cam_world @ np.r_[xy, board_top, 1.0])[2]
                errors[key] = round(1000.0 * float(np.mean([height(p.T_world_peg[:2, 3]) for p in world.truth()])), 3)
                far[key] = round(1000.0 * float(max(abs(height(xy)) for xy in mjcf.pole_positions(world.config))), 3)
                up = (frames[0].T_world_cam[:3, :3] @ vision.T_cam_board[:3, 2])
                tilts[key] = round(float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0)))), 3)
            trials.append({"seed": seed, "board_offset_error_mm": errors, "tilt_deg": tilts, "worst_at_poles_mm": far})
            print(f"seed {seed}: board plane over the true board at the rings (mm) / tilt (deg) / worst at the poles "
                  f"(mm), by pole-mask growth (px) and frames: " + ", ".join(
                      f"{key}: {errors[key]} / {tilts[key]} / {far[key]}" for key in errors), flush=True)
    finally:
        vision.config = config
        world.close()
    summary = []
    for px, k in variants:
        key = _key(px, k)
        ok = [t for t in trials if t["board_offset_error_mm"][key] is not None]
        e = np.array([t["board_offset_error_mm"][key] for t in ok])
        tilt = np.array([t["tilt_deg"][key] for t in ok])
        far = np.array([t["worst_at_poles_mm"][key] for t in ok])
        summary.append({"dilate_px": px, "views": k, "worlds": len(e), "refused": len(trials) - len(e),
                        "mean_mm": round(float(e.mean()), 3), "abs_mean_mm": round(float(np.abs(e).mean()), 3),
                        "abs_p95_mm": round(float(np.percentile(np.abs(e), 95)), 3), "worst_mm": round(float(e[np.argmax(np.abs(e))]), 3),
                        "tilt_mean_deg": round(float(tilt.mean()), 3), "tilt_worst_deg": round(float(tilt.max()), 3),
                        "worst_at_poles_mean_mm": round(float(far.mean()), 3)})
        print("dilate {dilate_px} px, {views} frames: mean {mean_mm:+.2f} mm, |error| mean {abs_mean_mm:.2f}, p95 {abs_p95_mm:.2f}, "
              "worst {worst_mm:+.2f}; tilt mean {tilt_mean_deg:.2f} deg, worst {tilt_worst_deg:.2f}; worst height at the "
              "poles, mean over worlds {worst_at_poles_mean_mm:.2f} mm; over {worlds} worlds ({refused} refused)".format(**summary[-1]))
    out = {"benchmark": "board_plane", "seeds": args.seeds, "turbulence": args.turbulence, "summary": summary,
           "trials": trials}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
