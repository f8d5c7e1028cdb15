"""Surgeme classification across robots from FFT features (the paper's Table VIII, Figures 9-10).

Two robots perform the same kind of peg transfers: the source (the peg world's tool, ``robot:
tool``) and a target whose kinematics really differ (``robot: arm6``,
:mod:`pipeline.recognition.arm6`). Classifiers (random forest, SVM, MLP) read the FFT
magnitude features of :mod:`pipeline.recognition.fft_features`, segment-wise (one per true
surgeme) and frame-wise (the causal 1 s window ending at each frame).

When the two training folders are realisations of the same recordings (same trial seeds: the
target replayed from the source), no master motion may appear on both robots in training: the
training subjects are split in two by subject (sorted names), the first half's trials taken on
the source robot, the second half's on the target robot. Evaluation subjects come from the
held-out style range.

Rows of the result:
- ``source->source``: trained on the source pool, tested on the source robot's eval trials;
- ``target->target``: trained on the whole target pool, tested on the target's eval trials;
- the transfer curve: trained on the source pool plus ``ratio x |source pool|`` trials drawn
  (seeded) from the target pool, tested on the target's eval trials; ratio 0 is "no target data".
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.recognition.fft_features import CLASSIFIERS, frame_features, make_classifier, segment_features

DEFAULT_RATIOS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 1.0)


def _features(trials, mode: str, stride: int) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = [], []
    for tr in trials:
        f, y = segment_features(tr.x, tr.t, tr.segments) if mode == "segment" else frame_features(tr.x, tr.y, stride=stride)
        xs.append(f)
        ys.append(y)
    return np.concatenate(xs), np.concatenate(ys)


def split_pools(source_train, target_train) -> tuple[list, list, str]:
    """(source pool, target pool, how): disjoint subjects when both lists replay the same trials."""
    same = {t.name for t in source_train} == {t.name for t in target_train}
    if not same:
        return list(source_train), list(target_train), "independent recordings: all of each"
    subjects = sorted({t.subject for t in source_train})
    first = set(subjects[:len(subjects) // 2])
    src = [t for t in source_train if t.subject in first]
    tgt = [t for t in target_train if t.subject not in first]
    return src, tgt, (f"same recordings on both robots: subjects split by name, {len(first)} on the source robot, "
                      f"{len(subjects) - len(first)} on the target robot")


def _fit_score(name: str, seed: int, train: tuple, test: tuple) -> float:
    clf = make_classifier(name, seed)
    clf.fit(*train)
    return float((clf.predict(test[0]) == test[1]).mean())


def run(source_train, target_train, source_eval, target_eval, *, ratios=DEFAULT_RATIOS, classifiers=CLASSIFIERS,
        seed: int = 0, frame_stride: int = 25, progress=None) -> dict:
    """The whole experiment; lists of :class:`pipeline.recognition.kinematics.LoadedTrial`.

    ``progress``: optional callable(done, total) per fitted classifier. Returns a JSON-able dict
    (accuracies as fractions 0-1, counts, timings).
    """
    src_pool, tgt_pool, how = split_pools(source_train, target_train)
    if not src_pool or not tgt_pool:
        raise ValueError(f"need training trials on both robots ({len(src_pool)} source, {len(tgt_pool)} target; {how})")
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(tgt_pool))
    counts = sorted({min(len(tgt_pool), int(round(r * len(src_pool)))) for r in ratios})
    modes = ("segment", "frame")
    total = len(modes) * len(classifiers) * (2 + len(counts))
    done = 0
    t0 = time.perf_counter()
    out = {"pools": {"how": how, "source_trials": len(src_pool), "target_trials": len(tgt_pool),
                     "source_eval_trials": len(source_eval), "target_eval_trials": len(target_eval)},
           "seed": int(seed), "frame_stride": int(frame_stride), "classifiers": list(classifiers), "modes": {}}
    for mode in modes:
        feats = {key: _features(trs, mode, frame_stride) for key, trs in
                 (("src_eval", source_eval), ("tgt_eval", target_eval))}
        src_tr = _features(src_pool, mode, frame_stride)
        tgt_each = [_features([t], mode, frame_stride) for t in tgt_pool]
        res = {"samples": {"source_train": int(len(src_tr[1])), "source_eval": int(len(feats["src_eval"][1])),
                           "target_eval": int(len(feats["tgt_eval"][1]))}, "source->source": {}, "target->target": {},
               "curve": {name: [] for name in classifiers}}
        all_tgt = (np.concatenate([a for a, _ in tgt_each]), np.concatenate([b for _, b in tgt_each]))
        for name in classifiers:
            res["source->source"][name] = _fit_score(name, seed, src_tr, feats["src_eval"])
            res["target->target"][name] = _fit_score(name, seed, all_tgt, feats["tgt_eval"])
            done += 2
            if progress is not None:
                progress(done, total)
            for n in counts:
                chosen = [tgt_each[i] for i in order[:n]]
                x = np.concatenate([src_tr[0]] + [a for a, _ in chosen])
                y = np.concatenate([src_tr[1]] + [b for _, b in chosen])
                res["curve"][name].append({"ratio": n / len(src_pool), "target_trials": n,
                                           "accuracy": _fit_score(name, seed, (x, y), feats["tgt_eval"])})
                done += 1
                if progress is not None:
                    progress(done, total)
        out["modes"][mode] = res
    out["run_s"] = time.perf_counter() - t0
    return out


def plot_curves(result: dict, path) -> None:
    """Accuracy on the target robot vs the ratio of target to source training data (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = list(result["modes"])
    fig, axes = plt.subplots(1, len(modes), figsize=(5.0 * len(modes), 3.8), squeeze=False)
    for ax, mode in zip(axes[0], modes):
        res = result["modes"][mode]
        for name, pts in res["curve"].items():
            line, = ax.plot([p["ratio"] for p in pts], [p["accuracy"] for p in pts], marker="o", label=name.upper())
            ax.axhline(res["target->target"][name], color=line.get_color(), ls=":", lw=1)
        ax.set_xlabel("target / source training trials")
        ax.set_ylabel("accuracy on the target robot")
        ax.set_title(f"{mode}-wise (dotted: target data only)")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report_lines(result: dict, command: str) -> list[str]:
    p = result["pools"]
    lines = ["# asap eval cross-robot", "", f"Command: `{command}`", "",
             f"- training pools: {p['how']}; {p['source_trials']} source trials, {p['target_trials']} target trials",
             f"- evaluation: {p['source_eval_trials']} source-robot and {p['target_eval_trials']} target-robot trials "
             "of held-out subjects", f"- seed {result['seed']}; frame-wise every {result['frame_stride']} frames", ""]
    for mode, res in result["modes"].items():
        names = list(res["source->source"])
        lines += [f"## {mode}-wise ({res['samples']['source_train']} source training samples, "
                  f"{res['samples']['target_eval']} target test samples)", "",
                  "| trained on -> tested on | " + " | ".join(n.upper() for n in names) + " |",
                  "|---|" + "---|" * len(names),
                  "| source -> source | " + " | ".join(f"{res['source->source'][n]:.3f}" for n in names) + " |",
                  "| target -> target | " + " | ".join(f"{res['target->target'][n]:.3f}" for n in names) + " |"]
        for i, pt in enumerate(res["curve"][names[0]]):
            accs = " | ".join(f"{res['curve'][n][i]['accuracy']:.3f}" for n in names)
            lines.append(f"| source + {pt['target_trials']} target trials (ratio {pt['ratio']:.2f}) -> target | {accs} |")
        lines.append("")
    return lines + ["![transfer](cross_robot.png)"]
