"""Where a release's miss comes from, world by world: the fits' own errors and the hand-eye's.

The executor releases a ring at the pole layout's axis less the ring's offset in the jaws, which
was measured at the grasp, so a release misses by (the pole's error at the release height) -
(the ring's error where it was grasped): an error both share cancels; the hand-eye
calibration's cancels only where pole and ring lie near each other. Per seed this resets the
robot's world, calibrates it (``calibrate_for_trial``), lets the vision confirm every object (3 s
of world time at a fixed latency), places the pole layout, and measures against the truth:

- the hand-eye's rotation error (deg) and what it alone does to a release: the true points seen
  perfectly, mapped through T_base_cam, pole tops at the release height against rings at rest
  10 cm or more away (``calibration_differential_mm``, the mean length of that difference);
- the pole layout's error at the pole tops (world x-y, mm), split into the calibration's part
  and the layout's own (the fits' error in the camera's true frame);
- every pole and ring fit at rest during the 3 s, in the camera's true frame (no calibration):
  its error along the camera's horizontal view direction (+ away from the camera) and across it.

``--along-shaft-weight A,B``: each seed's hand-eye calibrated with each
``calibrate_in_world(..., along_shaft_weight=)`` in turn (how much a sighting's error up the
tool's shaft counts in the registration; 1: a plain rigid fit), its rotation error and release
share reported per value in one process; the rest of the budget is measured after the last.
The truth is read for scoring only. Writes JSON (default bench/release_budget.json).

    python benchmarks/bench_release_budget.py [--seeds 9581-9588] [--turbulence 1.0] [--along-shaft-weight 1,0.1]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from _args import seeds  # noqa: E402 (benchmarks/, the script's own folder)
from common.files import atomic_write_json

RELEASE_HEIGHT_M = 0.036        # the held ring's centre over a pole's top at the release (m above the board)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="9581-9588", help="world seeds, A-B (inclusive) or one")
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--along-shaft-weight", default=None, help="hand-eye weights of the error up the shaft to "
                    "compare, comma-separated (default: the calibration's own)")
    ap.add_argument("--json", type=Path, default=Path("bench/release_budget.json"))
    args = ap.parse_args(argv)
    from pipeline.robot.calibrate import ALONG_SHAFT_WEIGHT

    weights = [float(x) for x in args.along_shaft_weight.split(",")] if args.along_shaft_weight else [ALONG_SHAFT_WEIGHT]
    from vision.torch_env import import_torch

    import_torch()
    import vision.pose as vp
    from pipeline.robot.assemble import world_and_vision

    world, vision = world_and_vision()
    fits: dict[str, list] = {"pole": [], "peg": []}
    estimate_prism = vp.PoseEstimator._estimate_prism

    def recorded(self, mask, depth, raw, camera, T, occluders, *, names, meta):
        pose = estimate_prism(self, mask, depth, raw, camera, T, occluders, names=names, meta=meta)
        if recording and pose.valid:
            _record_fit(world, pose, T, fits)
        return pose

    recording = False
    vp.PoseEstimator._estimate_prism = recorded
    trials = []
    try:
        for seed in seeds(args.seeds):
            first = {k: len(v) for k, v in fits.items()}
            variants = []
            for weight in weights:
                trial = _trial(world, vision, seed, args.turbulence, weight)
                trial.update(_layout_errors(world, vision))
                variants.append({k: trial[k] for k in ("along_shaft_weight", "used", "hand_eye_rotation_error_deg",
                                                       "calibration_differential_mm")})
                print(f"seed {seed}, weight {weight}: {variants[-1]}", flush=True)
            trial["variants"] = variants
            recording = True
            _settle(world, vision)
            recording = False
            trial.update(_layout_errors(world, vision))
            for cat, name in (("pole", "pole_fits"), ("peg", "ring_fits")):
                a = np.array(fits[cat][first[cat]:]).reshape(-1, 2)
                trial[name] = {"views": len(a), "along_across_mean_mm": np.round(a.mean(axis=0), 2).tolist() if len(a) else None}
            trials.append(trial)
            print(f"seed {seed}: hand-eye {trial['hand_eye_rotation_error_deg']:.2f} deg, alone it moves a release "
                  f"{trial['calibration_differential_mm']:.2f} mm; pole layout error {trial['pole_layout_error_mm']} mm "
                  f"= calibration {trial['pole_layout_calibration_mm']} + own {trial['pole_layout_own_mm']}; "
                  f"fits along/across the view: poles {trial['pole_fits']['along_across_mean_mm']}, "
                  f"rings {trial['ring_fits']['along_across_mean_mm']} mm", flush=True)
    finally:
        vp.PoseEstimator._estimate_prism = estimate_prism
        world.close()
    out = {"benchmark": "release_budget", "seeds": args.seeds, "turbulence": args.turbulence, **_summary(trials),
           "trials": trials}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, out)
    return 0


def _trial(world, vision, seed: int, turbulence: float, along_shaft_weight: float) -> dict:
    import cv2

    from calibration.transforms import invert
    from pipeline.robot.calibrate import calibrate_in_world

    world.reset(seed, turbulence=turbulence)
    vision.reset()
    calib = calibrate_in_world(world, vision, along_shaft_weight=along_shaft_weight).to_dict()
    T_true = invert(world.T_world_base) @ world._state.T_world_cam
    dR = vision.T_base_cam[:3, :3] @ T_true[:3, :3].T
    return {"seed": seed, "along_shaft_weight": along_shaft_weight, "used": calib["used"],
            "calibration_rms_mm": round(calib["residual_rms_mm"], 3),
            "hand_eye_rotation_error_deg": round(math.degrees(float(np.linalg.norm(cv2.Rodrigues(dR)[0]))), 3)}


def _settle(world, vision) -> None:
    from pipeline.robot.run import place_pole_layout
    from pipeline.robot.runtime import RobotRuntime

    RobotRuntime(world, vision, latency_s=0.16).advance(3.0)
    place_pole_layout(world, vision)


def _board_z(world) -> float:
    """The board's top (world z, m): the rings at rest lie on it."""
    from pipeline.geometry import PEG_HEIGHT

    return min(p.T_world_peg[2, 3] for p in world.truth()) - PEG_HEIGHT / 2


