"""``asap run loop`` (one trial of the full loop) and ``asap eval loop`` (the delay sweep).

A trial: the operator simulator performs the FLS peg transfer in its replica; in ``asap`` mode
the recognised surgemes cross the link to the robot, which executes them with its own vision
on the blood-covered board, and its feedback comes back; in ``teleop`` mode the same person
drives the robot's tools directly through delayed video. Default: one process on the
simulated link and a virtual clock (deterministic when ``--vision-latency`` is fixed).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from common.files import output_folder_problem
from pipeline.cli.backend import add_backend_arguments, backend_problems

DELAYS = "0,0.25,0.5,1,5"


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--turbulence", type=float, default=1.0, help="blood turbulence in [0, 1]")
    p.add_argument("--seed", type=int, default=0, help="world seed (trial k uses seed + k) and subject seed")
    p.add_argument("--jitter", type=float, default=0.0, help="one-way delay jitter, normal sd (s)")
    p.add_argument("--loss", type=float, default=0.0, help="datagram loss probability (feedback, video, commands)")
    p.add_argument("--outage", action="append", default=[], metavar="T:D",
                   help="link outage starting T s after the trial starts, lasting D s (repeatable)")
    p.add_argument("--recogniser", choices=("perfect", "live", "lstm"), default="perfect",
                   help="perfect: scripted true labels; live: scripted at the paper's live figures (70 %% "
                        "accuracy, sent at 49 %% of the surgeme); lstm: the learned frame-wise recogniser")
    p.add_argument("--recogniser-weights", type=Path, default=None,
                   help="with --recogniser lstm: weights file (default: the shipped ones)")
    p.add_argument("--cap", type=float, default=300.0, help="world seconds allowed per trial")
    p.add_argument("--transfers", type=int, default=6, help="rings to transfer (6: the FLS task; fewer: a short trial)")
    p.add_argument("--vision-latency", type=float, default=None,
                   help="fixed robot vision latency (s); default: each frame's measured compute time")
    p.add_argument("--truth-poses", action="store_true",
                   help="diagnosis only: the robot's vision replaced by the world's truth")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run in --out")


def _live_flags(p: argparse.ArgumentParser, *, what: str) -> None:
    """``--live`` and ``--rate``, shared by ``run loop`` and ``eval loop``; ``what`` names what runs live."""
    p.add_argument("--live", action="store_true",
                   help=f"run {what} as two processes over real loopback sockets through the impairing relay, "
                        "on the wall clock (ASAP only; default: one process, simulated link, virtual clock)")
    p.add_argument("--rate", type=float, default=0.5,
                   help="with --live: world seconds per wall second (1: real time; on 2 cores the robot's process "
                        "keeps up at 0.5, not at 1: see details.live.robot_lag in result.json)")


def _live_problems(args, modes: list[str]) -> list[str]:
    """What is wrong with ``--live``/``--rate`` for ``modes`` (empty when nothing, or not live)."""
    if not args.live:
        return []
    problems = []
    if any(mo != "asap" for mo in modes):
        problems.append("--live runs the ASAP mode only (teleoperation runs in one process)")
    if not args.rate > 0:
        problems.append(f"--rate must be > 0, got {args.rate}")
    return problems


def register_run(rsub: argparse._SubParsersAction) -> None:
    r = rsub.add_parser("loop", help="one trial of the full loop (ASAP or teleoperation) under delay",
                        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("--task", choices=("peg",), default="peg", help="the task (peg transfer)")
    r.add_argument("--mode", choices=("asap", "teleop"), default="asap", help="ASAP (surgemes) or teleoperation")
    r.add_argument("--delay", type=float, default=1.0, help="one-way delay each way (s)")
    r.add_argument("--trial", type=int, default=0, help="trial index (world seed = seed + trial; subject index)")
    r.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="write the video(s), kinematics and surgeme log of the trial to DIR")
    r.add_argument("--out", type=Path, default=Path("out/run_loop"), help="output folder (result.json, report.md)")
    _live_flags(r, what="the trial's two ends")
    _common(r)
    r.set_defaults(func=_run_loop)


def register_eval(esub: argparse._SubParsersAction) -> None:
    e = esub.add_parser("loop", help="the delay sweep: success and time, ASAP vs teleoperation, traffic",
                        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    e.add_argument("--delays", default=DELAYS, help="one-way delays (s), comma-separated")
    e.add_argument("--modes", default="asap,teleop", help="modes, comma-separated (asap, teleop)")
    e.add_argument("--trials", type=int, default=20, help="trials per mode and delay")
    e.add_argument("--workers", type=int, default=1, help="worker processes (each loads the vision models)")
    add_backend_arguments(e, what="trials")
    _live_flags(e, what="each trial (one after another, --workers 1, local backend: a live trial is two processes "
                        "already; not deterministic, the OS schedules them)")
    e.add_argument("--out", type=Path, default=Path("out/eval_loop"), help="output folder")
    e.add_argument("--resume", action="store_true",
                   help="go on with the sweep in --out (interrupted, or finished and now asked for more trials, "
                        "delays or modes): its finished trials are kept and only the rest run; refused when its "
                        "settings or code differ from this command's")
    e.add_argument("--merge", nargs="+", type=Path, default=None, metavar="DIR",
                   help="run no trials: combine sweeps (their trials.jsonl, or an interrupted one's finished "
                        "trials; the same settings but the seed, as sweep.json records them, no trial twice) into "
                        "one summary and "
                        "report in --out, e.g. an ASAP and a teleoperation sweep run apart")
    _common(e)
    e.set_defaults(func=_eval_loop)


def _config(args, mode: str, delay: float):
    from pipeline.loop.trial import LoopConfig

    outages = []
    for spec in args.outage:
        try:
            start, dur = (float(x) for x in spec.split(":"))
        except ValueError:
            raise ValueError(f"--outage {spec!r} must be START:DURATION in seconds") from None
        outages.append((start, dur))
    return LoopConfig(mode=mode, delay_s=delay, jitter_s=args.jitter, loss=args.loss, outages=tuple(outages),
                      turbulence=args.turbulence, cap_s=args.cap, recogniser=args.recogniser,
                      recogniser_weights=None if args.recogniser_weights is None else str(args.recogniser_weights),
                      vision_latency_s=args.vision_latency, transfers=args.transfers)


def _recogniser_weights_problems(args) -> list[str]:
    """The LSTM's weights are loaded only when a trial starts: check them before any work."""
    if args.recogniser != "lstm" or args.recogniser_weights is None:
        return []
    from pipeline.recognition.model import Recogniser

    try:
        Recogniser.load(args.recogniser_weights)
    except (OSError, ValueError) as exc:
        return [f"--recogniser-weights: {exc}"]
    return []


