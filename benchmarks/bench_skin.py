"""Burned-skin generator throughput and the flex's simulation speed.

Three numbers, all in this process tree on one seed: frames/s of `asap generate skin` (the real
`generate()`) for independent frames with 2 local workers, frames/s for simulated debridement
sequences with 2 workers (one sequence per worker at a time), and the sheet's physics alone
(a debridement stepped without rendering) as world seconds per wall second on one core.
Goals (issue 19): >= 5 frames/s at 640x480 with 2 workers; the flex at >= 1x real time.

    python benchmarks/bench_skin.py [--frames 48] [--sequence-frames 60] [--json bench/skin.json]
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

import numpy as np

from synthetic.generate import GenerateRequest, generate
from synthetic.skin_config import SkinConfig


def _generate(frames: int, *, sequence: bool, sequences: int, workers: int, seed: int) -> float:
    tmp = Path(tempfile.mkdtemp(prefix="asap-bench-skin-"))
    try:
        req = GenerateRequest(out=tmp / "ds", frames=frames, seed=seed, workers=workers, progress=False,
                              task="skin", config=SkinConfig(), sequence=sequence,
                              sequences=sequences if sequence else 1)
        t0 = time.perf_counter()
        generate(req)
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def physics_speed(frames: int, seed: int) -> dict:
    """World seconds per wall second of one debridement's physics (no rendering)."""
    from synthetic.skin_randomization import sample_mesh
    from synthetic.skin_scene import SkinScene
    from synthetic.skin_sequence import SETTLE_S, Debridement

    cfg = SkinConfig()
    rng = np.random.default_rng(seed)
    mesh = sample_mesh(rng, cfg)
    scene = SkinScene(cfg, mesh, 64, 48)
    seq = Debridement(rng, cfg, mesh, 0.5, frames, cfg.dataset.sequence_fps)
    t0 = time.perf_counter()
    for _ in seq.frames(scene):
        pass
    wall = time.perf_counter() - t0
    world = SETTLE_S + (frames - 1) / cfg.dataset.sequence_fps
    return {"world_s": round(world, 3), "wall_s": round(wall, 3), "realtime_factor": round(world / wall, 2),
            "vertices": int(sum(len(p.rest) for p in mesh.pieces)), "timestep_s": scene.model.opt.timestep}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--sequence-frames", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=Path("bench/skin.json"))
    args = ap.parse_args(argv)
    frames_s = _generate(args.frames, sequence=False, sequences=1, workers=2, seed=args.seed)
    seq_s = _generate(args.sequence_frames, sequence=True, sequences=2, workers=2, seed=args.seed)
    phys = physics_speed(args.sequence_frames, args.seed)
    out = {"frames": {"frames": args.frames, "workers": 2, "seconds": round(frames_s, 2),
                      "frames_per_s": round(args.frames / frames_s, 2)},
           "sequences": {"frames": 2 * args.sequence_frames, "workers": 2, "seconds": round(seq_s, 2),
                         "frames_per_s": round(2 * args.sequence_frames / seq_s, 2)},
           "physics": phys, "size": [640, 480], "seed": args.seed, "cpus": os.cpu_count(),
           "python": platform.python_version()}
    print(f"skin frames:    {out['frames']['frames_per_s']:.2f} frames/s (2 workers, {args.frames} frames, "
          "process start included)")
    print(f"skin sequences: {out['sequences']['frames_per_s']:.2f} frames/s (2 workers, 2 x {args.sequence_frames})")
    print(f"flex physics:   {phys['realtime_factor']:.2f}x real time ({phys['vertices']} vertices, "
          f"step {phys['timestep_s'] * 1e3:.2f} ms)")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
