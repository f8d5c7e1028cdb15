"""What the robot reports of each ring, view by view, from the trial's first feedback on.

Runs one ASAP loop trial of a sweep (world seed ``--seed`` + ``--trial``, in one process on the
virtual clock, as ``asap eval loop`` runs it) and, for each feedback view with a new camera
stamp that reaches the operator's station, prints: the station's state before it acts on the
view (``waiting`` until its first sync), how long it waited to start, how many rings the view
reports and, per true ring, the x-y distance (mm) from the truth to the nearest reported ring
(the truth in the frame the robot acts in, ``asap.rings_in_robot_frame``, as the trial scores
the replica; read for scoring only). A ring the view does not report shows as the distance
to another ring (tens of mm). Before the first view: the hand-eye calibration's own error at
each true ring (the truth carried through the calibrated ``T_base_cam``,
``asap.rings_through_calibration``), the part of a report's error no pose estimate can mend.
After the first sync: where the replica put each true ring (x, y, z against the truth).
Stops at camera stamp ``--until``.

    python benchmarks/probe_first_views.py [--seed 39960] [--trial 11] [--delay 0] [--until 45]
        [--vision-latency 0.6]

(Thirty-ninth session: world 39971, every ring reported 0.8-2.3 mm off for 15 s and one never;
world 39925, ring 5 reported 3.9-4.1 mm off for 3 s, 5.2 mm for 1.2 s, then 1.2 mm.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing


class _Enough(Exception):
    """Raised from inside the trial once the probe has seen what it asked for."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=39960, help="the sweep's seed (world seed = seed + trial)")
    p.add_argument("--trial", type=int, default=11)
    p.add_argument("--delay", type=float, default=0.0, help="one-way delay (s)")
    p.add_argument("--until", type=float, default=45.0, help="stop after the view of this camera stamp (s)")
    p.add_argument("--vision-latency", type=float, default=0.6, help="the robot's vision latency per frame (s)")
    args = p.parse_args(argv)

    from pipeline.loop.asap import poles_in_robot_frame, rings_in_robot_frame, rings_through_calibration
    from pipeline.loop.sweep import run_one
    from pipeline.loop.trial import LoopConfig
    from pipeline.operator.station import OperatorStation
    from pipeline.robot.assemble import world_and_vision

    world, vision = world_and_vision("vision")
    received = OperatorStation.on_events
    last_stamp = [None]
    printed_calibration = [False]
    printed_sync = [False]

    def on_events(station, events):
        received(station, events)
        fb = station.feedback
        if fb is None or fb.stamp == last_stamp[0]:
            return
        last_stamp[0] = fb.stamp
        truth = rings_in_robot_frame(world)
        rep = np.array([o.position for o in fb.objects if o.category == "peg"]).reshape(-1, 3)
        near = [1000 * float(np.min(np.linalg.norm(rep[:, :2] - t[:2], axis=1))) if len(rep) else float("nan")
                for t in truth]
        if not printed_calibration[0] and vision.T_base_cam is not None:
            printed_calibration[0] = True
            calib = rings_through_calibration(world, vision.T_base_cam) - truth
            print("calibration's own error at each true ring (x, y mm; a perfect pose through T_base_cam): "
                  f"{np.round(1000 * calib[:, :2], 2).tolist()}; |xy| {np.round(1000 * np.linalg.norm(calib[:, :2], axis=1), 2).tolist()}",
                  flush=True)
        print(f"stamp {fb.stamp:6.2f} s  {station.state:8s} start wait {station.stats.start_wait_s:5.2f} s  "
              f"{len(rep)} rings reported; per true ring, nearest report (mm): {np.round(near, 2).tolist()}", flush=True)
        if station.state != "waiting" and not printed_sync[0]:
            printed_sync[0] = True
            placed = station.replica.peg_positions_base()
            rows, cols = linear_sum_assignment(np.linalg.norm(truth[:, None] - placed[None], axis=2))
            off = 1000 * (placed[cols] - truth[rows])
            print("the first sync's replica rings against the truth, per true ring (dx, dy, dz mm): "
                  f"{np.round(off, 2).tolist()}", flush=True)
            poles = np.array([o.position for o in fb.objects if o.category == "pole"]).reshape(-1, 3)
            true_poles = poles_in_robot_frame(world)
            rows, cols = linear_sum_assignment(np.linalg.norm(true_poles[:, None] - poles[None], axis=2))
            off = 1000 * (poles[cols] - true_poles[rows])
            print(f"the view's {len(poles)} poles against the truth (dx, dy, dz mm): mean {np.round(off.mean(axis=0), 2).tolist()}, "
                  f"each {np.round(off[:, :2], 2).tolist()}", flush=True)
        if fb.stamp >= args.until:
            raise _Enough

    OperatorStation.on_events = on_events
    try:
        run_one(LoopConfig(mode="asap", delay_s=args.delay, vision_latency_s=args.vision_latency),
                seed=args.seed, trial=args.trial, world=world, vision=vision)
    except _Enough:
        pass
    finally:
        OperatorStation.on_events = received
    return 0


if __name__ == "__main__":
    sys.exit(main())
