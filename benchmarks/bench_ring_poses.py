"""How far off the robot's resting ring poses are at a trial's start, and whose share is whose.

Per seed this opens a loop trial as ``asap eval loop`` does (reset, ``calibrate_for_trial``,
3 s of the vision at the trial's latency), then measures each ring the robot reports at rest
against the truth, x-y in mm, in the frame the robot acts in (``asap.rings_in_robot_frame``'s
convention), and splits the error into the three things it goes through:

- ``calibration``: the hand-eye's own share (the true ring carried through the calibrated
  ``T_base_cam``, ``asap.through_calibration``);
- ``board``: the fitted board plane's share: the view's pose estimate of the ring redone on the
  same mask with the true board plane, against the service's plane (both carried into the
  robot's frame through the true camera pose, so the hand-eye plays no part);
- ``mask``: the segmenter's share: the estimate redone with the true board plane and the ring's
  true visible mask (the renderer's labels), against the segmenter's mask;
- ``fit``: what is left with the true plane and the true mask (the prism fit itself: the depth
  under the blood, the model).

``reported`` is the fused resting pose the feedback carries (``usable_poses``);
``service_plane`` one fresh view's own estimate through the service's plane (and the true camera
pose); ``true_plane`` the same with the true plane; ``true_plane_true_mask`` with the true mask
too. ``--variants V [V ...]``: the opening rerun with each ``VisionConfig`` variant
(``key=value[,key=value...]``, or ``default``), in one process on the same worlds; with two or
more, each variant's per-world mean reported error against the first's, paired by world (95 %
bootstrap interval). The truth is read for scoring only. Writes JSON (default
bench/ring_poses.json).

    python benchmarks/bench_ring_poses.py [--seeds 40170-40189] [--turbulence 1.0] [--vision-latency 0.6]
        [--variants ring_mask_refine=none default]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from _args import config_variant, seeds  # noqa: E402 (benchmarks/, the script's own folder)
from common.files import atomic_write_json  # noqa: E402

KEYS = ("calibration", "service_plane", "true_plane", "true_plane_true_mask")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="40170-40189", help="world seeds, A-B (inclusive) or one")
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--vision-latency", type=float, default=0.6, help="the robot's vision latency per frame (s)")
    ap.add_argument("--variants", nargs="+", default=["default"], help="VisionConfig variants to compare: "
                    "key=value[,key=value...] each, or default")
    ap.add_argument("--json", type=Path, default=Path("bench/ring_poses.json"))
    args = ap.parse_args(argv)
    from vision.torch_env import import_torch

    import_torch()
    from pipeline.robot.assemble import world_and_vision

    world, vision = world_and_vision()
    # every ring's pose made in the frame it records (no view reused: VisionConfig.reuse_static_frames)
    base = dataclasses.replace(vision.config, reuse_static_frames=0)
    trials = {v: [] for v in args.variants}
    try:
        for seed in seeds(args.seeds):
            for variant in args.variants:
                vision.config = config_variant(base, variant)
                trials[variant].append(_trial(world, vision, seed, args, variant))
    finally:
        world.close()
    out = {"benchmark": "ring_poses", "seeds": args.seeds, "turbulence": args.turbulence,
           "vision_latency_s": args.vision_latency, "variants": args.variants,
           "summary": {v: _summary(trials[v], v) for v in args.variants},
           "paired": _paired(trials, args.variants), "trials": trials}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, out)
    return 0


def _views(world, vision) -> list[dict]:
    """The pose estimator's inputs for every ring of one fresh view (``vision.process`` on a new
    frame, with the estimator's calls recorded; nothing is committed)."""
    calls = []
    estimate = vision.estimator.estimate

    def recording(mask, depth, camera, T_world_cam, **kw):
        pose = estimate(mask, depth, camera, T_world_cam, **kw)
        if kw.get("category") == "peg":
            calls.append({"mask": mask, "depth": depth, "camera": camera, "T_board_cam": T_world_cam, "kw": kw,
                          "pose": pose})
        return pose

    vision.estimator.estimate = recording
    try:
        vision.process(world.render())
    finally:
        vision.estimator.estimate = estimate
    return calls


