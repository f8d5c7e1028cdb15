"""How far off the robot's pole layout is at the start of a trial, pole by pole, and why.

Per seed this opens a loop trial as ``asap eval loop`` does (``asap.prepare_robot``'s steps: reset,
``calibrate_for_trial``, 3 s of the vision at the trial's latency, ``place_pole_layout``) and
measures against the truth, in the frame the robot acts in (``asap.rings_in_robot_frame``'s
convention: the base frame shifted by the arm's bias), x-y in mm:

- ``layout``: the placed layout's error at each pole (what the feedback reports, and what the
  operator's replica is registered to and seats its rings around);
- ``seen``: each pole's own fit before the layout (the pole tracks the layout is fitted to),
  split into the poles with a ring seated on them (``occupied``) and the free ones;
- ``calibration``: the hand-eye's own share at each pole (the true pole carried through the
  calibrated ``T_base_cam``);
- the layout's rotation about the board's normal against the truth (deg).

``--variants V [V ...]``: the layout refitted on the same views with each variant of the
``VisionConfig``, in one process; a variant is ``key=value[,key=value...]`` (e.g.
``layout_occupied_weight=0.03``; ``default`` for the config as it is). The truth is read for
scoring only. Writes JSON (default bench/pole_layout.json).

    python benchmarks/bench_pole_layout.py [--seeds 39960-39979] [--turbulence 1.0] [--variants default layout_occupied_from=ring]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from _args import config_variant, seeds  # noqa: E402 (benchmarks/, the script's own folder)
from common.files import atomic_write_json  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="39960-39979", help="world seeds, A-B (inclusive) or one")
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--vision-latency", type=float, default=0.6, help="the robot's vision latency per frame (s)")
    ap.add_argument("--variants", nargs="+", default=["default"], help="VisionConfig variants to compare: "
                    "key=value[,key=value...] each, or default")
    ap.add_argument("--json", type=Path, default=Path("bench/pole_layout.json"))
    args = ap.parse_args(argv)
    from vision.torch_env import import_torch

    import_torch()
    from pipeline.robot.assemble import world_and_vision

    world, vision = world_and_vision()
    variants = args.variants
    trials = []
    try:
        for seed in seeds(args.seeds):
            trials.append(_trial(world, vision, seed, args, variants))
    finally:
        world.close()
    out = {"benchmark": "pole_layout", "seeds": args.seeds, "turbulence": args.turbulence,
           "vision_latency_s": args.vision_latency, "summary": _summary(trials, variants), "trials": trials}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, out)
    return 0


def _trial(world, vision, seed: int, args, variants: list[str]) -> dict:
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    from pipeline.loop.asap import pole_centres_world, poles_in_robot_frame, rings_in_robot_frame, through_calibration
    from pipeline.robot.run import calibrate_for_trial, place_pole_layout
    from pipeline.robot.runtime import RobotRuntime

    world.reset(seed, turbulence=args.turbulence)
    vision.reset()
    calibrate_for_trial(world, vision)
    RobotRuntime(world, vision, latency_s=args.vision_latency).advance(3.0)
    truth = poles_in_robot_frame(world)
    rings = rings_in_robot_frame(world)
    occupied = cdist(truth[:, :2], rings[:, :2]).min(axis=1) <= 0.003
    seen = np.array([s.pose.position for s in vision.usable_poses("pole")]).reshape(-1, 3)
    seen_err = []
    for p in seen:
        d = np.linalg.norm(truth[:, :2] - p[:2], axis=1)
        j = int(np.argmin(d))
        if d[j] <= 0.006:
            seen_err.append((j, 1000.0 * (p[:2] - truth[j, :2])))
    calib = 1000.0 * (through_calibration(world, vision.T_base_cam, pole_centres_world(world)) - truth)[:, :2]
    out = {"seed": seed, "occupied": occupied.astype(int).tolist(),
           "seen_mm": {str(j): np.round(e, 2).tolist() for j, e in seen_err},
           "calibration_mm": np.round(calib, 2).tolist(), "variants": []}
    base = vision.config
    for variant in variants:
        vision.config = config_variant(base, variant)
        vision.pole_layout = None
        report = place_pole_layout(world, vision)
        if vision.pole_layout is None:
            out["variants"].append({"variant": variant, "used": False, "report": report})
            continue
        # the layout's own numbering may be the truth's turned 180 deg (the pattern is symmetric)
        _, order = linear_sum_assignment(cdist(truth[:, :2], vision.pole_layout[:, :2]))
        placed = vision.pole_layout[order]
        err = 1000.0 * (placed - truth)[:, :2]
        a, b = truth[:, :2] - truth[:, :2].mean(axis=0), placed[:, :2] - placed[:, :2].mean(axis=0)
        rot = math.degrees(math.atan2(float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])), float(np.sum(a * b))))
        norm = np.linalg.norm(err, axis=1)
        out["variants"].append({"variant": variant, "used": True, "layout_mm": np.round(err, 2).tolist(),
                                "max_mm": round(float(norm.max()), 3), "mean_mm": round(float(norm.mean()), 3),
                                "occupied_mean_mm": round(float(norm[occupied].mean()), 3) if occupied.any() else None,
                                "free_mean_mm": round(float(norm[~occupied].mean()), 3),
                                "rotation_deg": round(rot, 3)})
        v = out["variants"][-1]
        print(f"seed {seed} [{variant}]: layout error mean {v['mean_mm']:.2f} mm, max {v['max_mm']:.2f} "
              f"(occupied poles {v['occupied_mean_mm']}, free {v['free_mean_mm']:.2f}), rotation {v['rotation_deg']:+.2f} deg; "
              f"calibration's share mean {np.linalg.norm(calib, axis=1).mean():.2f} mm", flush=True)
    vision.config = base
    occ = [e for j, e in seen_err if occupied[j]]
    free = [e for j, e in seen_err if not occupied[j]]
    out["seen_occupied_mean_mm"] = np.round(np.mean(occ, axis=0), 2).tolist() if occ else None
    out["seen_free_mean_mm"] = np.round(np.mean(free, axis=0), 2).tolist() if free else None
    print(f"  seen poles (x-y mm): occupied mean {out['seen_occupied_mean_mm']}, free mean {out['seen_free_mean_mm']} "
          f"({len(occ)} + {len(free)} of 12)", flush=True)
    return out


def _summary(trials: list[dict], variants: list[str]) -> dict:
    out = {}
    for variant in variants:
        vs = [v for t in trials for v in t["variants"] if v["variant"] == variant and v["used"]]
        every = np.array([np.linalg.norm(e) for v in vs for e in v["layout_mm"]])
        out[variant] = {"used": len(vs), "of": len(trials),
                        "pole_error_mean_mm": round(float(every.mean()), 3) if len(every) else None,
                        "pole_error_p95_mm": round(float(np.percentile(every, 95)), 3) if len(every) else None,
                        "worst_mm": round(float(every.max()), 3) if len(every) else None,
                        "rotation_abs_mean_deg": round(float(np.mean([abs(v["rotation_deg"]) for v in vs])), 3) if vs else None}
        s = out[variant]
        print(f"[{variant}] {s['used']} of {s['of']} layouts placed; pole error mean {s['pole_error_mean_mm']} mm, "
              f"p95 {s['pole_error_p95_mm']}, worst {s['worst_mm']}; |rotation| mean {s['rotation_abs_mean_deg']} deg")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
