"""Pose estimation benchmark: milliseconds per object (goal < 10 ms), by class and mode.

    .venv/bin/python benchmarks/bench_pose.py [--data DIR] [--frames 8] [--repeats 3] [--config POSE.yaml]
                                              [--json bench/pose.json]

Without ``--data`` it renders ``--frames`` frames at 640x480, turbulence 0.5, seed 9100 into a
temporary folder (about 1 s). Every annotated object is estimated with its ground-truth mask
(other objects' masks as occluders), ``--repeats`` times; the table gives the median and 90th
percentile per object of the best repeat, and the whole-frame time per frame. Modes: ``fill``
(the default estimator), ``no_fill`` (no mask dilation / hole filling) and ``known_shape``
(pegs fitted with their own shape only, as a tracked peg whose shape the pose store already
knows; the other classes as in ``fill``). The first call is made before timing (scipy/open3d
imports are not counted). Prints a table and writes JSON (machine, versions, seed included).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing


def load_jobs(root: Path):
    import cv2

    from calibration.camera import PinholeCamera

    jobs = []
    for pose_path in sorted(root.glob("poses/*/*.json")):
        split, name = pose_path.parent.name, pose_path.stem
        meta = json.loads(pose_path.read_text())
        cam = PinholeCamera.from_dict(meta["camera"])
        T = np.asarray(meta["T_world_cam"])
        depth = cv2.imread(str(root / "depth" / split / f"{name}.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000
        ids = cv2.imread(str(root / "masks" / split / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        inst = (ids > 0) & (ids < 65534)
        for o in meta["objects"]:
            if o["annotated"]:
                m = ids == o["instance_id"]
                jobs.append((name, o["category"], m, depth, cam, T, inst & ~m, o.get("shape") or None))
    return jobs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: render a small one)")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=9100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=Path("bench/pose.json"))
    ap.add_argument("--config", type=Path, default=None, help="pose YAML (default: vision/pose.yaml)")
    args = ap.parse_args()

    from vision.pose import PoseEstimator, load_config

    tmp = None
    root = args.data
    if root is None:
        import os

        os.environ.setdefault("MUJOCO_GL", "egl")
        from synthetic.generate import GenerateRequest, generate

        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name) / "ds"
        generate(GenerateRequest(out=root, frames=args.frames, seed=args.seed, size=(640, 480),
                                 turbulence=(0.5, 0.5), split="test", progress=False))
    jobs = load_jobs(root)
    if not jobs:
        print("bench_pose: no annotated objects", file=sys.stderr)
        return 2
    results = {}
    # fill: the default; no_fill: raw depth only; known_shape: the default for a tracked peg whose
    # shape is already known (vision.pose_store.PoseStore.shapes), so only that shape is fitted
    for mode in ("fill", "no_fill", "known_shape"):
        fill = mode != "no_fill"
        est = PoseEstimator(load_config(args.config))
        j0 = jobs[0]
        est.estimate(j0[2], j0[3], j0[4], j0[5], category=j0[1], occluders=j0[6], fill=fill)  # imports
        best = None
        for _ in range(args.repeats):
            times = {}
            for name, cat, m, d, cam, T, occ, shape in jobs:
                t0 = time.perf_counter()
                est.estimate(m, d, cam, T, category=cat, occluders=occ, fill=fill,
                             shape=shape if mode == "known_shape" and cat == "peg" else None)
                times.setdefault(cat, []).append(time.perf_counter() - t0)
            total = sum(sum(v) for v in times.values())
            if best is None or total < best[0]:
                best = (total, times)
        total, times = best
        n_frames = len({j[0] for j in jobs})
        row = {cat: {"objects": len(v), "median_ms": 1000 * float(np.median(v)),
                     "p90_ms": 1000 * float(np.percentile(v, 90))} for cat, v in sorted(times.items())}
        all_t = np.concatenate([np.asarray(v) for v in times.values()])
        row["all"] = {"objects": int(len(all_t)), "median_ms": 1000 * float(np.median(all_t)),
                      "p90_ms": 1000 * float(np.percentile(all_t, 90)), "per_frame_ms": 1000 * total / n_frames}
        results[mode] = row
    print(f"pose estimation, {len(jobs)} objects in {len({j[0] for j in jobs})} frames at 640x480 "
          f"(best of {args.repeats}; goal < 10 ms per object)")
    print(f"{'mode':>11} {'class':>6} {'objects':>8} {'median ms':>10} {'p90 ms':>8}")
    for mode, row in results.items():
        for cat, r in row.items():
            print(f"{mode:>11} {cat:>6} {r['objects']:>8} {r['median_ms']:>10.2f} {r['p90_ms']:>8.2f}")
        print(f"{mode:>11} {'frame':>6} {'':>8} {row['all']['per_frame_ms']:>10.1f}  (all objects of one frame)")
    import cv2
    import scipy

    out = {"results": results, "seed": args.seed, "config": str(args.config or "vision/pose.yaml"),
           "frames": args.frames if args.data is None else None,
           "data": str(args.data) if args.data else "rendered 640x480 turbulence 0.5",
           "machine": {"python": platform.python_version(), "processor": platform.machine(),
                       "numpy": np.__version__, "scipy": scipy.__version__, "opencv": cv2.__version__}}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")
    print(f"wrote {args.json}")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
