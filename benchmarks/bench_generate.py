"""Generator throughput: frames/s at 640x480 with every layer and all ground truth written.

Runs the real `generate()` (the same code as `asap generate peg`) with 1 and 2 local workers
and, when Ray is installed, on a local Ray instance with 2 CPUs (its start-up timed apart, the
run once it is up), all in this process tree on the same seed, and reports frames/s, the
2-worker speed-up and Ray's throughput against the 2 local workers. Prints a table and writes
JSON (default bench/generate.json).

    python benchmarks/bench_generate.py [--frames 48] [--size 640x480] [--no-ray] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

from synthetic.generate import GenerateRequest, generate


def run_once(frames: int, workers: int, size: tuple[int, int], seed: int, backend: str = "local") -> float:
    tmp = Path(tempfile.mkdtemp(prefix="asap-bench-"))
    try:
        req = GenerateRequest(out=tmp / "ds", frames=frames, seed=seed, size=size, workers=workers,
                              backend=backend, progress=False)
        t0 = time.perf_counter()
        generate(req)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-ray", action="store_true", help="leave out the Ray row")
    ap.add_argument("--json", type=Path, default=Path("bench/generate.json"))
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    rows = []
    for workers in (1, 2):
        seconds = run_once(args.frames, workers, size, args.seed)
        rows.append({"backend": "local", "workers": workers, "frames": args.frames, "seconds": round(seconds, 3),
                     "frames_per_s": round(args.frames / seconds, 2)})
    ray_startup = ray_ratio = None
    if not args.no_ray:
        from common.parallel import BackendUnavailable, start_ray

        try:
            t0 = time.perf_counter()
            ray, _ = start_ray(workers=2, address=None)
            ray_startup = time.perf_counter() - t0
        except BackendUnavailable as exc:
            print(f"no Ray row: {exc}")
        else:
            try:
                run_once(4, 2, size, args.seed, backend="ray")     # warm the Ray workers (spawn, GL)
                seconds = run_once(args.frames, 2, size, args.seed, backend="ray")
            finally:
                ray.shutdown()
            rows.append({"backend": "ray", "workers": 2, "frames": args.frames, "seconds": round(seconds, 3),
                         "frames_per_s": round(args.frames / seconds, 2)})
            ray_ratio = rows[2]["frames_per_s"] / rows[1]["frames_per_s"]
    speedup = rows[1]["frames_per_s"] / rows[0]["frames_per_s"]
    print(f"asap generate peg, {size[0]}x{size[1]}, every layer + ground truth written, seed {args.seed}")
    print(f"{'backend':>8} {'workers':>8} {'frames':>7} {'seconds':>8} {'frames/s':>9}")
    for r in rows:
        print(f"{r['backend']:>8} {r['workers']:>8} {r['frames']:>7} {r['seconds']:>8.2f} {r['frames_per_s']:>9.2f}")
    print(f"2-worker speed-up: {speedup:.2f}x  (goal: >= 20 frames/s with 2 workers)")
    if ray_ratio is not None:
        print(f"Ray (2 CPUs, once up) / local 2 workers: {ray_ratio:.2f}x (goal >= 0.9x); Ray start-up {ray_startup:.1f} s")
    out = {"benchmark": "generate", "size": list(size), "seed": args.seed, "rows": rows,
           "speedup_2_workers": round(speedup, 3), "cpus": os.cpu_count(), "machine": platform.machine(),
           "goal_frames_per_s": 20, "ray_startup_s": None if ray_startup is None else round(ray_startup, 2),
           "ray_vs_local_2_workers": None if ray_ratio is None else round(ray_ratio, 3), "goal_ray_vs_local": 0.9}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