def invoked_command(fallback: str = "asap") -> str:
    """The command line as typed (``asap ...``) when this process is the ``asap`` command (its
    console script, ``python -m pipeline.cli`` or ``python -m pipeline.cli.main``), else
    ``fallback`` (a test calling ``main`` would otherwise record pytest's arguments)."""
    prog = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path()
    if "asap" in str(prog) or prog.parts[-3:] in (("pipeline", "cli", "__main__.py"), ("pipeline", "cli", "main.py")):
        return "asap " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    return fallback


# LoopConfig's and the link's field names, as the flags that set them
_FLAGS = (("delay_s", "--delay"), ("jitter_s", "--jitter"), ("loss", "--loss"), ("cap_s", "--cap"),
          ("turbulence", "--turbulence"), ("transfers", "--transfers"), ("vision_latency_s", "--vision-latency"),
          ("duplicate", "--duplicate"), ("stream_loss", "--stream-loss"))


def flag_names(msg: str, **renamed: str) -> str:
    """``msg`` with a config field name at its start said as the flag that sets it
    (``renamed`` overrides a field's flag, e.g. ``delay_s="--delays"`` for the sweep)."""
    for field_name, flag in _FLAGS:
        if msg.startswith(field_name + " "):
            return f"{renamed.get(field_name, flag)} ({field_name}){msg[len(field_name):]}"
    return msg


