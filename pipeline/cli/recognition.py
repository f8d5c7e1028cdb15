"""``asap generate kinematics``, ``asap train recogniser``, ``asap eval recognition``: surgeme
recognition's command line (data from the operator simulator, the frame-wise LSTM, its score)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.files import output_folder_problem
from pipeline.cli.loop import _fail, invoked_command

from pipeline.recognition.paths import DEFAULT_WEIGHTS


def register_generate(scenes) -> None:
    p = scenes.add_parser(
        "kinematics", help="labelled operator kinematics for surgeme recognition (replica only, no rendering)",
        description="Simulated subjects perform the FLS peg transfer in the replica world (no blood, "
        "no rendering, no robot); their two-arm master kinematics (14 features per frame at 50 Hz) "
        "are recorded with the surgeme label of every frame. Writes trials/*.npz and index.json (last).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", choices=("peg", "peg-unilateral"), default="peg",
                   help="peg: the FLS transfer with its mid-air hand-over (S1-S7); peg-unilateral: one tool picks "
                   "and places (S1-S3, S6-S7), the second task of transfer learning")
    p.add_argument("--subjects", type=int, help="number of simulated subjects (required unless --from)")
    p.add_argument("--trials", type=int, help="trials per subject (required unless --from)")
    p.add_argument("--robot", choices=("tool", "arm6"), default="tool",
                   help="tool: the peg world's instrument (the operator's master); arm6: the same master "
                   "paths replayed on a second robot, two 6-DOF serial arms with their own IK and limits")
    p.add_argument("--from", dest="source", type=Path, metavar="DIR",
                   help="with --robot arm6: replay this existing tool dataset instead of recording anew")
    p.add_argument("--split", choices=("train", "eval"), default="train",
                   help="subject style range (eval subjects are disjoint from train subjects)")
    p.add_argument("--seed", type=int, default=0, help="seed of the subjects and layouts")
    p.add_argument("--cap", type=float, default=300.0, help="seconds of task time before a trial is cut")
    p.add_argument("--out", type=Path, required=True, help="output folder (empty or absent)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (the output does not depend on it)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier kinematics dataset in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_generate)


def register_train(models) -> None:
    p = models.add_parser(
        "recogniser", help="frame-wise LSTM surgeme recogniser (torch)",
        description="Train the causal frame-wise LSTM on `asap generate kinematics` data, from scratch, "
        "on the CPU. Writes FILE (weights, input normalisation and provenance: data, seed, command).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", type=Path, required=True, nargs="+", help="kinematics folder(s) to train on")
    p.add_argument("--out", type=Path, required=True, help="weights file to write (.pt)")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--install", action="store_true", help="also copy the weights to the shipped default")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_train)


def register_eval(eval_sub) -> None:
    p = eval_sub.add_parser(
        "recognition", help="surgeme recognition: sent-label accuracy, history fraction, send latency",
        description="Run the recogniser over held-out kinematics, apply the send rule (first crossing "
        "of tau) and score every true surgeme: sent-label accuracy, history fraction, send latency, "
        "frame accuracy, the rule baseline (gripper state + vertical velocity). Writes summary.json, "
        "report.md and confusion.png.", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="kinematics folder (held-out subjects)")
    p.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS, help="recogniser weights")
    p.add_argument("--out", type=Path, required=True, help="report folder")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier report in --out")
    p.set_defaults(func=run_eval)


def register_eval_cross_robot(eval_sub) -> None:
    p = eval_sub.add_parser(
        "cross-robot", help="surgeme classification across robots: FFT features, random forest / SVM / MLP",
        description="Classify surgemes from the FFT magnitude features of the kinematics (segment-wise and "
        "frame-wise) with a random forest, an SVM and an MLP (scikit-learn): trained and tested on each robot, "
        "and trained on the source robot plus a growing share of target-robot trials, tested on the target "
        "robot (held-out subjects). Writes summary.json, report.md and cross_robot.png.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--source-train", type=Path, required=True, help="source robot (tool) training kinematics")
    p.add_argument("--target-train", type=Path, required=True,
                   help="target robot (arm6) training kinematics (e.g. `asap generate kinematics --robot arm6 --from ...`)")
    p.add_argument("--source-eval", type=Path, required=True, help="source robot kinematics of held-out subjects")
    p.add_argument("--target-eval", type=Path, required=True, help="target robot kinematics of held-out subjects")
    p.add_argument("--ratios", default=",".join(str(r) for r in (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0)),
                   help="target / source training-trial ratios of the transfer curve, comma-separated")
    p.add_argument("--classifiers", default="rf,svm,mlp", help="comma-separated: rf, svm, mlp")
    p.add_argument("--frame-stride", type=int, default=25,
                   help="frame-wise samples every this many frames (5 makes the SVM fits hours on 2 cores)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="report folder")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier report in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_eval_cross_robot)


def register_eval_task_transfer(eval_sub) -> None:
    p = eval_sub.add_parser(
        "task-transfer", help="surgeme recognition transferred between tasks: fine-tune vs from scratch",
        description="Fine-tune the source task's recogniser (dense head, LSTM or all) on 10-70 %% of a target "
        "task's training trials and compare with training from scratch on the same share (same optimiser "
        "steps), scored on the target task's held-out subjects; and DTW distances within and across the tasks. "
        "Writes summary.json, report.md and task_transfer.png.", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--source", type=Path, required=True, help="source task kinematics (for the task distances)")
    p.add_argument("--source-weights", type=Path, default=DEFAULT_WEIGHTS,
                   help="the source task's recogniser (default: the shipped one, trained on the peg transfer)")
    p.add_argument("--target-train", type=Path, required=True,
                   help="target task training kinematics (e.g. `asap generate kinematics --task peg-unilateral`)")
    p.add_argument("--target-eval", type=Path, required=True, help="target task kinematics of held-out subjects")
    p.add_argument("--fractions", default="0.1,0.2,0.3,0.4,0.5,0.6,0.7",
                   help="shares of the target training trials, comma-separated, in (0, 1]")
    p.add_argument("--modes", default="scratch,dense,lstm,all", help="comma-separated: scratch, dense, lstm, all")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--steps-per-epoch", type=int, default=8, help="optimiser steps per epoch (the same for every model)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, required=True, help="report folder")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier report in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run_eval_task_transfer)


def run_generate(args: argparse.Namespace) -> int:
    prog = "asap generate kinematics"
    problems = []
    if args.source is not None:
        if args.robot != "arm6":
            problems.append("--from replays a recorded dataset on another robot: give --robot arm6")
        if args.subjects is not None or args.trials is not None:
            problems.append("--from takes its subjects and trials from the source; leave out --subjects/--trials")
    else:
        if args.subjects is None or args.subjects < 1:
            problems.append(f"--subjects must be >= 1, got {args.subjects} (required unless --from)")
        if args.trials is None or args.trials < 1:
            problems.append(f"--trials must be >= 1, got {args.trials} (required unless --from)")
    if not 10.0 <= args.cap <= 3600.0:
        problems.append(f"--cap must be in [10, 3600] s, got {args.cap}")
    if not 1 <= args.workers <= 64:
        problems.append(f"--workers must be in 1..64, got {args.workers}")
    if args.source is None and not problems and args.subjects * args.trials > 100_000:
        problems.append(f"--subjects x --trials = {args.subjects * args.trials} trials; at most 100000 per run")
    bad = output_folder_problem(args.out, overwrite=args.overwrite, marker="index.json", what="kinematics dataset")
    if bad:
        problems.append(bad)
    if problems:
        return _fail(prog, problems)
    import shutil

    from tqdm import tqdm

    from pipeline.recognition.kinematics import generate_dataset

    if args.source is not None:
        from pipeline.recognition.kinematics import KinematicsDatasetError, load_index

        try:
            source_index = load_index(args.source)
        except KinematicsDatasetError as exc:
            return _fail(prog, [f"--from: {exc}"])
        if source_index.get("robot", "tool") != "tool":
            return _fail(prog, [f"--from {args.source} holds {source_index['robot']!r} kinematics; replay a tool dataset"])
        if args.source.resolve() == args.out.resolve():
            return _fail(prog, ["--from and --out are the same folder"])
        total = len(source_index["trials"])
    else:
        total = args.subjects * args.trials
    if args.overwrite and (args.out / "index.json").exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=total, desc="trials", unit="trial", disable=args.quiet)
    tick = lambda done, total: bar.update(1)  # noqa: E731
    if args.source is not None:
        from pipeline.recognition.arm6 import realise_dataset

        try:
            index = realise_dataset(args.source, args.out, workers=args.workers, progress=tick)
        except KinematicsDatasetError as exc:
            return _fail(prog, [f"--from: {exc}"])
    else:
        index = generate_dataset(args.out, subjects=args.subjects, trials=args.trials, split=args.split,
                                 seed=args.seed, cap_s=args.cap, workers=args.workers, progress=tick, robot=args.robot,
                                 task=args.task)
    bar.close()
    frames = sum(e["frames"] for e in index["trials"])
    done = sum(e["completed"] for e in index["trials"])
    print(f"{prog}: {len(index['trials'])} trials ({done} completed within {args.cap:.0f} s), {frames} frames; "
          f"wrote {args.out}/index.json")
    return 0


def _load(prog: str, folders: list[Path]):
    from pipeline.recognition.kinematics import KinematicsDatasetError, load_dataset

    trials, indices = [], []
    for f in folders:
        try:
            index, tr = load_dataset(f)
        except KinematicsDatasetError as exc:
            _fail(prog, [str(exc)])
            return None, None
        indices.append(index)
        trials += tr
    return indices, trials


def _number_list(flag: str, text: str, ok, allowed: str) -> tuple[list[float], list[str]]:
    """``text`` as comma-separated numbers each passing ``ok``; (numbers, problems)."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or not all(ok(v) for v in values):
        return values, [f"{flag} must be comma-separated numbers in {allowed}, got {text!r}"]
    return values, []


