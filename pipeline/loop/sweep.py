"""Run loop trials: one (``run_one``) or a sweep over modes x delays x trials (``run_sweep``).

Trial ``k`` of every cell uses world seed ``seed + k`` and evaluation subject ``k`` of
``seed`` (a paired design: each mode and delay meets the same boards and the same people).
Workers are processes, each with its own world and vision (models loaded once per worker);
results come back as dicts and are written by the caller, in task order, so that a rerun with
the same seed writes the same records whatever the worker count (the vision latency is the
measured compute time unless fixed, which the machine's load changes: fix it for bit-exact
reruns). Checked by benchmarks/bench_ray_loop.py: 40 short trials, 40 of 40 records
identical between local workers and Ray tasks, which hand trials to processes in other orders.
"""

from __future__ import annotations

from dataclasses import replace

from common.parallel import run_tasks
from pipeline.loop.trial import LoopConfig

_WORKER: dict = {}


def run_one(cfg: LoopConfig, *, seed: int, trial: int, world=None, vision=None, perception: str = "vision",
            on_frame=None, progress=None, display=None, want_artefacts: bool = False, live_rate: float | None = None):
    """Trial ``trial`` of ``cfg`` (world seed ``seed + trial``); the result dict (and artefacts).
    ``live_rate``: run it over real sockets, the robot in a child process, at that many world
    seconds per wall second (``pipeline/loop/live.py``; ASAP only, no recording)."""
    from pipeline.loop.asap import run_asap_trial
    from pipeline.loop.teleop import run_teleop_trial
    from pipeline.operator.subjects import draw_subject

    subject = draw_subject(seed, trial, cfg.subject_split)
    if live_rate is None and world is None:
        from pipeline.robot.assemble import world_and_vision

        world, vision = world_and_vision(perception if cfg.mode == "asap" else "truth")
    if live_rate is not None:                  # the robot's world and vision live in the child process
        from pipeline.loop.live import run_live_trial

        res, art = run_live_trial(cfg, seed=seed + trial, subject=subject, rate=live_rate, perception=perception,
                                  progress=progress)
    elif cfg.mode == "asap":
        res, art = run_asap_trial(world, vision, cfg, seed=seed + trial, subject=subject, on_frame=on_frame,
                                  progress=progress, display=display)
    else:
        res, art = run_teleop_trial(world, cfg, seed=seed + trial, subject=subject, on_frame=on_frame,
                                    progress=progress)
    out = res.to_dict()
    out["trial"] = trial
    return (out, art) if want_artefacts else out


def _init(perception: str) -> None:
    """One world and its vision per worker process (models loaded once)."""
    from pipeline.robot.assemble import world_and_vision

    _WORKER["world"], _WORKER["vision"] = world_and_vision(perception)


def _task(args) -> dict:
    cfg, seed, trial = args
    return run_one(cfg, seed=seed, trial=trial, world=_WORKER["world"], vision=_WORKER["vision"])


def sweep_tasks(base: LoopConfig, *, modes, delays, trials: int, seed: int) -> list[tuple[LoopConfig, int, int]]:
    return [(replace(base, mode=mode, delay_s=float(d)), seed, k) for d in delays for mode in modes for k in range(trials)]


def run_sweep(tasks, *, workers: int = 1, perception: str = "vision", on_result=None, backend: str = "local",
              ray_address: str | None = None, live_rate: float | None = None) -> list[dict]:
    """Every task ``(cfg, seed, trial)``; results in task order. ``on_result(i, result)`` as each ends.

    ``backend``: ``local`` (``workers`` processes, each with its world and vision) or ``ray``
    (one Ray task per trial, 1 CPU and one torch thread each; see :mod:`common.parallel`).
    ``live_rate``: each trial over real sockets at that many world seconds per wall second, one
    after another in this process (each is two processes already: ``pipeline/loop/live.py``)."""
    results: list[dict | None] = [None] * len(tasks)
    if live_rate is not None:
        for i, (cfg, seed, trial) in enumerate(tasks):
            results[i] = run_one(cfg, seed=seed, trial=trial, perception=perception, live_rate=live_rate)
            if on_result is not None:
                on_result(i, results[i])
        return results
    # run_tasks' thread defaults are the sweep's: a Ray task 1, a local worker cores / workers
    for i, r in run_tasks(_task, tasks, backend=backend, workers=workers, ray_address=ray_address,
                          initializer=_init, initargs=(perception,)):
        results[i] = r
        if on_result is not None:
            on_result(i, r)
    return results