def _fail(prog: str, problems: list[str]) -> int:
    for msg in problems:
        print(f"{prog}: error: {flag_names(msg)}", file=sys.stderr)
    return 2


def _run_loop(args: argparse.Namespace) -> int:
    prog = "asap run loop"
    problems = []
    try:
        cfg = _config(args, args.mode, args.delay)
    except ValueError as exc:
        problems.append(str(exc))
    if args.trial < 0:
        problems.append(f"--trial must be >= 0, got {args.trial}")
    problems += _live_problems(args, [args.mode])
    if args.live and args.record is not None:
        problems.append("--record is not available with --live (record an in-process run of the same seed)")
    problems += _recogniser_weights_problems(args)
    bad = output_folder_problem(args.out, overwrite=args.overwrite, marker="result.json", what="loop run")
    if bad:
        problems.append(bad)
    if args.record is not None:
        bad = output_folder_problem(args.record, overwrite=args.overwrite,
                                    marker="surgemes.jsonl" if args.mode == "asap" else "kinematics.csv",
                                    what="loop recording")
        if bad:
            problems.append(bad.replace("--out", "--record"))
    if problems:
        return _fail(prog, problems)
    from tqdm import tqdm

    from common.files import atomic_write_json, atomic_write_text
    from pipeline.loop.live import LiveError
    from pipeline.loop.record import Recording
    from pipeline.loop.sweep import run_one
    from synthetic.gl import GLBackendError
    from vision.detector import WeightsError

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "result.json").unlink(missing_ok=True)
    recording = Recording(args.record, mode=args.mode) if args.record is not None else None
    bar = tqdm(total=round(args.cap), desc=f"{args.mode} {args.delay:g} s", unit="world s")

    def progress(t: float) -> None:
        n = min(int(t), bar.total)
        if n != bar.n:
            bar.n = n
            bar.refresh()

    try:
        result, art = run_one(cfg, seed=args.seed, trial=args.trial, perception="truth" if args.truth_poses else "vision",
                              on_frame=recording.on_remote_frame if recording else None, progress=progress,
                              display=recording.display if recording else None, want_artefacts=True,
                              live_rate=args.rate if args.live else None)
    except (WeightsError, GLBackendError, LiveError) as exc:
        bar.close()
        return _fail(prog, [str(exc)])
    bar.close()
    result["command"] = invoked_command()
    if recording is not None:
        recording.finish(result, art)
    details = result["details"]
    lines = [f"# {prog}", "", f"Command: `{result['command']}`", "",
             f"- mode {result['mode']}, delay {result['delay_s']:g} s each way, seed {result['seed']}, "
             f"subject {result['subject']}",
             f"- success: {'yes' if result['success'] else 'no'} ({result['seated']} of {args.transfers} rings on target poles)"
             + (f"; failure: {result['failure']}" if result["failure"] else ""),
             f"- completion time: {result['completion_time_s']:.1f} s" if result["completion_time_s"] is not None
             else "- completion time: none (not finished)",
             f"- traffic: up {result['bytes_per_s'][0]:.0f} B/s, down {result['bytes_per_s'][1]:.0f} B/s; one compressed "
             f"RGB-D frame {result['rgbd_frame_bytes']} B ({result['rgbd_frame_bytes'] * 30 / 1e6:.2f} MB/s at 30 fps)",
             f"- speed: {result['world_s'] / max(result['wall_s'], 1e-9):.2f}x real time"
             + (f" (live at rate {args.rate:g}; robot behind its schedule by up to "
                f"{details['live']['robot_lag']['max_s']:.2f} s)" if "live" in details else ""),
             "", "Details (full record in result.json):", "", "```json",
             json.dumps({k: v for k, v in details.items() if k not in ("link_up", "link_down", "replica_error_mm")},
                        indent=1, default=str), "```"]
    atomic_write_text(args.out / "report.md", "\n".join(lines) + "\n")
    atomic_write_json(args.out / "result.json", result)
    ct = result["completion_time_s"]
    print(f"{prog}: {result['mode']} at {result['delay_s']:g} s: {'success' if result['success'] else 'failure'} "
          f"({result['seated']}/{args.transfers}), completion {('%.1f s' % ct) if ct is not None else '-'}; "
          f"wrote {args.out}/result.json, report.md" + (f"; recording in {args.record}" if args.record else ""))
    return 0


