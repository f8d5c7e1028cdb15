"""``asap track`` and ``asap eval tracking``: outputs and exit codes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import evaluate as eval_commands, track as track_commands
from tracking import MotTable, read_mot, write_mot

DATA = Path(__file__).parent / "data" / "mot15"
GT = DATA / "TUD-Campus-gt.txt"


def asap(argv: list[str]) -> int:
    """The two commands under a parser built like pipeline.cli's (which also needs other layers)."""
    parser = argparse.ArgumentParser(prog="asap")
    sub = parser.add_subparsers(dest="command", required=True)
    track_commands.register(sub)
    eval_commands.register(sub)
    args = parser.parse_args([str(a) for a in argv])
    return args.func(args)


def noisy_detections(path: Path, seed: int = 0) -> None:
    """TUD-Campus ground truth as detections: 2 px jitter, 10 % missed, 1 random FP / 2 frames."""
    rng = np.random.default_rng(seed)
    gt = read_mot(GT)
    keep = rng.random(len(gt)) > 0.1
    xywh = gt.xywh[keep] + rng.normal(0, 2.0, (keep.sum(), 4)) * [1, 1, 0.5, 0.5]
    frame = gt.frame[keep]
    n_fp = gt.num_frames // 2
    fp_frame = rng.integers(1, gt.num_frames + 1, n_fp)
    fp = np.column_stack([rng.uniform(0, 560, n_fp), rng.uniform(0, 300, n_fp), np.full(n_fp, 40.0), np.full(n_fp, 100.0)])
    frames = np.concatenate([frame, fp_frame])
    order = np.argsort(frames, kind="stable")
    n = len(frames)
    write_mot(path, MotTable(frames[order], np.full(n, -1), np.concatenate([xywh, fp])[order],
                             rng.uniform(0.5, 1.0, n), np.full(n, -1), np.full(n, -1.0)))


def test_track_then_eval_on_tud_campus(tmp_path, capsys):
    dets, res, out = tmp_path / "det.txt", tmp_path / "res.txt", tmp_path / "m.json"
    noisy_detections(dets)
    assert asap(["track", "--dets", dets, "--out", res, "--max-age", 3]) == 0
    assert "wrote" in capsys.readouterr().out
    assert asap(["eval", "tracking", "--gt", GT, "--res", res, "--json", out]) == 0
    table = capsys.readouterr().out
    assert "HOTA" in table and "MOTA" in table
    m = json.loads(out.read_text())
    assert {"HOTA", "MOTA", "IDF1", "IDSW", "FP", "FN"} <= set(m)
    # Good detections of 8 people: the tracker should do well and the FPs must not survive.
    assert m["MOTA"] > 0.75 and m["IDF1"] > 0.75 and m["FP"] < 15

    assert asap(["track", "--dets", dets, "--out", tmp_path / "sort.txt", "--max-age", 1, "--min-hits", 3,
                 "--iou", 0.3, "--no-presence"]) == 0
    sort_rows = read_mot(tmp_path / "sort.txt")
    assert len(sort_rows) > 0 and (sort_rows.cls == -1).all()


def test_track_bad_inputs_exit_2(tmp_path, capsys):
    good = tmp_path / "det.txt"
    good.write_text("1,-1,10,20,30,40,0.9,-1,-1,-1\n")
    res = tmp_path / "res.txt"
    cases = [
        (["--dets", tmp_path / "missing.txt"], "cannot read MOT file"),
        (["--dets", good, "--iou", 2], "iou_threshold"),
        (["--dets", good, "--presence-window", 4, "--presence-min", 5], "presence_min"),
        (["--dets", good, "--config", tmp_path / "none.yaml"], "cannot read config"),
        (["--dets", good, "--frames", 0], "--frames"),
    ]
    bad = tmp_path / "bad.txt"
    bad.write_text("1,-1,10,20,30,40,0.9\n2,-1,10,20,30\n")
    cases.append((["--dets", bad], "bad.txt:2"))
    for extra, message in cases:
        assert asap(["track", "--out", res, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert err.startswith("asap track: error:") and message in err, (extra, err)
    assert not res.exists()
    assert asap(["track", "--dets", good, "--out", tmp_path / "no" / "res.txt"]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # argparse: unparsable flag value
        asap(["track", "--dets", good, "--out", res, "--max-age", "x"])
    assert exc.value.code == 2


def test_eval_bad_inputs_exit_2(tmp_path, capsys):
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    assert asap(["eval", "tracking", "--gt", tmp_path / "no.txt", "--res", GT]) == 2
    assert "cannot read MOT file" in capsys.readouterr().err
    assert asap(["eval", "tracking", "--gt", empty, "--res", GT]) == 2
    assert "has no rows" in capsys.readouterr().err
    dup = tmp_path / "dup.txt"
    dup.write_text("1,5,10,20,30,40,1\n1,5,50,20,30,40,1\n")
    assert asap(["eval", "tracking", "--gt", GT, "--res", dup]) == 2
    assert "repeated track id" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        asap(["eval"])
    assert exc.value.code == 2


def _shifted(table: MotTable, shift: int, after: int) -> MotTable:
    """``table`` with every frame past ``after`` moved ``shift`` frames later (a long empty gap)."""
    frame = np.where(table.frame > after, table.frame + shift, table.frame)
    return MotTable(frame, table.id, table.xywh, table.conf, table.cls, table.visibility)


def test_long_empty_gaps_change_nothing_and_cost_nothing(tmp_path, capsys):
    import time

    from evaluation.tracking_metrics import evaluate_tracking

    dets = tmp_path / "det.txt"
    noisy_detections(dets)
    table, gt = read_mot(dets), read_mot(GT)
    for shift, name in ((50, "near"), (1_000_000_000, "far")):     # a gap the tracker sees, and a hostile one
        write_mot(tmp_path / f"{name}.txt", _shifted(table, shift, 30))
        t0 = time.perf_counter()
        assert asap(["track", "--dets", tmp_path / f"{name}.txt", "--out", tmp_path / f"res_{name}.txt"]) == 0
        assert time.perf_counter() - t0 < 20
    near, far = read_mot(tmp_path / "res_near.txt"), read_mot(tmp_path / "res_far.txt")
    # the same tracks: frames past the gap differ by the shift only
    assert np.array_equal(_shifted(near, 1_000_000_000 - 50, 30 + 50).frame, far.frame)
    assert np.array_equal(near.id, far.id) and np.allclose(near.xywh, far.xywh)
    # trackeval's scores are those of the sequence without the gap, and they come in seconds
    t0 = time.perf_counter()
    m_far = evaluate_tracking(_shifted(gt, 1_000_000_000, 30), far)
    assert time.perf_counter() - t0 < 20
    m_near = evaluate_tracking(_shifted(gt, 50, 30), near)
    assert m_far["Frames"] == gt.num_frames + 1_000_000_000
    assert {k: v for k, v in m_far.items() if k != "Frames"} == {k: v for k, v in m_near.items() if k != "Frames"}
    capsys.readouterr()


def test_an_empty_result_scores_no_localisation():
    from evaluation.tracking_metrics import evaluate_tracking

    gt = read_mot(GT)
    empty = MotTable(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4)), np.zeros(0), np.zeros(0), np.zeros(0))
    m = evaluate_tracking(gt, empty)
    assert m["TP"] == 0 and m["LocA"] == 0.0 and m["HOTA"] == 0.0
