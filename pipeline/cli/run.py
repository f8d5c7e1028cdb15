"""``asap run robot``: the robot side alone (world, calibration, vision service, executor) fed
the surgemes of an FLS peg transfer; writes per-transfer records, a report and summary.json.

Trial k uses world seed ``seed + k``. Success is scored on the world's truth (never used to
act): the ring on the commanded pole, at most 3 mm above the board, at rest 1 s after release.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from common.files import output_folder_problem
from pipeline.cli import loop


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the robot side (asap run robot) or the full loop (asap run loop)", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    rsub = p.add_subparsers(dest="run_command", metavar="WHAT")
    rsub.required = True
    r = rsub.add_parser("robot", help="the executor alone on FLS peg transfers, vision in the loop",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("--trials", type=int, default=1, help="trials (6 transfers each)")
    r.add_argument("--transfers", type=int, default=6, help="transfers per trial (1-6)")
    r.add_argument("--turbulence", type=float, default=1.0, help="blood turbulence in [0, 1]")
    r.add_argument("--seed", type=int, default=0, help="world seed of the first trial")
    r.add_argument("--out", type=Path, default=Path("out/run_robot"), help="output folder")
    r.add_argument("--record", action="store_true", help="write an MP4 of the processed frames per trial")
    r.add_argument("--latency", type=float, default=None,
                   help="fixed vision latency (s of world time); default: each frame's measured compute time")
    r.add_argument("--cap", type=float, default=30.0, help="world seconds allowed per transfer")
    r.add_argument("--overwrite", action="store_true", help="replace an earlier run in --out")
    r.add_argument("--truth-poses", action="store_true",
                   help="diagnosis only: replace the vision by the world's ground truth (perfect perception "
                        "and calibration); the gap to a normal run is the price of perception")
    r.set_defaults(func=_robot)
    loop.register_run(rsub)


def _robot(args: argparse.Namespace) -> int:
    problems = []
    if args.trials < 1:
        problems.append(f"--trials must be >= 1, got {args.trials}")
    if not 1 <= args.transfers <= 6:
        problems.append(f"--transfers must be in 1..6, got {args.transfers}")
    if not 0.0 <= args.turbulence <= 1.0:
        problems.append(f"--turbulence must be in [0, 1], got {args.turbulence}")
    if args.latency is not None and not 0.0 <= args.latency <= 10.0:
        problems.append(f"--latency must be in [0, 10] s, got {args.latency}")
    if not args.cap > 0:
        problems.append(f"--cap must be > 0, got {args.cap}")
    # an interrupted run leaves its finished trials (transfers.partial.jsonl) and no summary
    bad = output_folder_problem(args.out, overwrite=args.overwrite, marker="summary.json", what="robot run",
                                is_ours=lambda d: (d / "summary.json").exists() or (d / "transfers.partial.jsonl").exists())
    if bad:
        problems.append(bad)
    if problems:
        for msg in problems:
            print(f"asap run robot: error: {msg}", file=sys.stderr)
        return 2

    from tqdm import tqdm

    from pipeline.robot.assemble import world_and_vision
    from pipeline.robot.run import VideoRecorder, run_trial, summarise, write_outputs
    from synthetic.gl import GLBackendError
    from vision.detector import WeightsError

    try:
        world, vision = world_and_vision("truth" if args.truth_poses else "vision")
    except (WeightsError, GLBackendError) as exc:
        print(f"asap run robot: error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").unlink(missing_ok=True)     # an interrupted run never looks complete
    # each finished trial's transfers, as they come: an interrupted run keeps them (no summary)
    partial = args.out / "transfers.partial.jsonl"
    partial.write_text("")
    records, infos = [], []
    bar = tqdm(range(args.trials), desc="trials", unit="trial")
    for k in bar:
        rec = VideoRecorder(args.out / f"trial{k:03d}.mp4") if args.record else None
        try:
            r, info = run_trial(world, vision, trial=k, seed=args.seed + k, turbulence=args.turbulence,
                                cap_s=args.cap, latency_s=args.latency, on_frame=rec, transfers=args.transfers)
        finally:
            if rec is not None:
                rec.close()
        records += r
        infos.append(info)
        with partial.open("a") as fh:
            fh.write("".join(json.dumps(asdict(x)) + "\n" for x in r))
        bar.set_postfix(success=f"{sum(x.success for x in records)}/{len(records)}")
    world.close()
    summary = summarise(records, infos, seed=args.seed, turbulence=args.turbulence)
    summary["perception"] = "ground truth (diagnosis)" if args.truth_poses else "vision service"
    command = loop.invoked_command("asap run robot")
    write_outputs(args.out, records, infos, summary, command)
    partial.unlink(missing_ok=True)
    print(f"asap run robot: {summary['transfers']} transfers, success {summary['success_rate']:.3f} "
          f"(95 % CI {summary['success_ci95'][0]:.3f}-{summary['success_ci95'][1]:.3f}), "
          f"{summary['time_per_transfer_s'] or float('nan'):.1f} s per successful transfer, failures "
          f"{ {k: v for k, v in summary['failures'].items() if v} }, {summary['speed_x_real_time']:.2f}x real time; "
          f"wrote {args.out}/summary.json, report.md")
    return 0