def _eval_loop(args: argparse.Namespace) -> int:
    prog = "asap eval loop"
    if args.merge:
        return _merge_sweeps(prog, args)
    problems = []
    try:
        delays = [float(x) for x in args.delays.split(",") if x.strip()]
    except ValueError:
        delays = []
        problems.append(f"--delays {args.delays!r} must be comma-separated numbers of seconds")
    modes = [x.strip() for x in args.modes.split(",") if x.strip()]
    if any(mo not in ("asap", "teleop") for mo in modes) or not modes:
        problems.append(f"--modes {args.modes!r}: choose from asap, teleop")
    if not delays and not problems:
        problems.append("--delays is empty")
    if not 1 <= args.trials <= 1000:
        problems.append(f"--trials must be in 1..1000, got {args.trials}")
    if not 1 <= args.workers <= 64:
        problems.append(f"--workers must be in 1..64, got {args.workers}")
    problems += _recogniser_weights_problems(args)
    problems += backend_problems(args)
    problems += _live_problems(args, modes)
    if args.live and (args.workers != 1 or args.backend != "local"):
        problems.append("--live runs its trials one after another: use --workers 1 and --backend local")
    if args.resume and args.overwrite:
        problems.append("--resume keeps the sweep in --out and --overwrite replaces it: choose one")
    tasks, done, header, previous = [], {}, None, None
    perception = "truth" if args.truth_poses else "vision"
    live_rate = args.rate if args.live else None
    if not problems:
        try:
            from pipeline.loop import resume
            from pipeline.loop.sweep import sweep_tasks

            base = _config(args, modes[0], delays[0])
            tasks = sweep_tasks(base, modes=modes, delays=delays, trials=args.trials, seed=args.seed)
            header = resume.sweep_header(base, seed=args.seed, perception=perception, live_rate=live_rate,
                                  command=invoked_command(),
                                  plan={"delays": delays, "modes": modes, "trials": args.trials})
        except ValueError as exc:
            problems.append(flag_names(str(exc), delay_s="--delays"))
    lock = None
    if args.resume and header is not None:
        # held before its trials are read: a run ending meanwhile is not undone (no folder: said below)
        lock, busy = _hold_sweep(args.out) if args.out.is_dir() else (None, [])
        problems += busy
        if not busy:
            done, previous, more = resume.finished_trials(args.out, header, tasks)
            problems += more
    elif not args.resume:
        problems += _sweep_out_problems(args)
    if problems:
        return _fail(prog, problems)
    import platform

    from tqdm import tqdm

    from common.parallel import BackendUnavailable, TaskFailed
    from pipeline.loop.live import LiveError
    from pipeline.loop.sweep import run_sweep
    from synthetic.gl import GLBackendError
    from vision.detector import WeightsError

    import time

    from common.parallel import threads_per_task

    if lock is None:
        lock, busy = _hold_sweep(args.out)     # kept open (held) until this command returns
        if busy:
            return _fail(prog, busy)
    header = resume.begin(args.out, header, done, previous)
    partial = args.out / resume.PARTIAL_FILE
    todo = [t for t in tasks if resume.task_key(t[0], t[2]) not in done]
    fresh: list[dict] = []
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc="trials", unit="trial")

    threads = None if live_rate is not None else threads_per_task(args.backend, args.workers)
    run = resume.open_run(args.out, header, command=invoked_command(), threads_per_trial=threads)
    wall0, complete = time.perf_counter(), False

    def on_result(i: int, r: dict) -> None:
        with partial.open("a") as f:
            f.write(json.dumps(r, default=str) + "\n")
        fresh.append(r)
        resume.record_run(args.out, header, run, trials_run=len(fresh), wall_s=time.perf_counter() - wall0,
                          complete=False)
        bar.update(1)
        bar.set_postfix(last=f"{r['mode']} {r['delay_s']:g}s {'ok' if r['success'] else 'fail'}")

    try:
        run_sweep(todo, workers=args.workers, perception=perception, on_result=on_result, backend=args.backend,
                  ray_address=args.ray_address, live_rate=live_rate)
        complete = True
    except (WeightsError, GLBackendError, BackendUnavailable) as exc:
        return _fail(prog, [str(exc)])
    except (TaskFailed, LiveError) as exc:
        said = exc.with_traceback_text() if isinstance(exc, TaskFailed) else str(exc)
        print(f"{prog}: error: {said}\nthe trials that finished are in {partial} (no summary written; "
              "--resume goes on with them)", file=sys.stderr)
        return 1
    finally:
        bar.close()
        sweep_wall_s = resume.record_run(args.out, header, run, trials_run=len(fresh),
                                         wall_s=time.perf_counter() - wall0, complete=complete)
    by_key = {**done, **{resume.record_key(r): r for r in fresh}}
    results = [by_key[resume.task_key(cfg, trial)] for cfg, _, trial in tasks]
    import mujoco
    import torch

    meta = {"command": invoked_command(), "seed": args.seed, "trials": args.trials, "turbulence": args.turbulence,
            "recogniser": args.recogniser, "perception": resume.PERCEPTION_NAMES[perception],
            "live_rate": live_rate, "delays": delays, "modes": modes, "code": header["code"],
            "sweep_wall_s": sweep_wall_s, "runs": len(header["runs"]),
            "versions": {"python": platform.python_version(), "torch": torch.__version__, "mujoco": mujoco.__version__}}
    if done:
        meta["command"] += f" (kept {len(done)} trials finished by earlier runs: `{header['command']}`)"
    code = _write_sweep(prog, args.out, results, meta)
    partial.unlink(missing_ok=True)
    return code


