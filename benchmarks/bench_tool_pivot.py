"""How far off the robot's hand-eye calibration sees the tool's jaw pivot, in the tool's frame.

For each seed: reset the robot's world, run the in-world calibration (``calibrate_in_world``:
board plane, tool 0 at the stations, ``VisionService.tool_sightings``) and compare the most
confident sighting's pivot at every station with the world's true pivot (camera frame, then the tool's axes: x, y across
the shaft, z up it), in mm. A constant error there goes into T_base_cam whole and shifts
everything the robot sees (``vision/pose_config.ToolConfig.tip_offset`` was set from this
benchmark on dev seeds 9520-9527). Also reports the calibration's own residual and where the
calibrated base frame puts the true rings (the error the robot and the operator's replica then
carry, along the board's normal and across it, and the 3-D error's p95 over every ring).
``--spans A,B``: the same seeds calibrated with each hand-eye station span in turn (m to each
side of tool 0's start, ``calibrate.station_grid``), in one process; ``--tip-beyond-mask 0,1``
likewise with the sightings' tip read from the mask alone (0) and followed along the shaft in
the depth (1, ``VisionConfig.tip_beyond_mask``). Writes JSON (default bench/tool_pivot.json).

    python benchmarks/bench_tool_pivot.py [--seeds 9530-9537] [--turbulence 1.0] [--spans 0.05,0.07]
        [--tip-beyond-mask 0,1]
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np

from _args import seeds  # noqa: E402 (benchmarks/, the script's own folder)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="9530-9537", help="world seeds, A-B (inclusive) or one")
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--spans", default=None, help="hand-eye station spans (m) to compare, comma-separated "
                    "(default: the calibration's own)")
    ap.add_argument("--json", type=Path, default=Path("bench/tool_pivot.json"))
    ap.add_argument("--tip-beyond-mask", default=None, help="sightings' tip from the mask alone (0) or followed "
                    "along the shaft (1), comma-separated (default: the vision config's)")
    args = ap.parse_args(argv)
    spans = [float(x) for x in args.spans.split(",")] if args.spans else [None]
    tips = [bool(int(x)) for x in args.tip_beyond_mask.split(",")] if args.tip_beyond_mask else [None]
    from vision.torch_env import import_torch

    import_torch()
    from pipeline.robot.assemble import world_and_vision

    world, vision = world_and_vision()
    stations: list[np.ndarray] = []
    sightings = vision.tool_sightings

    def observed(frame, **kw):
        seen = sightings(frame, **kw)
        # the true pivot of tool 0 (the calibrated one), camera frame and tool axes; the sweep
        # sees down to calibrate.LOW_TOOL_CONF, the pivot error is the confident sightings'
        if seen and seen[0].score >= vision.detector.conf:
            pw, R = world._tool_pose_world(world._tools[0])
            T = np.linalg.inv(world._state.T_world_cam)
            stations.append((T[:3, :3] @ R).T @ (seen[0].pivot - (T[:3, :3] @ pw + T[:3, 3])) * 1000.0)
        return seen

    vision.tool_sightings = observed
    runs = []
    try:
        for span, tip in itertools.product(spans, tips):
            if tip is not None:
                vision.config = dataclasses.replace(vision.config, tip_beyond_mask=tip)
                print(f"tip_beyond_mask {tip}:")
            trials = _trials(world, vision, stations, span, args)
            runs.append({**_summary(trials, stations, span), "tip_beyond_mask": vision.config.tip_beyond_mask})
    finally:
        world.close()
    out = {"benchmark": "tool_pivot", "seeds": args.seeds, "turbulence": args.turbulence,
           **(runs[0] if len(runs) == 1 else {"runs": runs})}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


def _trials(world, vision, stations: list, span: float | None, args) -> list[dict]:
    """Calibrate in each seed's world (``span``: the hand-eye grid's, None: the default); per seed
    the pivot error and where T_base_cam puts the rings."""
    from pipeline.loop.asap import rings_in_robot_frame, rings_through_calibration
    from pipeline.robot.calibrate import STATION_SPAN_M, calibrate_in_world

    trials = []
    stations.clear()
    for seed in seeds(args.seeds):
        world.reset(seed, turbulence=args.turbulence)
        vision.reset()
        first = len(stations)
        calib = calibrate_in_world(world, vision, span=STATION_SPAN_M if span is None else span).to_dict()
        e = np.array(stations[first:]).reshape(-1, 3)
        up = (vision.T_base_cam @ vision.T_cam_board)[:3, 2]
        d = (rings_through_calibration(world, vision.T_base_cam) - rings_in_robot_frame(world)) * 1000.0
        along = d @ up
        trials.append({"seed": seed, "stations": len(e), "calibration_rms_mm": round(calib["residual_rms_mm"], 3),
                       "pivot_error_median_mm": np.round(np.median(e, axis=0), 3).tolist() if len(e) else None,
                       "rings_via_hand_eye_mm": {"normal_median": round(float(np.median(along)), 3),
                                                 "across_median": round(float(np.median(np.linalg.norm(
                                                     d - np.outer(along, up), axis=1))), 3),
                                                 "each_3d": np.round(np.linalg.norm(d, axis=1), 3).tolist()}})
        t = trials[-1]
        print(f"seed {seed}: {len(e)} stations, RMS {t['calibration_rms_mm']:.2f} mm; pivot error (x, y, up the "
              f"shaft) median {t['pivot_error_median_mm']} mm; rings through T_base_cam: "
              f"{t['rings_via_hand_eye_mm']['normal_median']:+.2f} mm along the board's normal, "
              f"{t['rings_via_hand_eye_mm']['across_median']:.2f} mm across, worst {max(t['rings_via_hand_eye_mm']['each_3d']):.2f} mm")
    return trials


def _summary(trials: list[dict], stations: list, span: float | None) -> dict:
    every = np.array(stations).reshape(-1, 3)
    rings = np.array([v for t in trials for v in t["rings_via_hand_eye_mm"]["each_3d"]])
    out = {"span_m": span, "stations": len(every),
           "pivot_error_median_mm": np.round(np.median(every, axis=0), 3).tolist(),
           "rings_normal_median_mm": round(float(np.median([t["rings_via_hand_eye_mm"]["normal_median"] for t in trials])), 3),
           "rings_across_median_mm": round(float(np.median([t["rings_via_hand_eye_mm"]["across_median"] for t in trials])), 3),
           "rings_3d_mean_mm": round(float(rings.mean()), 3), "rings_3d_p95_mm": round(float(np.percentile(rings, 95)), 3),
           "trials": trials}
    print(f"span {span if span is not None else 'default'}: all {len(every)} stations: pivot error median (x, y, up "
          f"the shaft) {out['pivot_error_median_mm']} mm; rings through T_base_cam, median over trials: "
          f"{out['rings_normal_median_mm']:+.2f} mm along the normal, {out['rings_across_median_mm']:.2f} mm across; "
          f"3-D over {len(rings)} rings: mean {out['rings_3d_mean_mm']:.2f} mm, p95 {out['rings_3d_p95_mm']:.2f} mm")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
