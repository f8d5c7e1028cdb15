"""Transfer learning between tasks (the paper's Figures 7-8 and Table I).

A recogniser trained on the source task (the FLS peg transfer, ``--task peg``) is fine-tuned on
a share of a target task's recordings (until debridement exists, the unilateral peg transfer,
``--task peg-unilateral``: one tool picks and places, no hand-over; the proxy the issue allows)
and compared with a recogniser trained from scratch on the same share, for shares of 10 % to
70 % of the target training trials; fine-tuning retrains the dense head, the LSTM or all.
Every model gets the same number of optimiser steps, so a small share is not also a short
training. Scores on the target task's held-out subjects: frame accuracy and the loop's
sent-label accuracy (:mod:`evaluation.recognition_metrics`).

How different the tasks are (so that a transfer between near-identical tasks is not sold as
one): dynamic-time-warping distances between whole trials, within the source, within the
target and across, on the 14 kinematic features standardised with the pooled mean and
deviation and resampled to 2 Hz; the DTW cost is the Euclidean distance per frame pair, the
path sum divided by the path length.
"""

from __future__ import annotations

import time

import numpy as np

from evaluation import recognition_metrics as rm

DEFAULT_FRACTIONS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
MODES = ("scratch", "dense", "lstm", "all")


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    """DTW between (n, D) and (m, D) sequences: the cheapest monotone alignment's summed
    Euclidean frame distance divided by its length (n + m - 1 at most)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    n, m = cost.shape
    acc = np.full((n + 1, m + 1), np.inf)
    steps = np.zeros((n + 1, m + 1))
    acc[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            prev = ((acc[i - 1, j - 1], steps[i - 1, j - 1]), (acc[i - 1, j], steps[i - 1, j]), (acc[i, j - 1], steps[i, j - 1]))
            best = min(prev, key=lambda p: p[0])
            acc[i, j] = cost[i - 1, j - 1] + best[0]
            steps[i, j] = best[1] + 1
    return float(acc[n, m] / steps[n, m])


def task_distances(source, target, *, per_task: int = 8, hz: float = 2.0, seed: int = 0) -> dict:
    """Mean and sd of DTW distances within each task and across, on up to ``per_task`` trials each."""
    rng = np.random.default_rng(seed)
    pick = lambda trs: [trs[i] for i in sorted(rng.permutation(len(trs))[:per_task])]  # noqa: E731
    src, tgt = pick(list(source)), pick(list(target))
    pooled = np.concatenate([t.x for t in src + tgt])
    mean, std = pooled.mean(axis=0), pooled.std(axis=0) + 1e-9

    def resampled(tr):
        t = np.arange(tr.t[0], tr.t[-1], 1.0 / hz)
        return np.stack([np.interp(t, tr.t, (tr.x[:, d] - mean[d]) / std[d]) for d in range(tr.x.shape[1])], axis=1)

    rs, rt = [resampled(t) for t in src], [resampled(t) for t in tgt]
    within_s = [dtw_distance(rs[i], rs[j]) for i in range(len(rs)) for j in range(i + 1, len(rs))]
    within_t = [dtw_distance(rt[i], rt[j]) for i in range(len(rt)) for j in range(i + 1, len(rt))]
    across = [dtw_distance(a, b) for a in rs for b in rt]
    stat = lambda d: {"mean": float(np.mean(d)), "sd": float(np.std(d)), "pairs": len(d)} if d else None  # noqa: E731
    return {"within_source": stat(within_s), "within_target": stat(within_t), "across": stat(across),
            "trials": {"source": len(src), "target": len(tgt)}, "hz": hz}


def score(rec, trials) -> dict:
    """Frame accuracy and the send rule's sent-label accuracy / history fraction on ``trials``."""
    true, pred, _, scores = rm.recognise(rec, trials)
    s = rm.summarise(true, pred, scores)
    return {k: s[k] for k in ("frame_accuracy", "sent_label_accuracy", "history_fraction", "segments")}