def _hold_sweep(out: Path):
    """(the open lock file holding the sweep folder ``out``, or None; problems): refused while
    another run holds it."""
    from pipeline.loop import resume

    try:
        return resume.hold(out), []
    except BlockingIOError:
        return None, [f"--out {out}: another run of this sweep is using it (it holds {out / resume.LOCK_FILE}); "
                      "wait for it to end, or stop it"]
    except OSError as exc:
        return None, [f"--out {out}: cannot use it ({exc})"]


def _sweep_out_problems(args: argparse.Namespace) -> list[str]:
    from pipeline.loop.resume import LOCK_FILE, PARTIAL_FILE, SWEEP_FILE

    # an interrupted sweep leaves its finished trials (trials.partial.jsonl) and no summary
    bad = output_folder_problem(args.out, overwrite=args.overwrite, marker="summary.json", what="loop sweep",
                                is_ours=lambda d: any((d / f).exists() for f in ("summary.json", PARTIAL_FILE,
                                                                                 SWEEP_FILE, LOCK_FILE)))
    return [bad] if bad else []


_SAME_IN_A_MERGE = ("turbulence", "recogniser", "perception", "live_rate")


def _merge_sweeps(prog: str, args: argparse.Namespace) -> int:
    """``--merge``: one summary and report from sweeps' trials (no trial runs): finished ones,
    and interrupted ones (their finished trials), e.g. to report a sweep stopped part way."""
    from common.files import read_json
    from pipeline.loop import resume

    problems, results, metas, settings = [], [], [], []
    for d in args.merge:
        try:    # every trial setting (cap, vision latency, link...) where the sweep recorded them
            if (d / resume.SWEEP_FILE).is_file():
                settings.append((d, dict(read_json(d / resume.SWEEP_FILE)["settings"])))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            problems.append(f"--merge {d}: its {resume.SWEEP_FILE} is unreadable ({exc})")
        try:
            if not (d / "summary.json").is_file() and (d / resume.SWEEP_FILE).is_file():
                rows, meta = resume.interrupted(d)
                results += rows
                metas.append(meta)
                continue
            summary = read_json(d / "summary.json")
            lines = (d / "trials.jsonl").read_text().splitlines()
            results += [json.loads(line) for line in lines if line.strip()]
            metas.append(summary)
        except FileNotFoundError as exc:
            problems.append(f"--merge {d}: not a finished sweep (no {Path(exc.filename).name})")
        except (OSError, ValueError) as exc:
            problems.append(f"--merge {d}: {exc}")
    for key in _SAME_IN_A_MERGE:
        values = {str(mt.get(key)) for mt in metas}
        if len(values) > 1:
            problems.append(f"--merge: the sweeps differ in {key} ({', '.join(sorted(values))}): their cells "
                            "cannot share one report")
    problems += resume.settings_differences(settings, skip=("seed", *_SAME_IN_A_MERGE))  # those said above
    seen = set()
    for r in results:
        cell = (r.get("mode"), r.get("delay_s"), r.get("seed"))
        if cell in seen:
            problems.append(f"--merge: the {cell[0]} trial at {cell[1]:g} s with world seed {cell[2]} is in two "
                            "sweeps; merge sweeps of different trials")
            break
        seen.add(cell)
    problems += _sweep_out_problems(args)
    if problems:
        return _fail(prog, problems)
    args.out.mkdir(parents=True, exist_ok=True)
    first = metas[0]
    meta = {"command": invoked_command() + " (of: " + "; ".join(f"`{mt.get('command')}`" for mt in metas) + ")",
            "seed": sorted({mt.get("seed") for mt in metas}, key=str), "trials": sorted({mt.get("trials") for mt in metas}, key=str),
            **{k: first.get(k) for k in _SAME_IN_A_MERGE}, "versions": _merged_versions(metas),
            "delays": sorted({r["delay_s"] for r in results}), "modes": sorted({r["mode"] for r in results}),
            # which code made the trials: one fingerprint, or the merge spans several (said so)
            "codes": sorted({str(mt.get("code")) for mt in metas})}
    return _write_sweep(prog, args.out, results, meta)


