"""Tracking metrics against hand-computed answers and the MOTChallenge devkit's published scores."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evaluation.tracking_metrics import METRIC_KEYS, evaluate_tracking, evaluate_tracking_together, format_table
from tracking import MotTable, read_mot

DATA = Path(__file__).parent / "data" / "mot15"

A = (0.0, 0.0, 10.0, 10.0)      # x, y, w, h of ground-truth object 1
B = (100.0, 0.0, 10.0, 10.0)    # object 2
FAR1 = (500.0, 500.0, 10.0, 10.0)
FAR2 = (600.0, 600.0, 10.0, 10.0)


def table(rows: list[tuple[int, int, tuple[float, float, float, float]]]) -> MotTable:
    n = len(rows)
    return MotTable(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                    np.array([r[2] for r in rows], dtype=float), np.ones(n), np.full(n, -1), np.full(n, -1.0))


def test_hand_computed_case():
    # frame | gt      | tracker
    #   1   | A, B    | 10@A, 20@B
    #   2   | A, B    | 10@A, 30@FAR1, 31@FAR2      (B missed: FN; 30, 31: FP)
    #   3   | A, B    | 11@A, 20@B                  (A: 10 -> 11, one ID switch)
    #   4   | A       | 11@A
    #   5   | A       | 11@A
    # GT boxes 8; TP 7 (all IoU 1); FN 1; FP 2; IDSW 1 (B keeps 20 across its miss).
    # MOTA = 1 - (FN + FP + IDSW) / GT = 1 - (1 + 2 + 1) / 8 = 0.5
    # IDF1: best one-to-one id map A<->11 (3 frames), B<->20 (2 frames): IDTP = 5;
    #       gt boxes 8, tracker boxes 9: IDF1 = 2 * 5 / (8 + 9) = 10/17;
    #       IDP = 5/9, IDR = 5/8.
    gt = table([(1, 1, A), (1, 2, B), (2, 1, A), (2, 2, B), (3, 1, A), (3, 2, B), (4, 1, A), (5, 1, A)])
    res = table([(1, 10, A), (1, 20, B), (2, 10, A), (2, 30, FAR1), (2, 31, FAR2),
                 (3, 11, A), (3, 20, B), (4, 11, A), (5, 11, A)])
    m = evaluate_tracking(gt, res)
    assert (m["TP"], m["FN"], m["FP"], m["IDSW"]) == (7, 1, 2, 1)
    assert m["MOTA"] == pytest.approx(0.5)
    assert m["IDF1"] == pytest.approx(10 / 17)
    assert m["IDP"] == pytest.approx(5 / 9) and m["IDR"] == pytest.approx(5 / 8)
    assert m["MOTP"] == pytest.approx(1.0)
    assert (m["GT_IDs"], m["Tracker_IDs"], m["Frames"]) == (2, 5, 5)
    assert 0 < m["HOTA"] < 1
    assert set(m) == set(METRIC_KEYS)


def test_perfect_result_scores_one_and_low_iou_is_a_miss():
    gt = read_mot(DATA / "TUD-Campus-gt.txt")
    m = evaluate_tracking(gt, gt)
    assert m["HOTA"] == pytest.approx(1.0) and m["MOTA"] == 1.0 and m["IDF1"] == 1.0
    assert m["FP"] == m["FN"] == m["IDSW"] == 0
    # A box with IoU 1/3 < 0.5 is both a false positive and a miss.
    m = evaluate_tracking(table([(1, 1, A)]), table([(1, 1, (5.0, 0.0, 10.0, 10.0))]))
    assert (m["TP"], m["FP"], m["FN"]) == (0, 1, 1) and m["MOTA"] == -1.0


# The MOTChallenge devkit's scores of the CEM tracker's results shipped with py-motmetrics, as its
# README quotes them (see data/mot15/README.md): counts, then percentages to one decimal.
DEVKIT = {
    "TUD-Campus": ((13, 150, 7, 7), (1, 6, 1, 8),
                   {"MOTA": 52.6, "IDF1": 55.8, "IDP": 73.0, "IDR": 45.1, "Recall": 58.2, "Precision": 94.1,
                    "MOTP": 72.3}),
    "TUD-Stadtmitte": ((45, 452, 7, 6), (5, 4, 1, 10),
                       {"MOTA": 56.4, "IDF1": 64.5, "IDP": 82.0, "IDR": 53.1, "Recall": 60.9, "Precision": 94.0,
                        "MOTP": 65.4}),
}


@pytest.mark.parametrize("sequence", sorted(DEVKIT))
def test_reproduces_devkit_scores_of_motmetrics_example(sequence):
    gt = read_mot(DATA / f"{sequence}-gt.txt")
    res = read_mot(DATA / f"{sequence}-motmetrics-test.txt")
    m = evaluate_tracking(gt, res)
    counts, ids, percent = DEVKIT[sequence]
    assert (m["FP"], m["FN"], m["IDSW"], m["Frag"]) == counts
    assert (m["MT"], m["PT"], m["ML"], m["GT_IDs"]) == ids
    for key, devkit in percent.items():
        assert round(100 * m[key], 1) == devkit, key


def test_sequences_together_sum_the_counts_as_the_devkit_does():
    pairs = [(read_mot(DATA / f"{seq}-gt.txt"), read_mot(DATA / f"{seq}-motmetrics-test.txt"), None) for seq in sorted(DEVKIT)]
    alone = [evaluate_tracking(gt, res) for gt, res, _ in pairs]
    t = evaluate_tracking_together(pairs)
    assert (t["FP"], t["FN"], t["IDSW"]) == (13 + 45, 150 + 452, 7 + 7)
    assert t["GT_Dets"] == 359 + 1156 and t["Frames"] == 71 + 179 and t["GT_IDs"] == 8 + 10
    assert t["MOTA"] == pytest.approx(1 - (t["FN"] + t["FP"] + t["IDSW"]) / t["GT_Dets"])
    idtp = sum(m["IDR"] * m["GT_Dets"] for m in alone)
    assert t["IDF1"] == pytest.approx(2 * idtp / (t["GT_Dets"] + t["Tracker_Dets"]))
    assert 0 < t["HOTA"] < 1 and t["HOTA"] != pytest.approx(np.mean([m["HOTA"] for m in alone]))   # not a mean
    one = evaluate_tracking_together(pairs[:1])
    assert all(one[k] == pytest.approx(alone[0][k]) for k in METRIC_KEYS)
    with pytest.raises(ValueError, match="no sequences"):
        evaluate_tracking_together([])


def test_empty_result_and_ignored_gt_rows():
    gt = table([(1, 1, A), (2, 1, A)])
    m = evaluate_tracking(gt, MotTable.empty())
    assert (m["FN"], m["TP"], m["MOTA"], m["HOTA"]) == (2, 0, 0.0, 0.0)
    ignored = MotTable(gt.frame, gt.id, gt.xywh, np.array([1.0, 0.0]), gt.cls, gt.visibility)
    assert evaluate_tracking(ignored, table([(1, 1, A)]))["GT_Dets"] == 1


def test_repeated_id_in_a_frame_is_rejected():
    with pytest.raises(ValueError, match="repeated track id in frame 1"):
        evaluate_tracking(table([(1, 1, A)]), table([(1, 5, A), (1, 5, B)]))


def test_format_table_shows_percentages():
    text = format_table({"MOTA": 0.5, "IDSW": 3}, title="t")
    assert "50.00 %" in text and "IDSW" in text and text.startswith("t")
