"""How far the operator's replica puts each ring from the remote truth, from its first sync on.

Runs one ASAP loop trial of a sweep (world seed ``--seed`` + ``--trial``, in one process on the
virtual clock, as ``asap eval loop`` runs it) and stops it ``--feedbacks`` feedback messages
after the replica's first sync. At that sync (where ``asap eval loop`` scores the replica) it
prints, per ring in the base frame (mm): the truth, the robot's report that the sync used, and
the replica's placement; then, per later feedback, for the ring the sync placed worst: its
nearest report's distance from the truth and the replica's nearest ring's distance (the
replica's rings follow the reports only as ``Replica.follow_resting`` allows). The truth is read
for scoring only, as the trial itself does.

    python benchmarks/probe_replica_sync.py [--seed 39920] [--trial 5] [--delay 0] [--feedbacks 40]
        [--vision-latency 0.6] [--follow-min-mm D]

``--follow-min-mm D``: a what-if, the replica's ``FOLLOW_MIN_M`` (a resting ring follows a report
standing farther than this from it; 5 mm) set to D mm for this run only.

(Thirty-seventh session: world 39925 of the one-piece sweep, one ring 3.7 mm off at the sync;
its reports settle under 1 mm within 2 s and the replica keeps it 2.5 mm off.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing


class _Enough(Exception):
    """Raised from inside the trial once the probe has seen what it asked for."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=39920, help="the sweep's seed (world seed = seed + trial)")
    p.add_argument("--trial", type=int, default=5)
    p.add_argument("--delay", type=float, default=0.0, help="one-way delay (s)")
    p.add_argument("--feedbacks", type=int, default=40, help="feedback messages to follow after the first sync")
    p.add_argument("--vision-latency", type=float, default=0.6, help="the robot's vision latency per frame (s)")
    p.add_argument("--follow-min-mm", type=float, default=None,
                   help="what-if: the replica's FOLLOW_MIN_M for this run (mm; default the code's 5)")
    args = p.parse_args(argv)

    import pipeline.operator.replica as replica_module

    if args.follow_min_mm is not None:
        replica_module.FOLLOW_MIN_M = args.follow_min_mm / 1000.0

    from pipeline.loop.sweep import run_one
    from pipeline.loop.trial import LoopConfig
    from pipeline.operator.station import OperatorStation

    seen = {"truth": None, "worst": None, "after": 0}
    scored, received = OperatorStation.positions_error, OperatorStation.on_events

    def positions_error(station, truth_base):
        errors = scored(station, truth_base)
        if seen["truth"] is None:
            truth = np.asarray(truth_base, float)
            reports = np.array([o.position for o in station.feedback.objects if o.category == "peg"]).reshape(-1, 3)
            mm = lambda a: np.round(1000 * np.asarray(a), 2)                      # noqa: E731
            print(f"first sync (feedback {station.feedback.seq}): replica error per ring (mm) {mm(errors).tolist()}")
            print("truth (mm):\n", mm(truth), "\nreported (mm):\n", mm(reports),
                  "\nreplica (mm):\n", mm(station.replica.peg_positions_base()))
            seen["truth"] = truth
            seen["worst"] = int(np.argmax([np.min(np.linalg.norm(station.replica.peg_positions_base() - t, axis=1))
                                           for t in truth]))
        return errors

    def on_events(station, events):
        before = station.feedback.seq if station.feedback is not None else None
        received(station, events)
        fb = station.feedback
        if seen["truth"] is None or fb is None or fb.seq == before:
            return
        target = seen["truth"][seen["worst"]]
        reports = np.array([o.position for o in fb.objects if o.category == "peg"]).reshape(-1, 3)
        report = np.min(np.linalg.norm(reports - target, axis=1)) if len(reports) else float("nan")
        mine = station.replica.peg_positions_base()
        k = int(np.argmin(np.linalg.norm(mine - target, axis=1)))
        replica = np.linalg.norm(mine[k] - target)
        # what keeps follow_resting from moving that replica ring: held since the sync, a tool near
        w = station.replica.world
        ring_w = w.truth()[k].T_world_peg[:3, 3]
        tool_m = min(np.linalg.norm(w._tool_pose_world(t)[0] - ring_w) for t in w._tools)
        held = k in station.replica._held_since_sync
        print(f"feedback {fb.seq} (stamp {fb.stamp:.2f} s): ring {seen['worst']}'s nearest report "
              f"{1000 * report:.2f} mm from the truth, the replica's nearest ring {1000 * replica:.2f} mm "
              f"(held since the sync: {held}; nearest replica tool pivot {1000 * tool_m:.0f} mm)")
        seen["after"] += 1
        if seen["after"] >= args.feedbacks:
            raise _Enough

    OperatorStation.positions_error, OperatorStation.on_events = positions_error, on_events
    cfg = LoopConfig(mode="asap", delay_s=args.delay, vision_latency_s=args.vision_latency)
    try:
        run_one(cfg, seed=args.seed, trial=args.trial)
    except _Enough:
        pass
    finally:
        OperatorStation.positions_error, OperatorStation.on_events = scored, received
    if seen["truth"] is None:
        print("the trial ended before its first sync", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