def _trial(world, vision, seed: int, args, variant: str) -> dict:
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    from calibration.transforms import invert
    from pipeline.loop.asap import in_robot_frame, rings_in_robot_frame, rings_through_calibration
    from pipeline.robot.run import calibrate_for_trial
    from pipeline.robot.runtime import RobotRuntime

    world.reset(seed, turbulence=args.turbulence)
    vision.reset()
    calibrate_for_trial(world, vision)
    RobotRuntime(world, vision, latency_s=args.vision_latency).advance(3.0)
    truth = rings_in_robot_frame(world)
    calib = 1000.0 * (rings_through_calibration(world, vision.T_base_cam) - truth)
    reported = np.array([s.pose.position for s in vision.usable_poses("peg")]).reshape(-1, 3)
    T_world_cam = world._state.T_world_cam
    calls = _views(world, vision)
    labels = world.last_labels
    ids = [s.instance_id for s in world.scene.instances if s.category == "peg"]

    def robot(p_board, T_board_cam):
        """A board-frame estimate through the true camera pose into the robot's frame."""
        p_cam = invert(T_board_cam) @ np.append(p_board, 1.0)
        return in_robot_frame(world, [(T_world_cam @ p_cam)[:3]])[0]

    rows = []
    for c in calls:
        if not c["pose"].valid:
            continue
        est = robot(c["pose"].position, c["T_board_cam"])
        j = int(np.argmin(np.linalg.norm(truth[:, :2] - est[:2], axis=1)))
        if np.linalg.norm(truth[j, :2] - est[:2]) > 0.008:
            continue
        kw = dict(c["kw"])
        # the true board plane: the world frame (its z = 0 is the board's top face)
        redo = vision.estimator.estimate(c["mask"], c["depth"], c["camera"], T_world_cam, **kw)
        true_mask = labels == ids[j]
        redo_mask = vision.estimator.estimate(true_mask, c["depth"], c["camera"], T_world_cam,
                                              **{**kw, "occluders": kw["occluders"] & ~true_mask})
        row = {"ring": j, "height_source": c["pose"].height_source, "point_count": int(c["pose"].point_count),
               "mask_px": int(c["mask"].sum()), "true_mask_px": int(true_mask.sum()),
               "calibration": calib[j, :2], "service_plane": 1000.0 * (est - truth[j])[:2]}
        if redo.valid:
            row["true_plane"] = 1000.0 * (in_robot_frame(world, [redo.position])[0] - truth[j])[:2]
        if redo_mask.valid:
            row["true_plane_true_mask"] = 1000.0 * (in_robot_frame(world, [redo_mask.position])[0] - truth[j])[:2]
        rows.append(row)
    rep = []
    if len(reported):
        r, k = linear_sum_assignment(cdist(truth[:, :2], reported[:, :2]))
        rep = [(int(a), 1000.0 * (reported[b] - truth[a])[:2]) for a, b in zip(r, k)
               if np.linalg.norm(reported[b, :2] - truth[a, :2]) <= 0.008]
    out = {"seed": seed, "reported_mm": {str(j): np.round(e, 2).tolist() for j, e in rep},
           "views": [{k: (np.round(v, 2).tolist() if isinstance(v, np.ndarray) else v) for k, v in row.items()}
                     for row in rows]}

    def mean(key):
        es = [row[key] for row in rows if key in row]
        return np.round(np.mean(es, axis=0), 2).tolist() if es else None

    def norm(key):
        es = [np.linalg.norm(row[key]) for row in rows if key in row]
        return round(float(np.mean(es)), 2) if es else None

    out["mean_mm"] = {k: mean(k) for k in KEYS}
    out["reported_norm_mean_mm"] = round(float(np.mean([np.linalg.norm(e) for _, e in rep])), 2) if rep else None
    print(f"seed {seed} [{variant}]: reported |xy| mean {out['reported_norm_mean_mm']} mm over {len(rep)} rings; per view "
          f"(mean dx,dy mm) calibration {out['mean_mm']['calibration']}, service plane {out['mean_mm']['service_plane']} "
          f"(|.| {norm('service_plane')}), true plane {out['mean_mm']['true_plane']} (|.| {norm('true_plane')}), "
          f"+ true mask {out['mean_mm']['true_plane_true_mask']} (|.| {norm('true_plane_true_mask')}); "
          f"sources {[row['height_source'] for row in rows]}", flush=True)
    return out


def _summary(trials: list[dict], variant: str) -> dict:
    out = {}
    for key in KEYS:
        es = np.array([v[key] for t in trials for v in t["views"] if key in v]).reshape(-1, 2)
        if not len(es):
            continue
        n = np.linalg.norm(es, axis=1)
        per_world = np.array([np.mean([v[key] for v in t["views"] if key in v], axis=0) for t in trials
                              if any(key in v for v in t["views"])])
        out[key] = {"n": int(len(es)), "mean_norm_mm": round(float(n.mean()), 3),
                    "p95_norm_mm": round(float(np.percentile(n, 95)), 3),
                    "per_world_bias_norm_mean_mm": round(float(np.linalg.norm(per_world, axis=1).mean()), 3)}
        s = out[key]
        print(f"[{variant}] [{key}] {s['n']} ring views: |xy| mean {s['mean_norm_mm']} mm, p95 {s['p95_norm_mm']}; "
              f"the per-world mean's |.| averaged over worlds {s['per_world_bias_norm_mean_mm']}")
    rep = np.array([np.linalg.norm(e) for t in trials for e in t["reported_mm"].values()])
    if len(rep):
        out["reported"] = {"n": int(len(rep)), "mean_norm_mm": round(float(rep.mean()), 3),
                           "p95_norm_mm": round(float(np.percentile(rep, 95)), 3)}
        print(f"[{variant}] [reported] {len(rep)} rings: |xy| mean {out['reported']['mean_norm_mm']} mm, "
              f"p95 {out['reported']['p95_norm_mm']}")
    return out


def _paired(trials: dict, variants: list[str]) -> dict:
    """Per variant after the first: its per-world mean reported |xy| error minus the first's (mm),
    mean and 95 % bootstrap interval over the worlds (seeded), and how many worlds got better."""
    def per_world(t):
        es = [np.linalg.norm(e) for e in t["reported_mm"].values()]
        return float(np.mean(es)) if es else np.nan

    first = np.array([per_world(t) for t in trials[variants[0]]])
    out = {}
    rng = np.random.default_rng(0)
    for v in variants[1:]:
        d = np.array([per_world(t) for t in trials[v]]) - first
        d = d[np.isfinite(d)]
        if not len(d):
            continue
        boot = rng.choice(d, (10000, len(d))).mean(axis=1)
        out[v] = {"worlds": int(len(d)), "mean_mm": round(float(d.mean()), 3),
                  "ci95_mm": [round(float(x), 3) for x in np.percentile(boot, [2.5, 97.5])],
                  "better": int(np.sum(d < 0))}
        print(f"[{v}] vs [{variants[0]}], reported |xy| per world: {out[v]['mean_mm']:+.3f} mm "
              f"(95 % {out[v]['ci95_mm'][0]:+.3f} to {out[v]['ci95_mm'][1]:+.3f}), {out[v]['better']} of {len(d)} better")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
