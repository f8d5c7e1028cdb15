"""Continuing a sweep (``asap eval loop --resume``): what its folder holds, and whether a command may go on with it.

A sweep writes ``sweep.json`` when it starts: the settings every trial shares (the base
:class:`~pipeline.loop.trial.LoopConfig` less mode and delay, the seed, the perception, the live
rate), the fingerprint of the code and weights (:func:`common.fingerprint.code_fingerprint`) and
one entry per run of the command (its command line, trials finished, wall seconds; brought up to
date after each finished trial, so a run killed outright keeps them). Finished
trials go to ``trials.partial.jsonl`` as they end, and to ``trials.jsonl`` (with
``summary.json``) when the sweep completes. A resume keeps every finished trial that the new
command asks for and runs the rest, so an interrupted sweep loses no finished trial, and a
finished one can be extended (more trials, delays or modes) without rerunning what it has. It is
refused when the settings, the code or the stack's versions differ (the trials would not be
comparable), when the folder holds trials the command does not ask for (they would silently
leave the table), or while another run holds the folder (:func:`hold`). Each run's entry also
records the machine it ran on and the threads each trial had, which the numbers can depend on.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

from common.files import atomic_write_json, atomic_write_text, read_json
from common.fingerprint import code_fingerprint

SWEEP_FILE = "sweep.json"
PARTIAL_FILE = "trials.partial.jsonl"
FINISHED_FILE = "trials.jsonl"

# settings as the flags that set them (the rest have no flag: their field names are said)
_FLAG_OF = {"jitter_s": "--jitter", "loss": "--loss", "outages": "--outage", "turbulence": "--turbulence",
            "cap_s": "--cap", "recogniser": "--recogniser", "recogniser_weights": "--recogniser-weights",
            "vision_latency_s": "--vision-latency", "transfers": "--transfers", "seed": "--seed",
            "perception": "--truth-poses", "live_rate": "--live/--rate"}


def task_key(cfg, trial: int) -> tuple[str, float, int]:
    """A sweep task's identity: (mode, one-way delay s, trial index)."""
    return cfg.mode, float(cfg.delay_s), int(trial)


def record_key(record: dict) -> tuple[str, float, int]:
    return str(record["mode"]), float(record["delay_s"]), int(record["trial"])


PERCEPTION_NAMES = {"vision": "vision service", "truth": "ground truth (diagnosis)"}   # as summaries say them


def sweep_header(base, *, seed: int, perception: str, live_rate: float | None, command: str,
                 plan: dict | None = None) -> dict:
    """What ``sweep.json`` records when a sweep starts (``base``: any of its tasks' LoopConfig;
    ``plan``: the cells it was asked for, ``{"delays", "modes", "trials"}``, for the record)."""
    settings = asdict(base)
    for k in ("mode", "delay_s"):
        settings.pop(k)
    settings.update(seed=int(seed), perception=perception, live_rate=live_rate)
    # through JSON once, so that a tuple and the list it is read back as compare equal
    return {"command": command, "settings": json.loads(json.dumps(settings)), "code": code_fingerprint(),
            "plan": plan or {}, "versions": _versions(), "runs": []}


