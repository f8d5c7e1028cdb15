"""Surgeme recognition scored as the loop uses it: what is sent, how early, how often right.

The send rule is the operator station's (:class:`pipeline.operator.recognition.SurgemeSender`):
a label is sent once it has been the most probable surgeme at or above its tau
(``SURGEME_THRESHOLDS``) for ``LEARNED_SEND_HOLD`` consecutive frames (5: 0.1 s at 50 Hz; a
one-frame flicker at a surgeme's boundary is not a send), and it differs from the last label sent. Per true surgeme
segment ``[start, end)``:

- the **sent label** is the first label sent inside it, or, when none is, the label sent last
  before it if that send came after the previous segment's start and names this surgeme (an
  anticipation: history 0); otherwise the segment is **unsent**;
- **history fraction** (the paper's S_i^r / S_i): (send time - start) / (end - start);
- **send latency**: send time - start (s).

``sent_label_accuracy`` counts unsent segments as wrong (the robot did nothing useful).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.link.messages import SURGEME_THRESHOLDS, SurgemeLabel
from pipeline.operator.recognition import LEARNED_SEND_HOLD

N_CLASSES = 8


def taus() -> np.ndarray:
    """(8,) the send threshold per class (class 0, "none", is never sent: inf)."""
    out = np.full(N_CLASSES, np.inf)
    for label, tau in SURGEME_THRESHOLDS.items():
        out[int(label)] = tau
    return out


def send_events(probs: np.ndarray, *, tau: np.ndarray | None = None, hold: int = LEARNED_SEND_HOLD) -> list[tuple[int, int, float]]:
    """(frame, label, confidence) of every send for one trial's (T, 8) probabilities: a label is
    sent at the ``hold``-th consecutive frame in which it is the most probable at or above its
    tau, if it differs from the last label sent (``hold`` = 1: the first crossing)."""
    tau = taus() if tau is None else np.asarray(tau, float)
    p = np.asarray(probs, float)
    best = p.argmax(axis=1)
    conf = p[np.arange(len(p)), best]
    ok = conf >= tau[best]
    sends, last, run = [], None, 0
    for i in range(len(p)):
        run = (run + 1 if i and ok[i - 1] and best[i] == best[i - 1] else 1) if ok[i] else 0
        c = int(best[i])
        if run == hold and c != last:
            sends.append((int(i), c, float(conf[i])))
            last = c
    return sends


@dataclass
class SegmentScore:
    label: int
    start: float
    end: float
    sent: int           # the sent label (0: unsent)
    history: float      # fraction of the segment seen at the send (1.0 if unsent)
    latency_s: float    # send time - start (the segment's duration if unsent)


def score_segments(t: np.ndarray, segments: np.ndarray, sends: list[tuple[int, int, float]]) -> list[SegmentScore]:
    """Per true segment ((S, 4): label, arm, start s, end s) what was sent for it and when."""
    t = np.asarray(t, float)
    times = [(t[f], c) for f, c, _ in sends]
    out = []
    prev_start = -np.inf
    for label, _, start, end in np.asarray(segments, float):
        label, dur = int(label), max(end - start, 1e-9)
        inside = [(ts, c) for ts, c in times if start <= ts < end]
        before = [(ts, c) for ts, c in times if ts < start]
        if inside:
            ts, c = inside[0]
            out.append(SegmentScore(label, start, end, c, (ts - start) / dur, ts - start))
        elif before and before[-1][1] == label and before[-1][0] >= prev_start:
            out.append(SegmentScore(label, start, end, label, 0.0, 0.0))
        else:
            out.append(SegmentScore(label, start, end, 0, 1.0, dur))
        prev_start = start
    return out


def recognise(rec, trials, *, baseline=None) -> tuple[list, list, list, list]:
    """Run ``rec`` (``predict``: (T, 14) -> (T, 8)) over each trial (``x``, ``y``, ``t``,
    ``segments``) and apply the send rule: (true labels, predicted labels, ``baseline(x)``
    labels (empty without one), per-segment :class:`SegmentScore`), the arguments of
    :func:`summarise`."""
    true, pred, base, scores = [], [], [], []
    for tr in trials:
        probs = rec.predict(tr.x)
        true.append(tr.y)
        pred.append(probs.argmax(axis=1))
        if baseline is not None:
            base.append(baseline(tr.x))
        scores += score_segments(tr.t, tr.segments, send_events(probs))
    return true, pred, base, scores


def summarise(frame_true: list[np.ndarray], frame_pred: list[np.ndarray], scores: list[SegmentScore],
              baseline_pred: list[np.ndarray] | None = None) -> dict:
    """Frame accuracy, sent-label accuracy, history fraction, latency, per surgeme and overall."""
    yt, yp = np.concatenate(frame_true), np.concatenate(frame_pred)
    sent = np.array([s.sent for s in scores])
    truth = np.array([s.label for s in scores])
    right = sent == truth
    was_sent = sent > 0
    per = {}
    for lab in SurgemeLabel:
        k = truth == int(lab)
        if k.any():
            per[lab.short] = {"segments": int(k.sum()), "sent_label_accuracy": float(right[k].mean()),
                              "history_fraction": float(np.mean([s.history for s, kk in zip(scores, k) if kk and s.sent])) if (k & was_sent).any() else None,
                              "frame_accuracy": float((yp[yt == int(lab)] == int(lab)).mean()) if (yt == int(lab)).any() else None}
    conf = np.zeros((N_CLASSES, N_CLASSES), int)      # rows: truth 1-7; columns: sent (0 unsent)
    for s in scores:
        conf[s.label, s.sent] += 1
    out = {"frames": int(len(yt)), "segments": len(scores), "frame_accuracy": float((yt == yp).mean()),
           "sent_label_accuracy": float(right.mean()) if len(scores) else 0.0,
           "sent_fraction": float(was_sent.mean()) if len(scores) else 0.0,
           "accuracy_of_sent": float(right[was_sent].mean()) if was_sent.any() else 0.0,
           "history_fraction": float(np.mean([s.history for s in scores if s.sent])) if was_sent.any() else 1.0,
           "send_latency_s": float(np.mean([s.latency_s for s in scores if s.sent])) if was_sent.any() else None,
           "per_surgeme": per, "confusion_sent": conf.tolist()}
    if baseline_pred is not None:
        yb = np.concatenate(baseline_pred)
        out["baseline_frame_accuracy"] = float((yt == yb).mean())
    return out


def plot_confusion(conf: np.ndarray, path) -> None:
    """The truth x sent-label matrix (row-normalised) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = np.asarray(conf, float)[1:]
    norm = c / np.maximum(c.sum(axis=1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    im = ax.imshow(norm, vmin=0, vmax=1, cmap="viridis")
    ax.set_xticks(range(N_CLASSES), ["unsent"] + [f"S{i}" for i in range(1, 8)], rotation=45)
    ax.set_yticks(range(7), [f"S{i}" for i in range(1, 8)])
    ax.set_xlabel("sent label")
    ax.set_ylabel("true surgeme")
    for i in range(norm.shape[0]):
        for j in range(norm.shape[1]):
            if c[i, j]:
                ax.text(j, i, int(c[i, j]), ha="center", va="center", color="w" if norm[i, j] < 0.6 else "k", fontsize=7)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
