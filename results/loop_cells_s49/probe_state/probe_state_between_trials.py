"""Which object carries state between a worker's trials: the world or the vision? (probe)"""
import os, sys, json
for k, v in {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}.items():
    os.environ[k] = v
from vision.torch_env import import_torch
torch = import_torch(); torch.set_num_threads(1)
from pipeline.loop.trial import LoopConfig
from pipeline.loop.sweep import run_one
from pipeline.robot.assemble import world_and_vision
mode = sys.argv[1]; first = int(sys.argv[2])
cfg = LoopConfig(mode="asap", delay_s=5.0, vision_latency_s=0.6)
world, vision = world_and_vision("vision")
r1 = run_one(cfg, seed=40440, trial=first - 40440, world=world, vision=vision)
if mode == "fresh_vision":
    _, vision = world_and_vision("vision")
elif mode == "fresh_world":
    world, _ = world_and_vision("vision")
r2 = run_one(cfg, seed=40440, trial=2, world=world, vision=vision)
for r in (r1, r2):
    print(mode, first, r["seed"], r["success"], r["completion_time_s"], r["details"]["error_recoveries"], flush=True)
