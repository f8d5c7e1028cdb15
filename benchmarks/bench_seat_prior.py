"""How far off the robot's centre of each ring at rest on its start pole is, with and without the seat prior.

Per seed this opens a loop trial as ``asap eval loop`` does (``asap.prepare_robot``: reset,
calibration, 3 s of the vision, the pole layout), lets the vision watch the untouched board for
``--wait`` more seconds (the rings wait on their source poles until the surgeon reaches them),
then asks for each ring what a grasp is planned on (``VisionService.nearest(..., resting=True)``
near the true centre) with ``VisionConfig.seat_prior`` on and off, on the same views, and
measures it against the truth in the frame the robot acts in (``asap.rings_in_robot_frame``),
x-y in mm. A ring the vision has no resting pose of within 10 mm counts as unseen (in neither
summary). The truth is read for scoring only. Writes JSON (default bench/seat_prior.json).

    python benchmarks/bench_seat_prior.py [--seeds 9760-9775] [--wait 20] [--turbulence 1.0]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from _args import seeds  # noqa: E402 (benchmarks/, the script's own folder)
from common.files import atomic_write_json  # noqa: E402

UNSEEN_M = 0.010
WAYS = ("seat_prior", "views_only")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="9760-9775", help="world seeds, A-B (inclusive) or one")
    ap.add_argument("--wait", type=float, default=20.0, help="seconds of the untouched board watched after the layout")
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--vision-latency", type=float, default=0.6, help="the robot's vision latency per frame (s)")
    ap.add_argument("--json", type=Path, default=Path("bench/seat_prior.json"))
    args = ap.parse_args(argv)
    from vision.torch_env import import_torch

    import_torch()
    from pipeline.loop.trial import LoopConfig
    from pipeline.robot.assemble import world_and_vision

    cfg = LoopConfig(mode="asap", delay_s=0.0, vision_latency_s=args.vision_latency, turbulence=args.turbulence)
    world, vision = world_and_vision()
    rows = []
    try:
        for seed in seeds(args.seeds):
            rows += _world(world, vision, cfg, seed, args.wait)
    finally:
        world.close()
    out = {"benchmark": "seat_prior", "seeds": args.seeds, "wait_s": args.wait, "turbulence": args.turbulence,
           "vision_latency_s": args.vision_latency, "summary": _summary(rows), "rings": rows}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, out)
    return 0


def _world(world, vision, cfg, seed: int, wait_s: float) -> list[dict]:
    from pipeline.loop.asap import prepare_robot, rings_in_robot_frame
    from pipeline.robot.calibrate import CalibrationError
    from pipeline.robot.vision_service import VisionError

    try:
        end = prepare_robot(world, vision, cfg, seed=seed)
    except (CalibrationError, VisionError) as exc:
        print(f"seed {seed}: no calibration ({exc})", flush=True)
        return []
    end.rt.advance(wait_s)
    truth = rings_in_robot_frame(world)
    base, rows = vision.config, []
    for i, t in enumerate(truth):
        row = {"seed": seed, "ring": i, "shape": world.shapes[i]}
        for way in WAYS:
            vision.config = dataclasses.replace(base, seat_prior=way == "seat_prior")
            s = vision.nearest("peg", t, resting=True)
            err = None if s is None else 1000.0 * (s.position[:2] - t[:2])
            row[way] = None if err is None or np.linalg.norm(err) > 1000 * UNSEEN_M else np.round(err, 3).tolist()
        vision.config = base
        rows.append(row)
    mine = [r for r in rows if r["seat_prior"] is not None]
    worst = {w: max((float(np.linalg.norm(r[w])) for r in mine if r[w] is not None), default=float("nan")) for w in WAYS}
    print(f"seed {seed}: {len(mine)} of {len(truth)} rings seen at rest; worst centre error "
          + ", ".join(f"{w} {worst[w]:.2f} mm" for w in WAYS), flush=True)
    return rows


def _summary(rows: list[dict]) -> dict:
    both = [r for r in rows if all(r[w] is not None for w in WAYS)]
    out = {"rings": len(rows), "seen_both": len(both)}
    for w in WAYS:
        e = np.array([np.linalg.norm(r[w]) for r in both])
        out[w] = {"median_mm": round(float(np.median(e)), 3), "p95_mm": round(float(np.percentile(e, 95)), 3),
                  "worst_mm": round(float(e.max()), 3), "over_1mm": int((e > 1.0).sum()),
                  "over_1_5mm": int((e > 1.5).sum())} if len(e) else None
    if both:
        d = np.array([np.linalg.norm(r["seat_prior"]) - np.linalg.norm(r["views_only"]) for r in both])
        out["paired"] = {"better": int((d < -1e-6).sum()), "worse": int((d > 1e-6).sum()),
                         "mean_change_mm": round(float(d.mean()), 3)}
    for w in WAYS:
        if out[w]:
            s = out[w]
            print(f"[{w}] {len(both)} rings: centre error median {s['median_mm']} mm, p95 {s['p95_mm']}, "
                  f"worst {s['worst_mm']}; over 1 mm {s['over_1mm']}, over 1.5 mm {s['over_1_5mm']}")
    if both:
        print(f"paired: seat prior better for {out['paired']['better']}, worse for {out['paired']['worse']}, "
              f"mean change {out['paired']['mean_change_mm']:+.3f} mm")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