def _merged_versions(metas: list[dict]) -> dict:
    """The stack's versions of merged sweeps: each package's version, or its versions joined by
    " / " where the sweeps ran on several (as ``codes`` names several fingerprints)."""
    names = sorted({k for mt in metas for k in mt.get("versions", {})})
    out = {}
    for k in names:
        seen = list(dict.fromkeys(str(mt.get("versions", {}).get(k, "?")) for mt in metas))
        out[k] = " / ".join(seen)
    return out


def _write_sweep(prog: str, out: Path, results: list[dict], meta: dict) -> int:
    """trials.jsonl, report.md, the figures and summary.json (written last) of a sweep's trials;
    a line per cell."""
    from common.files import atomic_write_json, atomic_write_text, json_safe
    from evaluation.loop_metrics import summarise, write_report

    atomic_write_text(out / "trials.jsonl", "".join(json.dumps(r, default=str) + "\n" for r in results))

    summary = summarise(results)
    summary.update({k: meta[k] for k in ("command", "seed", "trials", "turbulence", "recogniser", "perception", "versions")})
    summary["live_rate"] = meta.get("live_rate")       # None: in one process on the virtual clock
    for k in ("code", "sweep_wall_s", "runs", "codes"):  # a merge has codes and none of the others
        if k in meta:
            summary[k] = meta[k]
    write_report(out, summary, meta)
    atomic_write_json(out / "summary.json", json_safe(summary))    # a t-test of one trial: NaN -> null
    for e in summary["results"]:
        c = e["completion_time_s"]
        print(f"{prog}: {e['mode']:6s} {e['delay_s']:5g} s: success {e['success_rate']:.2f} "
              f"({e['success_ci95'][0]:.2f}-{e['success_ci95'][1]:.2f}), time "
              f"{('%.1f' % c['mean']) if c['mean'] is not None else '-'} s")
    print(f"{prog}: wrote {out}/summary.json, report.md, fig11_success.png, fig12_time.png")
    return 0
