"""Loop trials through Ray: the same per-trial records as local workers, and the time each takes.

Runs one sweep of short ASAP trials (default 40: delays 0, 0.25, 0.5, 1 and 5 s x 8 trials, one
transfer each, capped at 60 s of world time, fixed vision latency so that records are
bit-exact) twice in this process tree: on local worker processes, then as Ray tasks on a local
Ray instance with the same number of CPUs (start-up timed apart). Checks that every record but
its wall time is identical, prints a table and writes JSON (default bench/ray_loop.json).

    python benchmarks/bench_ray_loop.py [--trials 8] [--workers 2] [--perception truth|vision] [--json PATH]

``--perception truth`` (default) gives the robot the world's truth instead of the vision
stack: the backends' sameness does not depend on it, and each trial takes ~10x less time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from common.parallel import start_ray
from pipeline.loop.sweep import run_sweep, sweep_tasks
from pipeline.loop.trial import LoopConfig


def _differing_fields(a, b, path: str = "") -> list[str]:
    """Dotted paths of the fields where records ``a`` and ``b`` differ (wall time aside)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [p for k in sorted(set(a) | set(b)) if k != "wall_s"
                for p in _differing_fields(a.get(k), b.get(k), f"{path}.{k}" if path else k)]
    return [] if a == b else [path]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--delays", default="0,0.25,0.5,1,5")
    ap.add_argument("--trials", type=int, default=8, help="trials per delay")
    ap.add_argument("--workers", type=int, default=2, help="local workers, and the local Ray instance's CPUs")
    ap.add_argument("--seed", type=int, default=37000)
    ap.add_argument("--transfers", type=int, default=1)
    ap.add_argument("--cap", type=float, default=60.0)
    ap.add_argument("--perception", choices=("truth", "vision"), default="truth")
    ap.add_argument("--json", type=Path, default=Path("bench/ray_loop.json"))
    args = ap.parse_args(argv)
    delays = [float(d) for d in args.delays.split(",")]
    base = LoopConfig(transfers=args.transfers, cap_s=args.cap, vision_latency_s=0.6)
    tasks = sweep_tasks(base, modes=("asap",), delays=delays, trials=args.trials, seed=args.seed)

    t0 = time.perf_counter()
    local = run_sweep(tasks, workers=args.workers, perception=args.perception)
    local_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    ray, _ = start_ray(workers=args.workers, address=None)
    startup_s = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        on_ray = run_sweep(tasks, workers=args.workers, perception=args.perception, backend="ray")
        ray_s = time.perf_counter() - t0
    finally:
        ray.shutdown()
    fields = [_differing_fields(a, b) for a, b in zip(local, on_ray)]
    differ = [i for i, f in enumerate(fields) if f]
    for i in differ:
        print(f"trial {i} differs in: {', '.join(fields[i][:8])}")
    ok = sum(r["success"] for r in local)
    print(f"{len(tasks)} ASAP trials ({len(delays)} delays x {args.trials}; {args.transfers} transfer(s), cap "
          f"{args.cap:g} s, perception {args.perception}), seed {args.seed}, {args.workers} workers/CPUs")
    print(f"{'backend':>8} {'seconds':>8} {'trials/min':>11}")
    print(f"{'local':>8} {local_s:>8.1f} {60 * len(tasks) / local_s:>11.2f}")
    print(f"{'ray':>8} {ray_s:>8.1f} {60 * len(tasks) / ray_s:>11.2f}   (+ {startup_s:.1f} s Ray start-up)")
    print(f"records identical but wall time: {len(tasks) - len(differ)}/{len(tasks)}; successes {ok}/{len(tasks)}")
    out = {"benchmark": "ray_loop", "trials": len(tasks), "delays": delays, "seed": args.seed,
           "transfers": args.transfers, "cap_s": args.cap, "perception": args.perception, "workers": args.workers,
           "local_s": round(local_s, 2), "ray_s": round(ray_s, 2), "ray_startup_s": round(startup_s, 2),
           "identical": len(tasks) - len(differ), "differing_trials": differ, "successes": ok,
           "cpus": os.cpu_count(), "machine": platform.machine()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0 if not differ else 1


if __name__ == "__main__":
    raise SystemExit(main())
