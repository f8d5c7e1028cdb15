"""Where one generated frame's time goes: the stages of ``render_shard`` timed one by one.

Renders ``--frames`` frames (after 2 warm-up frames) in this process with one llvmpipe thread
(as a generation worker has), writing every file of a dataset frame to a temporary folder, and
prints the mean milliseconds per frame of each stage: the GL passes, the amodal layers, the
depth model, ground truth, PNG encoding by layer, RLE. Numbers are for the machine it runs on;
compare stages within one run.

    python benchmarks/profile_generate.py [--frames 24] [--size 640x480] [--seed 0] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("LP_NUM_THREADS", "1")    # before the first GL context: a worker's setting
    os.environ.setdefault("MUJOCO_GL", "egl")
    import synthetic.dataset as dataset
    from synthetic import generate as gen
    from synthetic.config import GeneratorConfig
    from synthetic.depth_sensor import simulate_depth
    from synthetic.ground_truth import annotate
    from synthetic.peg_scene import CLOT, LIQUID
    from synthetic.randomization import FRAME, sample_frame_state, unit_rng

    size = tuple(int(v) for v in args.size.lower().split("x"))
    cfg = GeneratorConfig()
    scene, renderer = gen._scene_for(cfg, size)
    spent: dict[str, float] = defaultdict(float)

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t0
        return wrapper

    draw = renderer._draw
    renderer._draw = lambda segment, want_depth: timed(
        "GL pass: " + ("ID + depth" if want_depth else ("ID (amodal layer)" if segment else "lit RGB")), draw)(segment, want_depth)
    renderer._amodal_masks = timed("amodal layers (GL included)", renderer._amodal_masks)
    renderer.upload_dynamic_assets = timed("mesh + texture upload", renderer.upload_dynamic_assets)
    imwrite = dataset._imwrite
    dataset._imwrite = lambda path, image: timed(f"PNG {path.parent.parent.name}", imwrite)(path, image)
    dataset.encode_rle = timed("RLE", dataset.encode_rle)
    stages = {"sample state": sample_frame_state, "apply state": scene.apply, "render (all GL)": renderer.render,
              "ground truth": annotate, "RGB noise": gen.add_sensor_noise, "depth model": simulate_depth,
              "write files (PNG, RLE, JSON)": dataset.write_frame}
    f = {k: timed(k, v) for k, v in stages.items()}
    with tempfile.TemporaryDirectory(prefix="asap-profile-") as tmp:
        root = Path(tmp)
        dataset.make_dirs(root, ["train"])
        for i in range(args.frames + 2):
            if i == 2:
                spent.clear()
                t0 = time.perf_counter()
            rng = unit_rng(args.seed, FRAME, i)
            turb = gen._turbulence(rng, (0.0, 1.0))
            state, _ = f["sample state"](rng, cfg, turb, scene.pole_xy)
            f["apply state"](state)
            layers = f["render (all GL)"]()
            truths = f["ground truth"](scene, layers)
            rgb = f["RGB noise"](layers.rgb, cfg.render.rgb_noise, rng)
            liquid = (layers.labels == LIQUID) | (layers.labels == CLOT)
            depth = f["depth model"](layers.depth, layers.rgb, liquid, turb, cfg.sensor, rng, image_width=size[0])
            rec = dataset.FrameRecord(i, "train", size[0], size[1], turb, None, None)
            f["write files (PNG, RLE, JSON)"](root, rec, rgb=rgb, depth=depth, depth_clean=layers.depth, labels=layers.labels,
                                              truths=truths, camera_dict=scene.camera_model(state.fovy_deg).to_dict(),
                                              T_world_cam=state.T_world_cam, min_visible_pixels=cfg.dataset.min_visible_pixels,
                                              seed=args.seed)
        total = time.perf_counter() - t0
    renderer.close()
    per = {k: 1000 * v / args.frames for k, v in spent.items()}
    print(f"one {size[0]}x{size[1]} frame, every layer + ground truth, 1 llvmpipe thread, {args.frames} frames, seed {args.seed}")
    for k, v in sorted(per.items(), key=lambda kv: -kv[1]):
        print(f"  {k:34s} {v:7.1f} ms")
    print(f"  {'total per frame':34s} {1000 * total / args.frames:7.1f} ms  ({args.frames / total:.2f} frames/s)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"benchmark": "profile_generate", "size": list(size), "frames": args.frames,
                                         "seed": args.seed, "ms_per_frame": round(1000 * total / args.frames, 2),
                                         "stages_ms": {k: round(v, 2) for k, v in per.items()}}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
