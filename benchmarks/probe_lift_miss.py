"""Fault injection at the lift: the first grasp of every other transfer closed too high, to
exercise S3's hold check (is the ring in the jaws?) and its recovery (a deeper re-grasp).

In the 1st, 3rd, 5th transfer of a trial, the first grasp's planned pivot (S2's) is raised
``--raise-mm`` (``Executor._grip`` wrapped in this process only), so that the jaws close over
the ring's top and leave it on its seat, as a board plane read 2.4 mm high did on world 39519.
The world's truth says whether each lift held; the executor never sees it. Prints one line per
transfer. Writes JSON: per transfer; the counts of forced misses, of those recovered, and of
lifts called held with the ring left behind (truth); and, for every hold-check call whose answer
the truth contradicts (``looks``; with ``--all-looks`` every call), the peg tracks covering the
held point's image in its last look: height over that point, distance from the seat in x-y,
height source, the pose's age, whether it is the planned track, its box's IoU with the
grasp-time box. ``--board-pole-dilate-px 0`` turns the board fit's pole margin off (world 39519).

    python benchmarks/probe_lift_miss.py [--seed 39580] [--trials 2] [--transfers 6]
        [--raise-mm 3] [--latency 0.16] [--board-pole-dilate-px N] [--json bench/probe_lift_miss.json]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from common.boxes import iou_matrix
from common.files import atomic_write_json


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=39580, help="world seed of the first trial")
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--transfers", type=int, default=6, help="transfers per trial (1-6)")
    ap.add_argument("--raise-mm", type=float, default=3.0, help="the first grasp's pivot raised this far (mm)")
    ap.add_argument("--latency", type=float, default=0.16, help="fixed vision latency (world s): deterministic")
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--board-pole-dilate-px", type=int, default=None,
                    help="VisionConfig.board_pole_dilate_px (0 reproduces world 39519's high board plane)")
    ap.add_argument("--all-looks", action="store_true", help="record every hold check's look, not only the wrong ones")
    ap.add_argument("--json", type=Path, default=Path("bench/probe_lift_miss.json"))
    args = ap.parse_args(argv)
    if not 1 <= args.transfers <= 6 or args.trials < 1:
        ap.error("--transfers must be 1-6 and --trials >= 1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pipeline.robot import executor as ex_module
    from pipeline.robot.run import _held_ring, run_trial
    from pipeline.robot.assemble import world_and_vision
    from pipeline.robot.vision_service import VisionConfig

    plain = {name: getattr(ex_module.Executor, name)
             for name in ("_grip", "_align_grasp", "_grasp_once", "_held_peg_seen")}
    state = {"s2": 0, "raise_next": False, "raising": False, "looks": []}

    def align_grasp(self, s, started):
        state["s2"] += 1
        state["raise_next"] = state["s2"] % 2 == 1     # the 1st, 3rd, 5th transfer's first grasp
        try:
            return plain["_align_grasp"](self, s, started)
        finally:
            state["raise_next"] = False

    def grasp_once(self, tool, *a, **kw):
        # S1's approach plans through _grip too: only the grasp's own descent is raised
        state["raising"], state["raise_next"] = state["raise_next"], False
        try:
            return plain["_grasp_once"](self, tool, *a, **kw)
        finally:
            state["raising"] = False

    def grip(self, centre, R_peg, shape, toward, *, on_board=False):
        pivot, az, g = plain["_grip"](self, centre, R_peg, shape, toward, on_board=on_board)
        if on_board and state["raising"]:
            pivot = pivot + self.up * args.raise_mm / 1000.0
        return pivot, az, g

    def held_peg_seen(self, tool, predicted, origin=None, views=3, *, behind_counts=True):
        seen = plain["_held_peg_seen"](self, tool, predicted, origin, views, behind_counts=behind_counts)
        # what the last look weighed: every peg track whose box covers the lifted point's image
        tracks = []
        grasp_box = self.plan.get(tool, {}).get("box")
        boxes = {int(t[4]): t[:4] for t in self.vision.last.tracks}
        for k in sorted(self.vision.tracks_covering("peg", predicted, margin_px=12.0)):
            sp = self.vision.store.get(k)
            if sp is None:
                continue
            tracks.append({"track": int(k), "source": sp.pose.height_source,
                           "over_mm": round(1000 * float(np.dot(sp.position - np.asarray(predicted), self.up)), 1),
                           "from_seat_mm": None if origin is None else
                           round(1000 * float(np.linalg.norm(sp.position[:2] - np.asarray(origin)[:2])), 1),
                           "planned": bool(self.plan.get(tool, {}).get("track") == k),
                           "age_s": round(self.rt.now - sp.pose.timestamp, 2),
                           "iou_grasp_box": None if grasp_box is None or k not in boxes else
                           round(float(iou_matrix(np.asarray([boxes[k]]), np.asarray([grasp_box]))[0, 0]), 2)})
        truly = _held_ring(self.arm, tool) is not None
        if bool(seen) != truly or args.all_looks:
            state["looks"].append({"seen": bool(seen), "held": truly, "origin": origin is not None,
                                   "behind_counts": behind_counts, "at_s": round(self.rt.now, 2), "tracks": tracks})
        return seen

    ex_module.Executor._align_grasp = align_grasp
    ex_module.Executor._grip = grip
    ex_module.Executor._grasp_once = grasp_once
    ex_module.Executor._held_peg_seen = held_peg_seen
    rows = []
    try:
        for trial in range(args.trials):
            seed = args.seed + trial
            state["s2"] = 0
            config = VisionConfig() if args.board_pole_dilate_px is None else \
                VisionConfig(board_pole_dilate_px=args.board_pole_dilate_px)
            world, vision = world_and_vision(config=config)
            try:
                records, _ = run_trial(world, vision, trial=trial, seed=seed, turbulence=args.turbulence,
                                       transfers=args.transfers, latency_s=args.latency)
            finally:
                world.close()
            for r in records:
                s3 = [s for s in r.surgemes if s[0] == "S3"]
                called_held = bool(s3) and s3[-1][1] == "SUCCESS"
                # one S2 per transfer (the script's): the 1st, 3rd, 5th transfer's was raised
                forced = args.raise_mm > 0 and r.index % 2 == 0 and any(s[0] == "S2" for s in r.surgemes)
                row = {"seed": seed, "transfer": r.index, "forced": forced, "success": r.success,
                       "time_s": round(r.time_s, 2), "failure": r.failure, "s3": s3[-1][1:] if s3 else None,
                       "lifts_held": list(r.lifts), "held_but_left": called_held and bool(r.lifts) and not r.lifts[-1]}
                rows.append(row)
                print(f"seed {seed} transfer {r.index} forced={row['forced']} success={r.success} time={r.time_s:.1f} s "
                      f"failure={r.failure or '-'} S3={row['s3']} lifts={row['lifts_held']}"
                      + ("  <- called held, ring left behind" if row["held_but_left"] else ""))
    finally:
        for name, f in plain.items():
            setattr(ex_module.Executor, name, f)
    forced = [r for r in rows if r["forced"] and r["lifts_held"] and not r["lifts_held"][0]]
    summary = {"seed": args.seed, "trials": args.trials, "transfers": len(rows), "raise_mm": args.raise_mm,
               "latency_s": args.latency, "turbulence": args.turbulence,
               "success": sum(r["success"] for r in rows), "forced_misses": len(forced),
               "recovered": sum(r["success"] for r in forced),
               "held_but_left": sum(r["held_but_left"] for r in rows),
               "looks": state["looks"],
               "rows": rows}
    atomic_write_json(args.json, summary)
    print(f"{summary['success']}/{len(rows)} transfers; forced misses {len(forced)}, recovered {summary['recovered']}, "
          f"lifts called held with the ring left behind {summary['held_but_left']} -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