def _seen_through_calibration(world, vision, p_world: np.ndarray) -> np.ndarray:
    """World x-y error (mm) of the true point ``p_world`` seen perfectly by the camera and mapped
    through the calibrated T_base_cam (the arm's bias, which the calibration absorbs, counted in)."""
    from calibration.transforms import invert

    p_cam = (invert(world._state.T_world_cam) @ np.r_[p_world, 1.0])[:3]
    p_base = (vision.T_base_cam @ np.r_[p_cam, 1.0])[:3]
    return 1000.0 * (world.base_to_world(p_base) + world.bias_world - p_world)[:2]


def _layout_errors(world, vision) -> dict:
    from pipeline.geometry import POLE_HEIGHT
    from synthetic import mjcf

    truth = mjcf.pole_positions(world.config)
    z0 = _board_z(world)
    rings = [p.T_world_peg[:3, 3] for p in world.truth()]
    tops = [np.array([*xy, z0 + RELEASE_HEIGHT_M]) for xy in truth]
    diffs = [np.linalg.norm(_seen_through_calibration(world, vision, p) - _seen_through_calibration(world, vision, r))
             for p in tops for r in rings if np.linalg.norm(p[:2] - r[:2]) >= 0.1]
    out = {"calibration_differential_mm": round(float(np.mean(diffs)), 3)}
    if vision.pole_layout is None:
        return {**out, "pole_layout_error_mm": None, "pole_layout_calibration_mm": None, "pole_layout_own_mm": None}
    T = vision.T_base_board
    E, C = [], []
    for p in vision.pole_layout:
        b = T[:3, :3].T @ (p - T[:3, 3])
        b[2] = POLE_HEIGHT                      # the pole's top
        w = world.base_to_world(T[:3, :3] @ b + T[:3, 3]) + world.bias_world
        j = int(np.argmin(np.linalg.norm(truth - w[:2], axis=1)))
        E.append(1000.0 * (w[:2] - truth[j]))
        C.append(_seen_through_calibration(world, vision, np.array([*truth[j], z0 + b[2]])))
    E, C = np.mean(E, axis=0), np.mean(C, axis=0)
    return {**out, "pole_layout_error_mm": np.round(E, 2).tolist(), "pole_layout_calibration_mm": np.round(C, 2).tolist(),
            "pole_layout_own_mm": np.round(E - C, 2).tolist()}


