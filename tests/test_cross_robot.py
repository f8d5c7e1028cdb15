"""The second robot (two 6-DOF arms), the FFT features and the cross-robot experiment."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pipeline.cli.main import main
from pipeline.recognition import arm6
from pipeline.recognition.fft_features import K_COEFFS, fft_magnitudes, frame_features, make_classifier, segment_features
from pipeline.recognition.kinematics import load_dataset


def _master_path(seconds: float = 6.0, tick: float = 0.02) -> np.ndarray:
    """(T, 14) a plausible two-arm master path over the board: slow loops, jaws opening."""
    t = np.arange(0.0, seconds, tick)
    x = np.zeros((len(t), 14))
    for k, side in ((0, 1.0), (1, -1.0)):
        o = 7 * k
        x[:, o] = 0.20 + 0.03 * np.sin(0.9 * t + k)
        x[:, o + 1] = side * (0.04 + 0.02 * np.cos(0.7 * t))
        x[:, o + 2] = 0.03 + 0.02 * np.sin(1.3 * t)
        x[:, o + 3:o + 6] = 0.1 * np.sin(0.5 * t)[:, None]
        x[:, o + 6] = 0.3 + 0.2 * np.sin(2.0 * t)
    return x


def _tips_in_master_frame(y: np.ndarray) -> list[np.ndarray]:
    out = []
    for k in (0, 1):
        mount, yaw = arm6.MOUNTS[k]
        out.append((arm6._yaw_matrix(yaw) @ y[:, 7 * k:7 * k + 3].T).T + np.array(mount))
    return out


def test_the_arms_follow_a_slow_path_and_their_orientation_is_their_own():
    x = _master_path()
    y = arm6.realise(x, 0.02)
    assert y.shape == x.shape and y.dtype == np.float32
    for k, tips in enumerate(_tips_in_master_frame(y)):
        err = np.linalg.norm(tips - x[:, 7 * k:7 * k + 3], axis=1)
        assert np.median(err) < 0.5e-3 and err.max() < 3e-3
    # the tool orientation is this arm's own: the master's shaft orientation is not an input
    # (changing it changes nothing), and the arm's orientation turns as its joints reach around
    other = x.copy()
    other[:, [3, 4, 5, 10, 11, 12]] = -0.4
    assert np.array_equal(arm6.realise(other, 0.02), y)
    rot = y[:, [3, 4, 5, 10, 11, 12]]
    assert rot.std(axis=0).max() > 0.02
    assert 0.0 <= y[:, 6].min() and y[:, 6].max() <= 2 * arm6.GRIP_HALF_SPAN + 1e-6
    assert np.corrcoef(y[:, 6], np.sin(x[:, 6]))[0, 1] > 0.9


def test_a_fast_master_jump_is_followed_within_the_joint_limits():
    arms = arm6.Arm6Pair()
    start = np.array([[0.2, 0.05, 0.03], [0.2, -0.05, 0.03]])
    arms.settle(start)
    far = start + np.array([[0.06, 0.0, 0.04], [0.0, -0.04, 0.0]])
    q_prev, qd_prev = arms.data.qpos.copy(), np.zeros(12)
    lag = []
    for _ in range(10):
        arms.step(far, np.zeros(2), 0.02)
        qd = (arms.data.qpos - q_prev) / 0.02
        assert np.abs(qd).max() <= arm6.JOINT_SPEED + 1e-6
        assert np.abs(qd - qd_prev).max() <= arm6.JOINT_ACCEL * 0.02 * arm6.SUBSTEPS + 1e-6
        q_prev, qd_prev = arms.data.qpos.copy(), qd
        lag.append(np.linalg.norm(arms._tip(0) - far[0]))
    assert lag[0] > 0.02          # a 7 cm jump is not made in one tick
    assert np.all(arms.data.qpos >= arms.lo - 1e-9) and np.all(arms.data.qpos <= arms.hi + 1e-9)
    for _ in range(200):
        arms.step(far, np.zeros(2), 0.02)
    assert np.linalg.norm(arms._tip(0) - far[0]) < 1e-3


def test_fft_features_forget_place_and_duration_and_find_the_frequency():
    rng = np.random.default_rng(0)
    u = np.linspace(0, 1, 200)
    sig = np.column_stack([np.sin(2 * math.pi * 3 * u), np.cos(2 * math.pi * u) + 0.1 * rng.normal(size=200)])
    f = fft_magnitudes(sig)
    assert f.shape == (2 * K_COEFFS,) and f.dtype == np.float32
    assert int(np.argmax(f[:K_COEFFS])) == 2           # the first signal: 3 cycles -> coefficient k = 3
    assert np.allclose(fft_magnitudes(sig + [0.5, -2.0]), f, atol=1e-6)      # the base frame does not matter
    slow = np.column_stack([np.interp(np.linspace(0, 1, 500), u, sig[:, d]) for d in range(2)])
    assert np.allclose(fft_magnitudes(slow), f, atol=0.01)                   # nor the duration
    with pytest.raises(ValueError, match="frames >= 2"):
        fft_magnitudes(sig[:1])


def test_frame_features_are_causal_and_segments_labelled():
    x = _master_path(4.0)
    y = np.repeat(np.arange(4), 50).astype(np.int64)
    f, lab = frame_features(x, y, stride=10)
    x2 = x.copy()
    x2[120:] += 1.0                                    # the future changes
    f2, _ = frame_features(x2, y, stride=10)
    ends = np.arange(49, 200, 10)
    keep = ends < 120
    assert np.allclose(f[keep], f2[keep]) and not np.allclose(f[~keep], f2[~keep])
    assert list(lab) == list(y[ends])
    t = np.arange(200) * 0.02
    segs = np.array([[1, 0, 0.0, 1.0], [2, 0, 1.0, 1.01], [3, 1, 1.01, 4.0]])
    fs, ls = segment_features(x, t, segs)
    assert fs.shape == (2, 14 * K_COEFFS) and list(ls) == [1, 3]          # the 1-frame segment is skipped
    with pytest.raises(ValueError, match="unknown classifier"):
        make_classifier("knn", 0)


def test_cross_robot_commands_end_to_end(tmp_path, capsys):
    src, src_ev = tmp_path / "a", tmp_path / "a_ev"
    assert main(["generate", "kinematics", "--subjects", "2", "--trials", "1", "--cap", "12", "--out", str(src),
                 "--quiet"]) == 0
    assert main(["generate", "kinematics", "--subjects", "1", "--trials", "1", "--cap", "12", "--split", "eval",
                 "--out", str(src_ev), "--quiet"]) == 0
    tgt, tgt_ev = tmp_path / "b", tmp_path / "b_ev"
    assert main(["generate", "kinematics", "--robot", "arm6", "--from", str(src), "--out", str(tgt), "--quiet"]) == 0
    assert main(["generate", "kinematics", "--robot", "arm6", "--from", str(src_ev), "--out", str(tgt_ev), "--quiet"]) == 0
    ia, ta = load_dataset(src)
    ib, tb = load_dataset(tgt)
    assert ia["robot"] == "tool" and ib["robot"] == "arm6" and ib["source"] == str(src)
    assert [t.name for t in ta] == [t.name for t in tb]
    assert all(np.array_equal(p.y, q.y) and np.array_equal(p.segments, q.segments) for p, q in zip(ta, tb))
    assert not np.allclose(ta[0].x, tb[0].x)
    out = tmp_path / "rep"
    assert main(["eval", "cross-robot", "--source-train", str(src), "--target-train", str(tgt), "--source-eval",
                 str(src_ev), "--target-eval", str(tgt_ev), "--classifiers", "rf", "--ratios", "0,1",
                 "--frame-stride", "25", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pools"]["source_trials"] == 1 and summary["pools"]["target_trials"] == 1
    seg = summary["modes"]["segment"]
    assert [p["target_trials"] for p in seg["curve"]["rf"]] == [0, 1]
    assert all(0.0 <= p["accuracy"] <= 1.0 for p in seg["curve"]["rf"])
    assert (out / "cross_robot.png").is_file() and "source -> source" in (out / "report.md").read_text()
    capsys.readouterr()
    # wrong robots, bad flags, a replay of a replay
    assert main(["eval", "cross-robot", "--source-train", str(tgt), "--target-train", str(src), "--source-eval",
                 str(src_ev), "--target-eval", str(tgt_ev), "--out", str(tmp_path / "r2")]) == 2
    assert "expected 'tool'" in capsys.readouterr().err
    assert main(["eval", "cross-robot", "--source-train", str(src), "--target-train", str(tgt), "--source-eval",
                 str(src_ev), "--target-eval", str(tgt_ev), "--classifiers", "knn", "--ratios", "x",
                 "--out", str(tmp_path / "r3")]) == 2
    err = capsys.readouterr().err
    assert "--ratios" in err and "unknown ['knn']" in err
    assert main(["generate", "kinematics", "--robot", "arm6", "--from", str(tgt), "--out", str(tmp_path / "c")]) == 2
    assert "replay a tool dataset" in capsys.readouterr().err
    assert main(["generate", "kinematics", "--from", str(src), "--out", str(tmp_path / "d")]) == 2
    assert "give --robot arm6" in capsys.readouterr().err
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()
