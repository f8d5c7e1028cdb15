"""Labelled operator kinematics: the recogniser's data, recorded in the replica alone.

One trial: a simulated subject (:mod:`pipeline.operator.subjects`) performs the FLS peg
transfer in a replica world (no blood, no rendering, no robot, no link: the operator's own
side), and its master is sampled at 50 Hz with the label of the surgeme being performed.

Per frame, 14 features (float32), per arm k = 0, 1 in this order:
``x, y, z`` of the jaw pivot (m, robot base frame), the shaft's orientation as a rotation
vector ``rx, ry, rz`` (rad; the shaft at ``azimuth`` about the base z, tilted down by the
tool's elevation), and the jaw half-angle (rad). That is the peg world's tool (``robot:
tool`` in the index); :mod:`pipeline.recognition.arm6` replays a dataset on a second robot
(``robot: arm6``) whose 14 columns mean the same things in its own terms. Labels: the surgeme
(1-7, ``SurgemeLabel``) or 0 between surgemes.

On disk (``write_dataset``): ``trials/NNNNN.npz`` (``t`` (T,) float64 s, ``x`` (T, 14)
float32, ``y`` (T,) int8, ``subject`` JSON, ``seed``), and ``index.json`` (format, features,
labels, per trial: file, subject, split, seed, frames, duration, completed), written last: a
folder without ``index.json`` is not a dataset.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.files import atomic_write_json
from pipeline.operator.subjects import Subject, draw_subject

FORMAT = "asap-kinematics/1"
FEATURES = tuple(f"{n}{k}" for k in (0, 1) for n in ("x", "y", "z", "rx", "ry", "rz", "jaw"))
TICK_S = 0.02


@dataclass
class KinematicsTrial:
    """One recorded trial (shapes: T frames)."""

    t: np.ndarray              # (T,) float64, s
    x: np.ndarray              # (T, 14) float32, see FEATURES
    y: np.ndarray              # (T,) int8, surgeme label (0: none)
    subject: Subject
    seed: int
    completed: bool            # the subject finished the six transfers within the cap
    segments: list = field(default_factory=list)   # (label, arm, start s, end s)


def shaft_rotvec(azimuth: np.ndarray, elevation: float) -> np.ndarray:
    """(N, 3) rotation vectors of tool shafts at ``azimuth`` (N,) rad, tilted by ``elevation``
    rad: the rotation R_z(azimuth) R_y(elevation)."""
    from scipy.spatial.transform import Rotation

    az = np.asarray(azimuth, float)
    return Rotation.from_euler("ZY", np.column_stack([az, np.full(len(az), elevation)])).as_rotvec()


def features_of(rows: list[tuple], elevation: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``HumanOperator.kinematics`` rows -> (t (T,), x (T, 14) float32, y (T,) int8)."""
    a = np.asarray(rows, float)
    t = a[:, 0]
    cols = []
    for k in (0, 1):
        o = 1 + 5 * k
        cols += [a[:, o:o + 3], shaft_rotvec(a[:, o + 3], elevation), a[:, o + 4:o + 5]]
    return t, np.concatenate(cols, axis=1).astype(np.float32), a[:, -1].astype(np.int8)


TASKS = ("peg", "peg-unilateral")


def record_trial(seed: int, subject: Subject, *, cap_s: float = 300.0, task: str = "peg") -> KinematicsTrial:
    """``subject`` performs the peg transfer in a replica world laid out from ``seed``.

    ``task``: ``peg`` (the FLS transfer, handed over mid-air: S1-S7) or ``peg-unilateral`` (the
    one-arm variant: the picking tool carries the ring to the pole, S1-S3 then S6-S7), the
    second task of the transfer-learning experiment.
    """
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    from pipeline.operator.human import HumanOperator
    from pipeline.operator.replica import Replica
    from pipeline.operator.scene import scene_of_world
    from synthetic.peg_world import LEFT_POLES, RIGHT_POLES

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x4B696E65]))     # "Kine"
    replica = Replica(seed=int(seed))
    w = replica.world
    left_start = bool(rng.random() < 0.5)
    if not left_start:
        w.reset(int(seed), turbulence=0.0, source=RIGHT_POLES)
    human = HumanOperator(subject, rng, RIGHT_POLES if left_start else LEFT_POLES, handover=task == "peg")
    human.see(scene_of_world(w), 0.0)
    human.start(tuple(t.azimuth for t in w._tools))
    now = 0.0
    while not human.done and now < cap_s:
        now = round(now + TICK_S, 10)
        replica.step(TICK_S)
        human.see(scene_of_world(w), now)
        human.tick(now)
        for k in (0, 1):
            tip, az, jaw = human.command(k)
            replica.command(k, tip, az, jaw)
    w.close()
    t, x, y = features_of(human.kinematics, w.world.limits.elevation)
    segs = [(int(s.label), int(s.arm), float(s.start), float(now if s.end is None else s.end)) for s in human.segments]
    return KinematicsTrial(t=t, x=x, y=y, subject=subject, seed=int(seed), completed=bool(human.done), segments=segs)


class KinematicsDatasetError(RuntimeError):
    """A kinematics folder is missing, incomplete or not ours; the message says which."""


def trial_seed(seed: int, split: str, subject: int, trial: int) -> int:
    """The replica layout seed of one trial (distinct per split, subject and trial)."""
    ss = np.random.SeedSequence([int(seed), ("train", "eval").index(split), int(subject), int(trial), 0x4B545331])
    return int(ss.generate_state(1)[0] & 0x7FFFFFFF)


