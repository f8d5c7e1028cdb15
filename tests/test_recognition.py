"""Surgeme recognition: recorded kinematics, the frame-wise LSTM, the send rule and its scores."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evaluation import recognition_metrics as rm
from pipeline.cli.main import main
from pipeline.operator.subjects import draw_subject
from pipeline.recognition.kinematics import FEATURES, load_dataset, record_trial, shaft_rotvec
from pipeline.recognition.model import Recogniser, TrainConfig, frame_inputs, rule_baseline, train


def test_shaft_rotvec_is_the_tools_rotation():
    from scipy.spatial.transform import Rotation

    az, el = np.array([0.3, 2.0, -2.9]), math.radians(60)
    R = Rotation.from_rotvec(shaft_rotvec(az, el)).as_matrix()
    for a, Rk in zip(az, R):
        ca, sa, ce, se = math.cos(a), math.sin(a), math.cos(el), math.sin(el)
        want = np.array([[ca * ce, -sa, ca * se], [sa * ce, ca, sa * se], [-se, 0.0, ce]])
        assert np.allclose(Rk, want, atol=1e-9)


def test_a_recorded_trial_is_deterministic_and_labelled_frame_by_frame():
    subject = draw_subject(0, 0, "train")
    a = record_trial(11, subject, cap_s=8.0)
    b = record_trial(11, subject, cap_s=8.0)
    assert a.x.shape == (len(a.t), len(FEATURES)) == (400, 14) and a.x.dtype == np.float32
    assert np.array_equal(a.x, b.x) and np.array_equal(a.y, b.y)
    assert set(np.unique(a.y)) <= set(range(8)) and (a.y > 0).mean() > 0.8
    assert not a.completed
    for label, _, start, end in a.segments:        # every frame inside a segment carries its label
        inside = (a.t > start + 1e-6) & (a.t < end - 1e-6)
        assert np.all(a.y[inside] == label)
    assert np.diff(a.t).min() == pytest.approx(0.02)


def test_send_rule_fires_once_per_label_change_at_the_first_crossing():
    T = 10
    p = np.full((T, 8), 0.01)
    p[:3, 0] = 0.93          # nothing under way
    p[3:6, 1] = 0.93         # S1 crosses its tau at frame 3
    p[6:8, 2] = 0.5          # S2 the most probable, below tau until frame 8
    p[6:8, 0] = 0.43
    p[8:, 2] = 0.93
    sends = rm.send_events(p, hold=1)
    assert [(f, c) for f, c, _ in sends] == [(3, 1), (8, 2)]
    assert [(f, c) for f, c, _ in rm.send_events(p, hold=2)] == [(4, 1), (9, 2)]
    flicker = p.copy()
    flicker[5] = 0.01
    flicker[5, 3] = 0.93                     # one frame of S3 inside S1: sent at hold 1 only
    assert (5, 3) in [(f, c) for f, c, _ in rm.send_events(flicker, hold=1)]
    assert [c for _, c, _ in rm.send_events(flicker, hold=2)] == [1, 2]
    t = np.arange(T) * 0.5
    segs = np.array([[1, 0, 1.0, 3.0], [2, 0, 3.0, 5.0], [3, 0, 5.0, 5.5]])
    scores = rm.score_segments(t, segs, sends)
    assert [s.sent for s in scores] == [1, 2, 0]
    assert scores[0].history == pytest.approx(0.25) and scores[0].latency_s == pytest.approx(0.5)
    assert scores[1].history == pytest.approx(0.5) and scores[2].history == 1.0


def _toy_data(seed: int, n: int = 6, T: int = 300):
    """Kinematics in which surgeme c moves feature c - 1 (a ramp): the velocities say the label."""
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for _ in range(n):
        y = np.repeat(rng.integers(1, 8, T // 30), 30).astype(np.int8)
        x = rng.normal(0, 0.0002, (T, 14))
        x[np.arange(T), y - 1] += 0.002
        xs.append(np.cumsum(x, axis=0).astype(np.float32))
        ys.append(y)
    return xs, ys


def test_the_lstm_learns_from_velocities_and_streams_like_a_whole_sequence():
    xs, ys = _toy_data(0)
    rec = train(xs, ys, TrainConfig(hidden=16, epochs=60, window=120, batch=8, lr=1e-2, threads=1))
    xt, yt = _toy_data(1, n=2)
    acc = np.mean([(rec.predict(x).argmax(1) == y).mean() for x, y in zip(xt, yt)])
    assert acc > 0.8, acc
    whole = rec.predict(xt[0][:50])
    s = rec.stream()
    assert np.allclose(np.stack([s.push(f) for f in xt[0][:50]]), whole, atol=1e-5)
    assert frame_inputs(xt[0]).shape == (300, 28)


def test_recogniser_round_trips_through_a_file(tmp_path):
    xs, ys = _toy_data(2, n=2, T=60)
    rec = train(xs, ys, TrainConfig(hidden=8, epochs=1, window=60, batch=2, threads=1), meta={"seed_note": 2})
    rec.save(tmp_path / "r.pt")
    back = Recogniser.load(tmp_path / "r.pt")
    assert np.allclose(back.predict(xs[0]), rec.predict(xs[0])) and back.meta["seed_note"] == 2


def test_rule_baseline_reads_gripper_and_vertical_velocity():
    x = np.zeros((4, 14), np.float32)
    x[:, 6] = x[:, 13] = math.radians(25)            # both jaws open
    x[:, 7:10] = [0.1, 0.1, 0.0]                     # tools far apart
    x[:, 2] = [0.05, 0.04, 0.03, 0.02]               # tool 0 descending, jaw open: S2
    assert list(rule_baseline(x)[1:]) == [2, 2, 2]
    x[:, 6] = 0.0                                    # jaw closed, descending: S7
    assert list(rule_baseline(x)[1:]) == [7, 7, 7]


def test_kinematics_commands_end_to_end_and_reject_bad_input(tmp_path, capsys):
    out = tmp_path / "kin"
    assert main(["generate", "kinematics", "--subjects", "1", "--trials", "1", "--cap", "10", "--out", str(out),
                 "--quiet"]) == 0
    index, trials = load_dataset(out)
    assert index["split"] == "train" and len(trials) == 1 and trials[0].x.shape[1] == 14
    w = tmp_path / "r.pt"
    assert main(["train", "recogniser", "--data", str(out), "--out", str(w), "--epochs", "1", "--threads", "1",
                 "--quiet"]) == 0
    assert main(["eval", "recognition", "--data", str(out), "--weights", str(w), "--out", str(tmp_path / "ev")]) == 0
    assert (tmp_path / "ev" / "confusion.png").is_file() and (tmp_path / "ev" / "summary.json").is_file()
    capsys.readouterr()
    assert main(["generate", "kinematics", "--subjects", "0", "--trials", "1", "--out", str(tmp_path / "x")]) == 2
    assert "--subjects must be >= 1" in capsys.readouterr().err
    assert main(["generate", "kinematics", "--subjects", "1", "--trials", "1", "--out", str(out)]) == 2
    assert "earlier kinematics dataset" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["eval", "recognition", "--data", str(tmp_path / "empty"), "--weights", str(w),
                 "--out", str(tmp_path / "ev2")]) == 2
    assert "no index.json" in capsys.readouterr().err
    assert main(["train", "recogniser", "--data", str(out), "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