def run(source_rec, target_train, target_eval, *, fractions=DEFAULT_FRACTIONS, modes=MODES, config, progress=None) -> dict:
    """The curve: per fraction of ``target_train`` trials (drawn with ``config.seed``) and per
    mode (scratch / fine-tune dense / lstm / all from ``source_rec``), the scores on
    ``target_eval``; also ``source_rec`` on ``target_eval`` with no target data."""
    from dataclasses import replace

    from pipeline.recognition.model import train

    rng = np.random.default_rng(config.seed)
    order = rng.permutation(len(target_train))
    counts = sorted({max(1, int(round(f * len(target_train)))) for f in fractions})
    total = len(counts) * len(modes)
    done = 0
    t0 = time.perf_counter()
    out = {"source_only": score(source_rec, target_eval), "curve": {m: [] for m in modes},
           "target_train_trials": len(target_train), "target_eval_trials": len(target_eval)}
    for n in counts:
        chosen = [target_train[i] for i in order[:n]]
        xs, ys = [t.x for t in chosen], [t.y for t in chosen]
        for mode in modes:
            t1 = time.perf_counter()
            if mode == "scratch":
                rec = train(xs, ys, config)
            else:
                rec = train(xs, ys, replace(config, hidden=source_rec.module.lstm.hidden_size), init=source_rec, retrain=mode)
            out["curve"][mode].append({"fraction": n / len(target_train), "trials": n, "train_s": time.perf_counter() - t1,
                                       **score(rec, target_eval)})
            done += 1
            if progress is not None:
                progress(done, total)
    out["run_s"] = time.perf_counter() - t0
    return out


def plot_curves(result: dict, path) -> None:
    """Target-task accuracy vs the fraction of target training data, per mode (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key, title in zip(axes, ("sent_label_accuracy", "frame_accuracy"), ("sent-label accuracy", "frame accuracy")):
        for mode, pts in result["curve"].items():
            label = "from scratch" if mode == "scratch" else f"fine-tune {mode}"
            ax.plot([p["fraction"] for p in pts], [p[key] for p in pts], marker="o", label=label,
                    ls="--" if mode == "scratch" else "-")
        ax.axhline(result["source_only"][key], color="grey", ls=":", lw=1, label="source model, no target data")
        ax.set_xlabel("fraction of target training trials")
        ax.set_ylabel(title)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report_lines(result: dict, command: str) -> list[str]:
    d = result["distances"]
    fmt = lambda s: "-" if s is None else f"{s['mean']:.2f} +- {s['sd']:.2f} ({s['pairs']} pairs)"  # noqa: E731
    lines = ["# asap eval task-transfer", "", f"Command: `{command}`", "",
             f"- source task {result['tasks']['source']!r}, target task {result['tasks']['target']!r}: "
             f"{result['target_train_trials']} target training trials, {result['target_eval_trials']} held-out target trials",
             f"- the source model on the target task, no target data: sent-label accuracy "
             f"{result['source_only']['sent_label_accuracy']:.3f}, frame accuracy {result['source_only']['frame_accuracy']:.3f}",
             f"- every model trained for {result['steps']} optimiser steps", "",
             "DTW distance between trials (standardised features, 2 Hz):", "",
             "| within source | within target | across tasks |", "|---|---|---|",
             f"| {fmt(d['within_source'])} | {fmt(d['within_target'])} | {fmt(d['across'])} |", "",
             "Sent-label accuracy on the target task's held-out subjects (frame accuracy in brackets):", "",
             "| target trials (fraction) | " + " | ".join(result["curve"]) + " |", "|---|" + "---|" * len(result["curve"])]
    modes = list(result["curve"])
    for i, pt in enumerate(result["curve"][modes[0]]):
        cells = " | ".join(f"{result['curve'][m][i]['sent_label_accuracy']:.3f} ({result['curve'][m][i]['frame_accuracy']:.3f})"
                           for m in modes)
        lines.append(f"| {pt['trials']} ({pt['fraction']:.2f}) | {cells} |")
    return lines + ["", "![transfer](task_transfer.png)"]
