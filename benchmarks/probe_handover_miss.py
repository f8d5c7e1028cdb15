"""Fault injection at the hand-over: the partner's grip pushed off the wall, to exercise S5's
hold check and its recovery (the partner picking the fallen ring up off the board).

Every other hand-over (the 1st, 3rd, 5th of a trial) the partner's planned pivot is moved
``--shift-mm`` along its jaws' closing axis (``Executor._grip`` wrapped in this process only,
for grips in the air), so that its jaws close beside the ring's wall and the ring falls when the
holder lets go. The world's truth probe says whether each hand-over held; the executor never
sees it. Prints one line per transfer (success, time, the surgemes that failed or recovered,
the hand-over's truth) and writes JSON: per transfer, and the count of forced misses, of those
recovered, and of those S5 called held although the ring had fallen.

    python benchmarks/probe_handover_miss.py [--seed 39256] [--trials 2] [--transfers 6]
        [--shift-mm 6] [--latency 0.2] [--json bench/probe_handover_miss.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=39256, help="world seed of the first trial")
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--transfers", type=int, default=6, help="transfers per trial (1-6)")
    ap.add_argument("--shift-mm", type=float, default=6.0, help="the partner's grip moved this far off (mm)")
    ap.add_argument("--latency", type=float, default=0.2, help="fixed vision latency (world s): deterministic")
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--json", type=Path, default=Path("bench/probe_handover_miss.json"))
    args = ap.parse_args(argv)
    if not 1 <= args.transfers <= 6 or args.trials < 1:
        ap.error("--transfers must be 1-6 and --trials >= 1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from pipeline.robot import executor as ex_module
    from pipeline.robot.run import run_trial
    from pipeline.robot.assemble import world_and_vision

    plain_grip = ex_module.Executor._grip
    count = {"n": 0}

    def shifted_grip(self, centre, R_peg, shape, toward, *, on_board=False):
        pivot, az, grip = plain_grip(self, centre, R_peg, shape, toward, on_board=on_board)
        if not on_board:                       # a partner's grip at the hand-over
            count["n"] += 1
            if count["n"] % 2 == 1:
                closing = np.array([-math.sin(az), math.cos(az), 0.0])    # the tool's x: across the jaws
                pivot = pivot + closing * args.shift_mm / 1000.0
        return pivot, az, grip

    ex_module.Executor._grip = shifted_grip
    rows = []
    try:
        for trial in range(args.trials):
            seed = args.seed + trial
            count["n"] = 0
            world, vision = world_and_vision()
            try:
                records, _ = run_trial(world, vision, trial=trial, seed=seed, turbulence=args.turbulence,
                                       transfers=args.transfers, latency_s=args.latency)
            finally:
                world.close()
            brought = 0         # the S4s so far: each plans one grip in the air, every odd one shifted
            for r in records:
                s5 = [s for s in r.surgemes if s[0] == "S5"]
                forced = any(s[0] == "S4" for s in r.surgemes) and (brought := brought + 1) % 2 == 1
                row = {"seed": seed, "transfer": r.index, "forced": forced, "success": r.success,
                       "time_s": round(r.time_s, 2), "failure": r.failure,
                       "s5": s5[-1][1:] if s5 else None, "handover_held": [h["held"] for h in r.handovers]}
                rows.append(row)
                print(f"seed {seed} transfer {r.index} forced={row['forced']} success={r.success} "
                      f"time={r.time_s:.1f} s failure={r.failure or '-'} S5={row['s5']} held={row['handover_held']}")
    finally:
        ex_module.Executor._grip = plain_grip
    forced = [r for r in rows if r["forced"] and r["handover_held"] and not r["handover_held"][0]]
    summary = {"seed": args.seed, "trials": args.trials, "transfers": len(rows), "shift_mm": args.shift_mm,
               "latency_s": args.latency, "turbulence": args.turbulence,
               "success": sum(r["success"] for r in rows),
               "forced_misses": len(forced), "recovered": sum(r["success"] for r in forced),
               "called_held_after_a_fall": sum(bool(r["s5"]) and r["s5"][0] == "SUCCESS" and r["s5"][2] == 0
                                               for r in forced),
               "rows": rows}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.json.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=1))
    tmp.replace(args.json)
    print(f"{summary['success']}/{len(rows)} transfers; forced misses {len(forced)}, recovered {summary['recovered']}, "
          f"called held after a fall {summary['called_held_after_a_fall']} -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
