"""``asap generate kinematics``, ``asap train recogniser``, ``asap eval recognition``: surgeme
recognition's command line (data from the operator simulator, the frame-wise LSTM, its score)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from common.files import output_folder_problem
from pipeline.cli.loop import _command, _fail

from pipeline.recognition.paths import DEFAULT_WEIGHTS


def register_generate(scenes) -> None:
    p = scenes.add_parser(
        "kinematics", help="labelled operator kinematics for surgeme recognition (replica only, no rendering)",
        description="Simulated subjects perform the FLS peg transfer in the replica world (no blood, "
        "no rendering, no robot); their two-arm master kinematics (14 features per frame at 50 Hz) "
        "are recorded with the surgeme label of every frame. Writes trials/*.npz and index.json (last).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--task", choices=("peg",), default="peg", help="the task performed")
    p.add_argument("--subjects", type=int, required=True, help="number of simulated subjects")
    p.add_argument("--trials", type=int, required=True, help="trials per subject")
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


def run_generate(args: argparse.Namespace) -> int:
    prog = "asap generate kinematics"
    problems = []
    if args.subjects < 1:
        problems.append(f"--subjects must be >= 1, got {args.subjects}")
    if args.trials < 1:
        problems.append(f"--trials must be >= 1, got {args.trials}")
    if not 10.0 <= args.cap <= 3600.0:
        problems.append(f"--cap must be in [10, 3600] s, got {args.cap}")
    if not 1 <= args.workers <= 64:
        problems.append(f"--workers must be in 1..64, got {args.workers}")
    if args.subjects * args.trials > 100_000:
        problems.append(f"--subjects x --trials = {args.subjects * args.trials} trials; at most 100000 per run")
    bad = output_folder_problem(args.out, overwrite=args.overwrite, marker="index.json", what="kinematics dataset")
    if bad:
        problems.append(bad)
    if problems:
        return _fail(prog, problems)
    import shutil

    from tqdm import tqdm

    from pipeline.recognition.kinematics import generate_dataset

    if args.overwrite and (args.out / "index.json").exists():
        shutil.rmtree(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    bar = tqdm(total=args.subjects * args.trials, desc="trials", unit="trial", disable=args.quiet)
    index = generate_dataset(args.out, subjects=args.subjects, trials=args.trials, split=args.split, seed=args.seed,
                             cap_s=args.cap, workers=args.workers, progress=lambda done, total: bar.update(1))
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

    meta = {"command": _command(), "data": [str(d) for d in args.data],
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

    from common.files import atomic_write_json, atomic_write_text
    from evaluation import recognition_metrics as rm
    from pipeline.recognition.model import rule_baseline

    overlap = sorted(set(rec.meta.get("subjects", [])) & {t.subject for t in trials})
    if overlap:
        print(f"{prog}: warning: {len(overlap)} subjects were also trained on: {overlap[:3]}...", file=sys.stderr)
    true, pred, base, scores = [], [], [], []
    t0 = time.perf_counter()
    for tr in trials:
        probs = rec.predict(tr.x)
        true.append(tr.y)
        pred.append(probs.argmax(axis=1))
        base.append(rule_baseline(tr.x))
        scores += rm.score_segments(tr.t, tr.segments, rm.send_events(probs))
    infer_ms = 1000 * (time.perf_counter() - t0) / max(sum(len(t.y) for t in trials), 1)
    summary = rm.summarise(true, pred, scores, baseline_pred=base)
    summary.update({"trials": len(trials), "subjects": len({t.subject for t in trials}), "weights": str(args.weights),
                    "data": str(args.data), "data_seed": indices[0].get("seed"), "split": indices[0].get("split"),
                    "inference_ms_per_frame_batch": infer_ms, "command": _command(),
                    "recogniser": {k: rec.meta.get(k) for k in ("command", "config", "train_s", "train_trials")}})
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.json").unlink(missing_ok=True)
    rm.plot_confusion(np.array(summary["confusion_sent"]), args.out / "confusion.png")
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
    atomic_write_text(args.out / "report.md", "\n".join(lines) + "\n\n![confusion](confusion.png)\n")
    atomic_write_json(args.out / "summary.json", summary)
    print(f"{prog}: sent-label accuracy {summary['sent_label_accuracy']:.3f}, history {summary['history_fraction']:.3f}, "
          f"latency {summary['send_latency_s'] or float('nan'):.2f} s, frame accuracy {summary['frame_accuracy']:.3f} "
          f"(baseline {summary['baseline_frame_accuracy']:.3f}); wrote {args.out}/summary.json")
    return 0