def _record_fit(world, pose, T_board_cam: np.ndarray, fits: dict) -> None:
    """The fit ``pose`` (board frame, the vision's) in the camera's true frame against the truth:
    appends (along the view, across it) in mm to ``fits[category]`` for a pole's top or a ring
    at rest within 5 mm of a true one (others are other objects: a shaft seen as a pole)."""
    from synthetic import mjcf

    from pipeline.geometry import POLE_HEIGHT

    Twc = world._state.T_world_cam
    # a pole's top (board frame: its centre is at half its height), a ring's centre
    top = np.array([0.0, 0.0, POLE_HEIGHT / 2 if pose.category == "pole" else 0.0])
    p_cam = T_board_cam[:3, :3].T @ (pose.position + top - T_board_cam[:3, 3])
    p_world = (Twc @ np.r_[p_cam, 1.0])[:3]
    if pose.category == "pole":
        truth = mjcf.pole_positions(world.config)
        ref = truth[int(np.argmin(np.linalg.norm(truth - p_world[:2], axis=1)))]
    else:
        at_rest = [p for p in world.truth() if p.speed < 0.01 and not p.held_by]
        if not at_rest:
            return
        ref = min(at_rest, key=lambda p: float(np.linalg.norm(p.T_world_peg[:2, 3] - p_world[:2]))).T_world_peg[:2, 3]
    e = 1000.0 * (p_world[:2] - ref)
    if np.linalg.norm(e) > 5.0:
        return
    view = p_world[:2] - Twc[:2, 3]
    view /= max(float(np.linalg.norm(view)), 1e-9)
    fits[pose.category].append((float(e @ view), float(e @ np.array([-view[1], view[0]]))))


def _summary(trials: list[dict]) -> dict:
    def mean(key):
        vals = [t[key] for t in trials if t.get(key) is not None]
        return np.round(np.mean(vals, axis=0), 3).tolist() if vals else None

    out = {"hand_eye_rotation_error_deg_mean": mean("hand_eye_rotation_error_deg"),
           "calibration_differential_mm_mean": mean("calibration_differential_mm"),
           "pole_layout_error_mm_mean": mean("pole_layout_error_mm"),
           "pole_layout_calibration_mm_mean": mean("pole_layout_calibration_mm"),
           "pole_layout_own_mm_mean": mean("pole_layout_own_mm"),
           "pole_fits_along_across_mm_mean": np.round(np.mean([t["pole_fits"]["along_across_mean_mm"] for t in trials
                                                               if t["pole_fits"]["views"]], axis=0), 3).tolist(),
           "ring_fits_along_across_mm_mean": np.round(np.mean([t["ring_fits"]["along_across_mean_mm"] for t in trials
                                                               if t["ring_fits"]["views"]], axis=0), 3).tolist()}
    by_weight: dict[float, list[dict]] = {}
    for t in trials:
        for v in t["variants"]:
            by_weight.setdefault(v["along_shaft_weight"], []).append(v)
    out["along_shaft_weight_variants"] = [
        {"along_shaft_weight": w, "used_mean": round(float(np.mean([v["used"] for v in vs])), 2),
         "hand_eye_rotation_error_deg_mean": round(float(np.mean([v["hand_eye_rotation_error_deg"] for v in vs])), 3),
         "hand_eye_rotation_error_deg_max": round(float(np.max([v["hand_eye_rotation_error_deg"] for v in vs])), 3),
         "calibration_differential_mm_mean": round(float(np.mean([v["calibration_differential_mm"] for v in vs])), 3),
         "calibration_differential_mm_max": round(float(np.max([v["calibration_differential_mm"] for v in vs])), 3)}
        for w, vs in by_weight.items()]
    print("over the seeds: " + ", ".join(f"{k} {v}" for k, v in out.items()))
    return out


if __name__ == "__main__":
    raise SystemExit(main())