def write_trial(folder: Path, name: str, trial: KinematicsTrial) -> None:
    """``folder/trials/name.npz`` (written under a temporary name, then renamed)."""
    save_npz(Path(folder) / "trials" / f"{name}.npz", t=trial.t, x=trial.x, y=trial.y, seed=np.int64(trial.seed),
             subject=np.array(json.dumps(trial.subject.to_dict())),
             segments=np.array(trial.segments, dtype=np.float64).reshape(-1, 4))


def write_index(folder: Path, entries: list[dict], meta: dict) -> None:
    atomic_write_json(Path(folder) / "index.json", {"format": FORMAT, "features": list(FEATURES),
                                                     "labels": {"0": "none", **{str(int(k)): k.name for k in _labels()}},
                                                     "tick_s": TICK_S, **meta, "trials": entries})


def _labels():
    from pipeline.link.messages import SurgemeLabel

    return list(SurgemeLabel)


@dataclass
class LoadedTrial:
    name: str
    subject: str
    split: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    segments: np.ndarray      # (S, 4): label, arm, start s, end s


def load_index(folder: Path) -> dict:
    """The ``index.json`` of a kinematics folder (format checked, trial files not read).

    Raises:
        KinematicsDatasetError: no ``index.json`` (absent or incomplete) or another format.
    """
    folder = Path(folder)
    path = folder / "index.json"
    if not path.is_file():
        raise KinematicsDatasetError(f"{folder} has no index.json: not a kinematics dataset (or its run did not finish)")
    try:
        index = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise KinematicsDatasetError(f"{path} is not readable JSON: {exc}") from None
    if index.get("format") != FORMAT:
        raise KinematicsDatasetError(f"{path}: format {index.get('format')!r}, expected {FORMAT!r}")
    return index


def load_dataset(folder: Path) -> tuple[dict, list[LoadedTrial]]:
    """(index, trials) of a kinematics folder written by ``asap generate kinematics``.

    Raises:
        KinematicsDatasetError: no ``index.json`` (absent or incomplete), another format, or a
            trial file missing or malformed.
    """
    folder = Path(folder)
    index = load_index(folder)
    trials = []
    for e in index.get("trials", []):
        f = folder / e["file"]
        try:
            with np.load(f) as z:
                x, y, t, segs = z["x"], z["y"], z["t"], z["segments"]
        except (OSError, KeyError, ValueError) as exc:
            raise KinematicsDatasetError(f"{f}: cannot read trial ({exc})") from None
        if x.ndim != 2 or x.shape[1] != len(FEATURES) or len(y) != len(x) or len(t) != len(x):
            raise KinematicsDatasetError(f"{f}: shapes x {x.shape}, y {y.shape}, t {t.shape} do not match the format")
        trials.append(LoadedTrial(name=Path(e["file"]).stem, subject=e["subject"], split=e["split"], t=t, x=x, y=y,
                                  segments=segs))
    if not trials:
        raise KinematicsDatasetError(f"{folder / 'index.json'} lists no trials")
    return index, trials


def map_jobs(fn, jobs: list, *, workers: int = 1, progress=None) -> list:
    """``[fn(job) for job in jobs]`` in order, in ``workers`` spawned processes when > 1;
    ``progress(done, total)`` after each job."""
    out: list = []
    if workers <= 1:
        results = map(fn, jobs)
    else:
        import multiprocessing as mp

        pool = mp.get_context("spawn").Pool(workers)
        results = pool.imap(fn, jobs)
    try:
        for r in results:
            out.append(r)
            if progress is not None:
                progress(len(out), len(jobs))
    finally:
        if workers > 1:
            pool.terminate()
            pool.join()
    return out


def save_npz(path: Path, **fields) -> None:
    """``fields`` into the compressed ``path`` (.npz), written under a temporary name, then renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez_compressed(tmp, **fields)
    tmp.replace(path)


def _record_and_write(job: tuple) -> dict:
    out, seed, split, s, k, cap_s, robot, task = job
    subject = draw_subject(seed, s, split)
    ts = trial_seed(seed, split, s, k)
    trial = record_trial(ts, subject, cap_s=cap_s, task=task)
    if robot == "arm6":
        from pipeline.recognition.arm6 import realise

        trial.x = realise(trial.x, TICK_S)
    name = f"{split}-s{s:02d}-t{k:03d}"
    write_trial(out, name, trial)
    return {"file": f"trials/{name}.npz", "subject": subject.name, "subject_index": s, "split": split, "seed": ts,
            "frames": int(len(trial.t)), "duration_s": float(trial.t[-1]) if len(trial.t) else 0.0,
            "completed": trial.completed}


def generate_dataset(out: Path, *, subjects: int, trials: int, split: str, seed: int, cap_s: float = 300.0,
                     workers: int = 1, progress=None, robot: str = "tool", task: str = "peg") -> dict:
    """Record ``trials`` trials of each of ``subjects`` subjects of ``split``; returns the index.

    ``robot``: ``tool`` (the master's own kinematics) or ``arm6`` (the same trials replayed on
    the second robot, :func:`pipeline.recognition.arm6.realise`); ``task``: see :func:`record_trial`.

    Trial files are written as they finish; ``index.json`` last (the folder is a dataset only
    once it exists). Every trial depends only on (seed, split, subject, trial): ``workers``
    processes give the same files. ``progress``: optional callable(done, total) per trial.
    """
    if robot not in ("tool", "arm6"):
        raise ValueError(f"robot must be 'tool' or 'arm6', got {robot!r}")
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    jobs = [(Path(out), int(seed), split, s, k, float(cap_s), robot, task) for s in range(subjects) for k in range(trials)]
    entries = map_jobs(_record_and_write, jobs, workers=workers, progress=progress)
    meta = {"task": task, "robot": robot, "seed": int(seed), "split": split, "subjects": int(subjects),
            "trials_per_subject": int(trials), "cap_s": float(cap_s)}
    write_index(out, entries, meta)
    return {**meta, "trials": entries}