def _name_list(flag: str, text: str, allowed: tuple) -> tuple[list[str], list[str]]:
    """``text`` as comma-separated names from ``allowed``; (names, problems)."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    unknown = [v for v in names if v not in allowed]
    if not names or unknown:
        return names, [f"{flag}: unknown {unknown or 'none given'}; choose from {', '.join(allowed)}"]
    return names, []


def _load_each(prog: str, args: argparse.Namespace, keys: tuple) -> dict | None:
    """{key: (index, trials)} of the kinematics folder in each ``args.<key>``; None (reported) if one fails."""
    data = {}
    for key in keys:
        indices, trials = _load(prog, [getattr(args, key)])
        if trials is None:
            return None
        data[key] = (indices[0], trials)
    return data


def _progress_bar(desc: str, unit: str, quiet: bool):
    """(tqdm bar, progress(done, total) callable that moves it)."""
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit=unit, disable=quiet)

    def tick(done, total):
        bar.total = total
        bar.update(done - bar.n)

    return bar, tick


def _write_report(out: Path, summary: dict, report: str, plot) -> None:
    """``out``/: the figures (``plot(out)``), report.md, and summary.json last (the folder's
    marker: a report without it is not finished)."""
    from common.files import atomic_write_json, atomic_write_text

    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").unlink(missing_ok=True)
    plot(out)
    atomic_write_text(out / "report.md", report)
    atomic_write_json(out / "summary.json", summary)


def run_train(args: argparse.Namespace) -> int:
    prog = "asap train recogniser"
    problems = []
    if args.epochs < 1:
        problems.append(f"--epochs must be >= 1, got {args.epochs}")
    if not 4 <= args.hidden <= 1024:
        problems.append(f"--hidden must be in [4, 1024], got {args.hidden}")
    if args.out.is_dir():
        problems.append(f"--out {args.out} is a folder; give a weights file name (.pt)")
    if problems:
        return _fail(prog, problems)
    indices, trials = _load(prog, args.data)
    if trials is None:
        return 2
    if any(i.get("split") == "eval" for i in indices):
        print(f"{prog}: warning: training on eval-split subjects (held-out style range)", file=sys.stderr)
    import shutil

    from tqdm import tqdm

    from pipeline.recognition.model import TrainConfig, train

    cfg = TrainConfig(epochs=args.epochs, hidden=args.hidden, seed=args.seed, threads=args.threads)
    bar = tqdm(total=cfg.epochs, desc="epochs", unit="epoch", disable=args.quiet)

    def progress(epoch, loss):
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.3f}")

    meta = {"command": invoked_command(), "data": [str(d) for d in args.data],
            "data_seeds": [i.get("seed") for i in indices], "subjects": sorted({t.subject for t in trials})}
    rec = train([t.x for t in trials], [t.y for t in trials], cfg, progress=progress, meta=meta)
    bar.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rec.save(args.out)
    if args.install:
        DEFAULT_WEIGHTS.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(args.out, DEFAULT_WEIGHTS)
    print(f"{prog}: {len(trials)} trials, {rec.meta['train_frames']} frames, {cfg.epochs} epochs in "
          f"{rec.meta['train_s']:.0f} s, final loss {rec.meta['loss'][-1]:.3f}; wrote {args.out}"
          + (f" and {DEFAULT_WEIGHTS}" if args.install else ""))
    return 0


def run_eval(args: argparse.Namespace) -> int:
    prog = "asap eval recognition"
    bad = output_folder_problem(args.out, overwrite=args.overwrite, marker="summary.json", what="recognition report")
    if bad:
        return _fail(prog, [bad])
    from pipeline.recognition.model import Recogniser

    try:
        rec = Recogniser.load(args.weights)
    except (OSError, ValueError) as exc:
        return _fail(prog, [f"--weights: {exc}"])
    indices, trials = _load(prog, [args.data])
    if trials is None:
        return 2
    import time

    import numpy as np

    from evaluation import recognition_metrics as rm
    from pipeline.recognition.model import rule_baseline

    overlap = sorted(set(rec.meta.get("subjects", [])) & {t.subject for t in trials})
    if overlap:
        print(f"{prog}: warning: {len(overlap)} subjects were also trained on: {overlap[:3]}...", file=sys.stderr)
    t0 = time.perf_counter()
    true, pred, base, scores = rm.recognise(rec, trials, baseline=rule_baseline)
    infer_ms = 1000 * (time.perf_counter() - t0) / max(sum(len(t.y) for t in trials), 1)
    summary = rm.summarise(true, pred, scores, baseline_pred=base)
    summary.update({"trials": len(trials), "subjects": len({t.subject for t in trials}), "weights": str(args.weights),
                    "data": str(args.data), "data_seed": indices[0].get("seed"), "split": indices[0].get("split"),
                    "inference_ms_per_frame_batch": infer_ms, "command": invoked_command(),
                    "recogniser": {k: rec.meta.get(k) for k in ("command", "config", "train_s", "train_trials")}})
    lines = ["# asap eval recognition", "", f"Command: `{summary['command']}`", "",
             f"- {summary['trials']} trials of {summary['subjects']} subjects ({summary['split']} split, "
             f"seed {summary['data_seed']}), {summary['segments']} surgemes, {summary['frames']} frames",
             f"- sent-label accuracy {summary['sent_label_accuracy']:.3f} (unsent count as wrong; "
             f"{summary['sent_fraction']:.3f} of surgemes sent, {summary['accuracy_of_sent']:.3f} of those right)",
             f"- history fraction at the send {summary['history_fraction']:.3f}; send latency "
             f"{summary['send_latency_s'] if summary['send_latency_s'] is None else round(summary['send_latency_s'], 3)} s",
             f"- frame accuracy {summary['frame_accuracy']:.3f}; rule baseline (gripper + vertical velocity) "
             f"{summary['baseline_frame_accuracy']:.3f}",
             f"- inference {infer_ms:.3f} ms per frame (whole trials at once)", "",
             "| surgeme | segments | sent-label accuracy | history fraction | frame accuracy |", "|---|---|---|---|---|"]
    for k, v in summary["per_surgeme"].items():
        hf = "-" if v["history_fraction"] is None else f"{v['history_fraction']:.2f}"
        fa = "-" if v["frame_accuracy"] is None else f"{v['frame_accuracy']:.3f}"
        lines.append(f"| {k} | {v['segments']} | {v['sent_label_accuracy']:.3f} | {hf} | {fa} |")
    _write_report(args.out, summary, "\n".join(lines) + "\n\n![confusion](confusion.png)\n",
                  lambda out: rm.plot_confusion(np.array(summary["confusion_sent"]), out / "confusion.png"))
    print(f"{prog}: sent-label accuracy {summary['sent_label_accuracy']:.3f}, history {summary['history_fraction']:.3f}, "
          f"latency {summary['send_latency_s'] or float('nan'):.2f} s, frame accuracy {summary['frame_accuracy']:.3f} "
          f"(baseline {summary['baseline_frame_accuracy']:.3f}); wrote {args.out}/summary.json")
    return 0




def run_eval_cross_robot(args: argparse.Namespace) -> int:
    prog = "asap eval cross-robot"
    from pipeline.recognition.fft_features import CLASSIFIERS

    ratios, problems = _number_list("--ratios", args.ratios, lambda r: 0.0 <= r <= 10.0, "[0, 10]")
    classifiers, bad_names = _name_list("--classifiers", args.classifiers, CLASSIFIERS)
    problems += bad_names
    if not 1 <= args.frame_stride <= 1000:
        problems.append(f"--frame-stride must be in 1..1000, got {args.frame_stride}")
    bad = output_folder_problem(args.out, overwrite=args.overwrite, marker="summary.json", what="cross-robot report")
    if bad:
        problems.append(bad)
    if problems:
        return _fail(prog, problems)
    data = _load_each(prog, args, ("source_train", "target_train", "source_eval", "target_eval"))
    if data is None:
        return 2
    want = {"source_train": "tool", "source_eval": "tool", "target_train": "arm6", "target_eval": "arm6"}
    wrong = [f"--{k.replace('_', '-')} {getattr(args, k)} holds {data[k][0].get('robot', 'tool')!r} kinematics, expected {r!r}"
             for k, r in want.items() if data[k][0].get("robot", "tool") != r]
    if wrong:
        return _fail(prog, wrong)
    shared = {t.subject for t in data["source_train"][1]} & {t.subject for t in data["target_eval"][1]}
    if shared:
        return _fail(prog, [f"{len(shared)} evaluation subjects are also training subjects: {sorted(shared)[:3]}"])
    from evaluation import cross_robot

    bar, tick = _progress_bar("classifiers", "fit", args.quiet)
    try:
        result = cross_robot.run(data["source_train"][1], data["target_train"][1], data["source_eval"][1],
                                 data["target_eval"][1], ratios=ratios, classifiers=classifiers, seed=args.seed,
                                 frame_stride=args.frame_stride, progress=tick)
    except ValueError as exc:
        bar.close()
        return _fail(prog, [str(exc)])
    bar.close()
    result.update({"command": invoked_command(), "data": {k: str(getattr(args, k)) for k in want}})
    _write_report(args.out, result, "\n".join(cross_robot.report_lines(result, result["command"])) + "\n",
                  lambda out: cross_robot.plot_curves(result, out / "cross_robot.png"))
    seg = result["modes"]["segment"]
    best = max(seg["source->source"], key=seg["source->source"].get)
    curve = " ".join(f"{p['ratio']:.2f}:{p['accuracy']:.3f}" for p in seg["curve"][best])
    print(f"{prog}: segment-wise {best.upper()} source->source {seg['source->source'][best]:.3f}, target->target "
          f"{seg['target->target'][best]:.3f}, source + target ratio -> target {curve}; wrote {args.out}/summary.json")
    return 0


def run_eval_task_transfer(args: argparse.Namespace) -> int:
    prog = "asap eval task-transfer"
    from evaluation import task_transfer

    fractions, problems = _number_list("--fractions", args.fractions, lambda f: 0.0 < f <= 1.0, "(0, 1]")
    modes, bad_names = _name_list("--modes", args.modes, task_transfer.MODES)
    problems += bad_names
    if args.epochs < 1 or args.steps_per_epoch < 1:
        problems.append(f"--epochs and --steps-per-epoch must be >= 1, got {args.epochs} and {args.steps_per_epoch}")
    bad = output_folder_problem(args.out, overwrite=args.overwrite, marker="summary.json", what="task-transfer report")
    if bad:
        problems.append(bad)
    if problems:
        return _fail(prog, problems)
    from pipeline.recognition.model import Recogniser, TrainConfig

    try:
        source_rec = Recogniser.load(args.source_weights)
    except (OSError, ValueError) as exc:
        return _fail(prog, [f"--source-weights: {exc}"])
    data = _load_each(prog, args, ("source", "target_train", "target_eval"))
    if data is None:
        return 2
    tasks = {k: data[k][0].get("task", "peg") for k in data}
    if tasks["target_train"] != tasks["target_eval"]:
        return _fail(prog, [f"--target-train is task {tasks['target_train']!r} but --target-eval is {tasks['target_eval']!r}"])
    if tasks["source"] == tasks["target_train"]:
        print(f"{prog}: warning: source and target are the same task ({tasks['source']!r})", file=sys.stderr)
    shared = {t.subject for t in data["target_train"][1]} & {t.subject for t in data["target_eval"][1]}
    if shared:
        return _fail(prog, [f"{len(shared)} target evaluation subjects are also target training subjects"])
    config = TrainConfig(epochs=args.epochs, steps_per_epoch=args.steps_per_epoch, seed=args.seed, threads=args.threads)
    bar, tick = _progress_bar("models", "model", args.quiet)
    result = task_transfer.run(source_rec, data["target_train"][1], data["target_eval"][1], fractions=fractions,
                               modes=modes, config=config, progress=tick)
    bar.close()
    result["distances"] = task_transfer.task_distances(data["source"][1], data["target_train"][1], seed=args.seed)
    result.update({"tasks": {"source": tasks["source"], "target": tasks["target_train"]}, "command": invoked_command(),
                   "steps": args.epochs * args.steps_per_epoch, "seed": args.seed,
                   "source_weights": str(args.source_weights),
                   "data": {k: str(getattr(args, k)) for k in ("source", "target_train", "target_eval")}})
    _write_report(args.out, result, "\n".join(task_transfer.report_lines(result, result["command"])) + "\n",
                  lambda out: task_transfer.plot_curves(result, out / "task_transfer.png"))
    first = {m: pts[0]["sent_label_accuracy"] for m, pts in result["curve"].items()}
    print(f"{prog}: at {result['curve'][modes[0]][0]['fraction']:.2f} of the target data, sent-label accuracy "
          + ", ".join(f"{m} {a:.3f}" for m, a in first.items()) + f"; wrote {args.out}/summary.json")
    return 0