def _versions() -> dict:
    """The stack's versions as a sweep's summary records them (read from the installed
    packages' metadata: nothing is imported)."""
    import platform
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("torch", "mujoco", "numpy", "ultralytics", "onnxruntime", "opencv-python-headless"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "none"
    return out


def interrupted(folder: Path) -> tuple[list[dict], dict]:
    """(finished trial records, summary-like meta) of the interrupted sweep in ``folder`` (its
    ``sweep.json`` and ``trials.partial.jsonl``), for ``--merge`` to report what it has;
    FileNotFoundError when it is none, ValueError when a record is unreadable."""
    header = read_json(folder / SWEEP_FILE)
    path = folder / PARTIAL_FILE
    if not path.is_file():
        raise FileNotFoundError(2, "no trials.partial.jsonl", str(path))
    problems: list[str] = []
    rows = _records(path, problems)
    if problems:
        raise ValueError(problems[0].removeprefix("--resume: "))
    s, plan = header["settings"], header.get("plan") or {}
    planned = len(plan.get("delays", [])) * len(plan.get("modes", [])) * int(plan.get("trials", 0))
    meta = {"command": f"{header['command']} (interrupted: {len(rows)} of {planned or '?'} trials finished)",
            "seed": s["seed"], "trials": plan.get("trials"), "turbulence": s["turbulence"],
            "recogniser": s["recogniser"], "perception": PERCEPTION_NAMES.get(s["perception"], s["perception"]),
            "live_rate": s["live_rate"], "code": header.get("code"), "versions": header.get("versions", {})}
    return rows, meta


def _records(path: Path, problems: list[str]) -> list[dict]:
    """The trial records of a jsonl file; a torn last line (the process killed mid-write) is
    dropped, since that trial simply runs again; a bad line elsewhere is a problem."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    out = []
    for i, line in enumerate(lines):
        try:
            r = json.loads(line)
        except ValueError as exc:
            if i < len(lines) - 1:      # only the last line can be torn
                problems.append(f"--resume: {path} line {i + 1} is not a trial record ({exc})")
            continue
        try:
            record_key(r)
        except (KeyError, TypeError, ValueError) as exc:
            problems.append(f"--resume: {path} line {i + 1} is not a trial record (no or a bad {exc})")
            continue
        out.append(r)
    return out


def settings_differences(settings: list[tuple[Path, dict]], skip=("seed",)) -> list[str]:
    """Problems that forbid ``--merge`` from putting sweeps in one report: a trial setting of
    ``sweep.json`` (all but ``skip``) on which the (folder, settings) pairs differ. A setting that
    one sweep does not record (made before it existed) is not compared."""
    problems = []
    shared = set.intersection(*(set(s) for _, s in settings)) - set(skip) if settings else set()
    for k in sorted(shared):
        values = {json.dumps(s[k], sort_keys=True) for _, s in settings}
        if len(values) > 1:
            said = ", ".join(f"{d.name}: {s[k]!r}" for d, s in settings)
            problems.append(f"--merge: the sweeps differ in {_FLAG_OF.get(k, k)} ({said}): their cells cannot "
                            "share one report")
    return problems


def finished_trials(out: Path, header: dict, tasks) -> tuple[dict, dict | None, list[str]]:
    """(finished records by task key, the folder's ``sweep.json``, problems that forbid the resume)
    for continuing the sweep in ``out`` with a command of ``header`` over ``tasks`` ((cfg, seed, trial))."""
    problems: list[str] = []
    if not out.is_dir():
        return {}, None, [f"--resume: {out} does not exist: there is no sweep to go on with"]
    if not (out / SWEEP_FILE).is_file():
        return {}, None, [f"--resume: {out} holds no {SWEEP_FILE}: not a sweep, or one begun before sweeps "
                          "could be resumed (run it again in a new folder)"]
    try:
        old = read_json(out / SWEEP_FILE)
        old_settings, old_code = dict(old["settings"]), str(old["code"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return {}, None, [f"--resume: {out / SWEEP_FILE} is unreadable ({exc})"]
    new_settings = header["settings"]
    for k in sorted(set(old_settings) | set(new_settings)):
        if old_settings.get(k) != new_settings.get(k):
            problems.append(f"--resume: the sweep in {out} was run with {_FLAG_OF.get(k, k)} = "
                            f"{old_settings.get(k)!r}, this command asks for {new_settings.get(k)!r}")
    old_versions, new_versions = old.get("versions", {}), header.get("versions", {})
    for k in sorted(set(old_versions) & set(new_versions)):
        if old_versions[k] != new_versions[k]:
            problems.append(f"--resume: the sweep in {out} ran on {k} {old_versions[k]}, this one has "
                            f"{new_versions[k]}: its trials and new ones would not be comparable")
    if old_code != header["code"]:
        problems.append(f"--resume: the sweep in {out} ran on other code or weights (fingerprint {old_code}, this "
                        f"code {header['code']}): its trials and new ones would not be comparable; start a new sweep "
                        "in another folder")
    path = out / PARTIAL_FILE if (out / PARTIAL_FILE).is_file() else out / FINISHED_FILE
    records = _records(path, problems) if path.is_file() else []
    wanted = {task_key(cfg, trial) for cfg, _, trial in tasks}
    done: dict = {}
    for r in records:
        done.setdefault(record_key(r), r)
    extra = [k for k in done if k not in wanted]
    if extra:
        mode, delay, trial = extra[0]
        problems.append(f"--resume: {out} holds {len(extra)} finished trial(s) this command does not ask for (e.g. "
                        f"{mode} at {delay:g} s, trial {trial}): ask for them too (--delays, --modes, --trials)")
    return done, old, problems


def begin(out: Path, header: dict, done: dict, previous: dict | None) -> dict:
    """Make ``out`` an interrupted sweep holding ``done`` (its finished records), ready for new ones
    to be appended to ``trials.partial.jsonl``; the header to keep (the earlier runs carried over).
    Written in an order that loses nothing if it is itself interrupted: the records first."""
    if previous:     # the command that began the sweep stays its name; this one joins its runs
        header = dict(header, command=previous.get("command", header["command"]), runs=list(previous.get("runs", [])))
    atomic_write_text(out / PARTIAL_FILE, "".join(json.dumps(r, default=str) + "\n" for r in done.values()))
    for name in ("summary.json", FINISHED_FILE, "report.md", "fig11_success.png", "fig12_time.png"):
        (out / name).unlink(missing_ok=True)          # nothing left that looks complete
    atomic_write_json(out / SWEEP_FILE, header)
    return header


def open_run(out: Path, header: dict, *, command: str, threads_per_trial: int | None = None) -> dict:
    """Add this run of the command to ``sweep.json`` (no trial run yet, not complete); its entry,
    for :func:`record_run` to bring up to date."""
    run = {"command": command, "trials_run": 0, "wall_s": 0.0, "complete": False, "machine": _machine(),
           "threads_per_trial": threads_per_trial}
    header["runs"].append(run)
    atomic_write_json(out / SWEEP_FILE, header)
    return run


def record_run(out: Path, header: dict, run: dict, *, trials_run: int, wall_s: float, complete: bool) -> float:
    """Bring this run's entry (:func:`open_run`) in ``sweep.json`` up to date; the wall seconds of
    all the sweep's runs so far. Called after every finished trial, so that a run killed outright
    (a lost session: no ``finally`` runs) still leaves its time up to its last finished trial."""
    run.update(trials_run=int(trials_run), wall_s=round(float(wall_s), 1), complete=bool(complete))
    atomic_write_json(out / SWEEP_FILE, header)
    return sum(r["wall_s"] for r in header["runs"])


def _machine() -> dict:
    """The CPU a run's trials ran on (its model and cores), from /proc/cpuinfo where there is one."""
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count()}


LOCK_FILE = ".sweep.lock"


def hold(out: Path):
    """Hold ``out`` for this run (an exclusive lock on its ``.sweep.lock``, released when the
    returned file is closed or collected, or the process ends, however it ends); the open lock
    file, to be kept while the run lasts. Raises BlockingIOError when
    another run holds it: two runs in one folder would run the same trials and lose each
    other's entries in ``sweep.json``."""
    import fcntl

    out.mkdir(parents=True, exist_ok=True)
    f = (out / LOCK_FILE).open("a")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise
    return f
