"""The frame-wise surgeme recogniser: a causal LSTM over the operator's kinematics.

Input per frame (:func:`frame_inputs`): the 14 kinematic features of
:mod:`pipeline.recognition.kinematics` and their causal finite differences (this frame minus
the last, per tick: velocities), standardised with the training set's mean and deviation:
(T, 28) float32. One unidirectional LSTM layer (no look-ahead) and a linear head give a
distribution over 8 classes per frame: 0 (between surgemes) and the seven surgemes S1-S7.

Streaming (:class:`StreamingRecogniser`): one frame in, one distribution out, the LSTM state
carried between calls; the same numbers as running the whole sequence at once.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from common.files import first_line

N_CLASSES = 8
N_RAW = 14


def frame_inputs(x: np.ndarray) -> np.ndarray:
    """(T, 14) kinematics -> (T, 28) float32: the features and their causal differences
    (the first frame's difference is zero)."""
    x = np.asarray(x, np.float32)
    d = np.zeros_like(x)
    d[1:] = x[1:] - x[:-1]
    return np.concatenate([x, d], axis=1)


@dataclass(frozen=True)
class TrainConfig:
    hidden: int = 64
    epochs: int = 40
    window: int = 400          # frames per training window (8 s at 50 Hz)
    batch: int = 16
    lr: float = 3e-3
    seed: int = 0
    threads: int = 2
    steps_per_epoch: int | None = None   # None: one pass over the frames (frames / (window * batch))


def _module(n_in: int, hidden: int):
    import torch
    from torch import nn

    class FrameLSTM(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.lstm = nn.LSTM(n_in, hidden, batch_first=True)
            self.head = nn.Linear(hidden, N_CLASSES)

        def forward(self, x: torch.Tensor, state=None):
            h, state = self.lstm(x, state)
            return self.head(h), state

    return FrameLSTM()


class Recogniser:
    """A trained frame-wise recogniser (weights + input normalisation).

    Args:
        module: the torch module (``FrameLSTM``).
        mean, std: (28,) input normalisation.
        meta: provenance (config, data, seed, command, metrics).
    """

    def __init__(self, module, mean: np.ndarray, std: np.ndarray, meta: dict) -> None:
        self.module, self.mean, self.std, self.meta = module.eval(), np.asarray(mean, np.float32), np.asarray(std, np.float32), meta

    def _normalise(self, inputs: np.ndarray) -> np.ndarray:
        return (inputs - self.mean) / self.std

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(T, 14) kinematics of one trial -> (T, 8) float32 class probabilities, causal."""
        import torch

        with torch.no_grad():
            z = torch.from_numpy(self._normalise(frame_inputs(x))[None])
            logits, _ = self.module(z)
            return torch.softmax(logits[0], dim=-1).numpy()

    def stream(self) -> "StreamingRecogniser":
        return StreamingRecogniser(self)

    def save(self, path: Path) -> None:
        import io

        import torch

        from common.files import atomic_write_bytes

        buf = io.BytesIO()
        torch.save({"state": self.module.state_dict(), "mean": self.mean, "std": self.std, "meta": self.meta,
                    "hidden": self.module.lstm.hidden_size, "n_in": self.module.lstm.input_size}, buf)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> "Recogniser":
        import torch

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"recogniser weights {path} not found (train them with `asap train recogniser`)")
        try:
            ck = torch.load(path, map_location="cpu", weights_only=False)
            ck["state"], ck["n_in"], ck["hidden"]
        except Exception as exc:  # noqa: BLE001 - torch raises many kinds for a file that is not ours
            raise ValueError(f"{path} is not recogniser weights of ours ({type(exc).__name__}: {first_line(exc)}); "
                             "train them with `asap train recogniser`") from None
        module = _module(int(ck["n_in"]), int(ck["hidden"]))
        module.load_state_dict(ck["state"])
        return cls(module, ck["mean"], ck["std"], ck["meta"])


class StreamingRecogniser:
    """Frame-by-frame use of a :class:`Recogniser` (the operator side, live)."""

    def __init__(self, rec: Recogniser) -> None:
        self.rec = rec
        self._state = None
        self._last: np.ndarray | None = None

    def push(self, frame: np.ndarray) -> np.ndarray:
        """One (14,) kinematics frame -> (8,) probabilities."""
        import torch

        f = np.asarray(frame, np.float32)
        d = np.zeros_like(f) if self._last is None else f - self._last
        self._last = f
        z = self.rec._normalise(np.concatenate([f, d]))[None, None]
        with torch.no_grad():
            logits, self._state = self.rec.module(torch.from_numpy(z), self._state)
            return torch.softmax(logits[0, 0], dim=-1).numpy()


RETRAIN = ("all", "lstm", "dense")


def train(trials_x: list[np.ndarray], trials_y: list[np.ndarray], config: TrainConfig = TrainConfig(), *,
          progress=None, meta: dict | None = None, init: "Recogniser | None" = None,
          retrain: str = "all") -> Recogniser:
    """Train a recogniser on whole trials ((T_i, 14) kinematics, (T_i,) labels 0-7).

    Random windows of ``config.window`` frames (the LSTM starts each from a zero state, so it
    learns to recognise from any point of a trial, as it must after a reset), cross-entropy
    per frame with inverse-frequency class weights, Adam. Deterministic for a seed and thread
    count. ``progress``: optional callable(epoch, loss).

    Fine-tuning (transfer learning): ``init`` starts from a trained recogniser's weights and
    input normalisation (its hidden size wins over ``config.hidden``); ``retrain`` names what
    is updated: ``all``, ``lstm`` (the recurrent layer; the head frozen) or ``dense`` (the
    head only, the paper's "retrain the dense layers").
    """
    import torch
    from torch import nn

    if not trials_x or len(trials_x) != len(trials_y):
        raise ValueError(f"need matching, non-empty trial lists, got {len(trials_x)} and {len(trials_y)}")
    if retrain not in RETRAIN:
        raise ValueError(f"retrain must be one of {RETRAIN}, got {retrain!r}")
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    inputs = [frame_inputs(x) for x in trials_x]
    if init is None:
        cat = np.concatenate(inputs)
        mean, std = cat.mean(axis=0), cat.std(axis=0) + 1e-6
    else:
        mean, std = init.mean, init.std
    inputs = [((a - mean) / std).astype(np.float32) for a in inputs]
    labels = [np.asarray(y, np.int64) for y in trials_y]
    counts = np.bincount(np.concatenate(labels), minlength=N_CLASSES).astype(np.float64)
    weights = torch.tensor(np.where(counts > 0, counts.sum() / np.maximum(counts, 1) / N_CLASSES, 0.0), dtype=torch.float32)
    if init is None:
        module = _module(inputs[0].shape[1], config.hidden)
    else:
        module = _module(init.module.lstm.input_size, init.module.lstm.hidden_size)
        module.load_state_dict(init.module.state_dict())
    trainable = {"all": module, "lstm": module.lstm, "dense": module.head}[retrain if init is not None else "all"]
    for prm in module.parameters():
        prm.requires_grad_(False)
    for prm in trainable.parameters():
        prm.requires_grad_(True)
    opt = torch.optim.Adam([prm for prm in module.parameters() if prm.requires_grad], lr=config.lr)
    loss_fn = nn.CrossEntropyLoss(weight=weights)
    frames = sum(len(a) for a in inputs)
    steps = config.steps_per_epoch or max(1, frames // (config.window * config.batch))
    history = []
    t0 = time.perf_counter()
    for epoch in range(config.epochs):
        module.train()
        total = 0.0
        for _ in range(steps):
            xb, yb = [], []
            for _ in range(config.batch):
                i = int(rng.integers(len(inputs)))
                n = len(inputs[i])
                w = min(config.window, n)
                s = int(rng.integers(0, n - w + 1))
                xb.append(inputs[i][s:s + w])
                yb.append(labels[i][s:s + w])
            w = min(len(a) for a in xb)
            xt = torch.from_numpy(np.stack([a[:w] for a in xb]))
            yt = torch.from_numpy(np.stack([a[:w] for a in yb]))
            logits, _ = module(xt)
            loss = loss_fn(logits.reshape(-1, N_CLASSES), yt.reshape(-1))
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(module.parameters(), 1.0)
            opt.step()
            total += loss.item()
        history.append(total / steps)
        if progress is not None:
            progress(epoch + 1, history[-1])
    info = {"config": asdict(config), "loss": history, "train_s": time.perf_counter() - t0,
            "train_trials": len(inputs), "train_frames": int(frames),
            "fine_tuned": None if init is None else {"from": init.meta.get("command"), "retrain": retrain}, **(meta or {})}
    return Recogniser(module, mean, std, info)


def rule_baseline(x: np.ndarray, *, tick_s: float = 0.02, near_m: float = 0.03, vz_m_s: float = 0.01,
                  closed_rad: float = math.radians(10)) -> np.ndarray:
    """(T, 14) kinematics -> (T,) labels from gripper state and vertical velocity only (the
    issue's simple baseline; what the LSTM must beat by 10 points).

    The active arm is the faster one. Tools within ``near_m`` of each other: S5 if both jaws
    are closed, else S4. Active jaw open: S2 while descending, else S1. Active jaw closed:
    S3 rising, S7 descending, else S4 when the tools are closing in on each other, S6 otherwise.
    """
    x = np.asarray(x, float)
    p0, p1 = x[:, 0:3], x[:, 7:10]
    v0 = np.vstack([np.zeros((1, 3)), np.diff(p0, axis=0)]) / tick_s
    v1 = np.vstack([np.zeros((1, 3)), np.diff(p1, axis=0)]) / tick_s
    a1 = np.linalg.norm(v1, axis=1) > np.linalg.norm(v0, axis=1)
    v = np.where(a1[:, None], v1, v0)
    jaw_a = np.where(a1, x[:, 13], x[:, 6])
    dist = np.linalg.norm(p0 - p1, axis=1)
    closing = np.r_[0.0, np.diff(dist)] < 0
    both_closed = (x[:, 6] < closed_rad) & (x[:, 13] < closed_rad)
    out = np.where(jaw_a >= closed_rad, np.where(v[:, 2] < -vz_m_s, 2, 1),
                   np.where(v[:, 2] > vz_m_s, 3, np.where(v[:, 2] < -vz_m_s, 7, np.where(closing, 4, 6))))
    out = np.where(dist < near_m, np.where(both_closed, 5, 4), out)
    return out.astype(np.int8)
