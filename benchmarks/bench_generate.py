"""Generator throughput: frames/s at 640x480 with every layer and all ground truth written.

Runs the real `generate()` (the same code as `asap generate peg`) with 1 and 2 workers in this
process tree, on the same seed, and reports frames/s and the 2-worker speed-up. Prints a table
and writes JSON (default bench/generate.json).

    python benchmarks/bench_generate.py [--frames 48] [--size 640x480] [--json PATH]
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


def run_once(frames: int, workers: int, size: tuple[int, int], seed: int) -> float:
    tmp = Path(tempfile.mkdtemp(prefix="asap-bench-"))
    try:
        req = GenerateRequest(out=tmp / "ds", frames=frames, seed=seed, size=size, workers=workers,
                              progress=False)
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
    ap.add_argument("--json", type=Path, default=Path("bench/generate.json"))
    args = ap.parse_args(argv)
    size = tuple(int(v) for v in args.size.lower().split("x"))
    rows = []
    for workers in (1, 2):
        seconds = run_once(args.frames, workers, size, args.seed)
        rows.append({"workers": workers, "frames": args.frames, "seconds": round(seconds, 3),
                     "frames_per_s": round(args.frames / seconds, 2)})
    speedup = rows[1]["frames_per_s"] / rows[0]["frames_per_s"]
    print(f"asap generate peg, {size[0]}x{size[1]}, every layer + ground truth written, seed {args.seed}")
    print(f"{'workers':>8} {'frames':>7} {'seconds':>8} {'frames/s':>9}")
    for r in rows:
        print(f"{r['workers']:>8} {r['frames']:>7} {r['seconds']:>8.2f} {r['frames_per_s']:>9.2f}")
    print(f"2-worker speed-up: {speedup:.2f}x  (goal: >= 10 frames/s)")
    out = {"benchmark": "generate", "size": list(size), "seed": args.seed, "rows": rows,
           "speedup_2_workers": round(speedup, 3), "cpus": os.cpu_count(), "machine": platform.machine(),
           "goal_frames_per_s": 10}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
