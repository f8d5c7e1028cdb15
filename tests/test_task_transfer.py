"""Transfer learning between tasks: the unilateral peg transfer, fine-tuning, DTW, the command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evaluation.task_transfer import dtw_distance
from pipeline.cli.main import main
from pipeline.operator.subjects import draw_subject
from pipeline.recognition.kinematics import record_trial
from pipeline.recognition.model import TrainConfig, train


def test_the_unilateral_variant_picks_and_places_with_one_tool():
    tr = record_trial(5, draw_subject(3, 0, "train"), cap_s=25.0, task="peg-unilateral")
    labels = [int(s[0]) for s in tr.segments]
    assert labels[:5] == [1, 2, 3, 6, 7]
    assert set(np.unique(tr.y)) <= {0, 1, 2, 3, 6, 7}
    first = tr.segments[:5]
    assert len({int(s[1]) for s in first}) == 1          # the same arm throughout
    with pytest.raises(ValueError, match="task must be one of"):
        record_trial(5, draw_subject(3, 0, "train"), cap_s=5.0, task="suturing")


def _toy(n: int, seed: int):
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for _ in range(n):
        y = np.repeat(rng.integers(0, 8, 12), 25)
        x = np.cumsum(rng.normal(0, 0.01, (len(y), 14)), axis=0).astype(np.float32)
        x[:, 2] += 0.02 * y
        xs.append(x)
        ys.append(y)
    return xs, ys


def test_fine_tuning_the_dense_head_leaves_the_lstm_as_it_was():
    xs, ys = _toy(3, 0)
    cfg = TrainConfig(hidden=8, epochs=2, window=100, batch=4, threads=1, steps_per_epoch=3)
    base = train(xs, ys, cfg)
    tuned = train(*_toy(2, 1), cfg, init=base, retrain="dense")
    b, t = base.module.state_dict(), tuned.module.state_dict()
    assert all(np.array_equal(b[k].numpy(), t[k].numpy()) for k in b if k.startswith("lstm."))
    assert not np.array_equal(b["head.weight"].numpy(), t["head.weight"].numpy())
    assert np.array_equal(tuned.mean, base.mean) and tuned.meta["fine_tuned"]["retrain"] == "dense"
    lstm_only = train(*_toy(2, 1), cfg, init=base, retrain="lstm")
    assert np.array_equal(lstm_only.module.state_dict()["head.weight"].numpy(), b["head.weight"].numpy())
    with pytest.raises(ValueError, match="retrain must be one of"):
        train(xs, ys, cfg, init=base, retrain="conv")


def test_dtw_is_zero_on_itself_small_on_a_warped_copy_and_symmetric():
    u = np.linspace(0, 1, 60)
    a = np.column_stack([np.sin(6 * u), np.cos(4 * u)])
    warped = np.column_stack([np.sin(6 * u ** 1.3), np.cos(4 * u ** 1.3)])
    other = np.column_stack([np.cos(9 * u), np.sin(2 * u) + 1])
    assert dtw_distance(a, a) == 0.0
    assert dtw_distance(a, warped) < 0.2 * dtw_distance(a, other)
    assert dtw_distance(a, other) == pytest.approx(dtw_distance(other, a))


def test_task_transfer_command_end_to_end(tmp_path, capsys):
    src, tt, te = tmp_path / "src", tmp_path / "tt", tmp_path / "te"
    assert main(["generate", "kinematics", "--subjects", "1", "--trials", "1", "--cap", "10", "--out", str(src),
                 "--quiet"]) == 0
    assert main(["generate", "kinematics", "--task", "peg-unilateral", "--subjects", "2", "--trials", "1", "--cap", "10",
                 "--seed", "7", "--out", str(tt), "--quiet"]) == 0
    assert main(["generate", "kinematics", "--task", "peg-unilateral", "--subjects", "1", "--trials", "1", "--cap", "10",
                 "--split", "eval", "--out", str(te), "--quiet"]) == 0
    w = tmp_path / "src.pt"
    assert main(["train", "recogniser", "--data", str(src), "--out", str(w), "--epochs", "1", "--threads", "1",
                 "--quiet"]) == 0
    out = tmp_path / "rep"
    assert main(["eval", "task-transfer", "--source", str(src), "--source-weights", str(w), "--target-train", str(tt),
                 "--target-eval", str(te), "--fractions", "0.5,1", "--modes", "scratch,dense", "--epochs", "1",
                 "--steps-per-epoch", "1", "--threads", "1", "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["tasks"] == {"source": "peg", "target": "peg-unilateral"} and s["steps"] == 1
    assert [p["trials"] for p in s["curve"]["scratch"]] == [1, 2] and set(s["curve"]) == {"scratch", "dense"}
    assert s["distances"]["across"]["pairs"] == 2 and s["distances"]["within_target"]["pairs"] == 1
    assert (out / "task_transfer.png").is_file() and "DTW" in (out / "report.md").read_text()
    capsys.readouterr()
    assert main(["eval", "task-transfer", "--source", str(src), "--source-weights", str(w), "--target-train", str(tt),
                 "--target-eval", str(src), "--fractions", "0,2", "--modes", "half", "--out", str(tmp_path / "r2")]) == 2
    err = capsys.readouterr().err
    assert "--fractions" in err and "unknown ['half']" in err
    assert main(["eval", "task-transfer", "--source", str(src), "--source-weights", str(w), "--target-train", str(tt),
                 "--target-eval", str(src), "--out", str(tmp_path / "r3")]) == 2
    assert "is task 'peg-unilateral' but --target-eval is 'peg'" in capsys.readouterr().err
