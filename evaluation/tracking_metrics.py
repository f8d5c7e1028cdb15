"""Tracking metrics (HOTA, CLEAR-MOT, identity) of one sequence or several together, by ``trackeval``.

We build trackeval's per-frame data (ids relabelled to 0..n-1 and an IoU similarity matrix per
frame) ourselves, so no MOTChallenge folder layout or seqinfo.ini is needed, and call its
``HOTA``, ``CLEAR`` and ``Identity`` metric classes. Ground-truth rows whose ``conf`` column is
0 (MOTChallenge's "do not consider") are left out; no distractor-class handling is done beyond
that. Matches need IoU >= 0.5 for CLEAR and Identity (the MOTChallenge convention); HOTA
averages over IoU thresholds 0.05..0.95.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from common.boxes import iou_matrix
from tracking.mot import MotTable

#: Keys of :func:`evaluate_tracking`'s result, in table order. Fractions are in [0, 1]
#: (MOTA may be negative); counts are integers.
METRIC_KEYS = (
    "HOTA", "DetA", "AssA", "LocA", "MOTA", "MOTP", "IDF1", "IDP", "IDR", "Recall", "Precision",
    "IDSW", "FP", "FN", "TP", "Frag", "MT", "PT", "ML", "GT_IDs", "Tracker_IDs", "GT_Dets",
    "Tracker_Dets", "Frames",
)
_FRACTIONS = {"HOTA", "DetA", "AssA", "LocA", "MOTA", "MOTP", "IDF1", "IDP", "IDR", "Recall", "Precision"}


def _relabel(ids: np.ndarray) -> tuple[np.ndarray, int]:
    unique, inverse = np.unique(ids, return_inverse=True)
    return inverse.astype(np.int64), len(unique)


def trackeval_data(gt: MotTable, res: MotTable, *, num_frames: int | None = None) -> dict[str, Any]:
    """The per-sequence dict that trackeval's metric classes take.

    Args:
        gt: ground truth (rows with conf == 0 are dropped here).
        res: tracker results.
        num_frames: sequence length; default the last frame of either table.
    """
    frames = num_frames or max(gt.num_frames, res.num_frames)
    gt = gt.select((gt.conf != 0) & (gt.frame <= frames))
    res = res.select(res.frame <= frames)
    gt_ids, n_gt = _relabel(gt.id)
    tr_ids, n_tr = _relabel(res.id)
    gt_boxes, tr_boxes = gt.xyxy, res.xyxy
    data: dict[str, Any] = {"gt_ids": [], "tracker_ids": [], "similarity_scores": []}
    # Only frames with a row in either table become timesteps: trackeval's metrics skip a
    # timestep with neither ground truth nor results before touching any state (CLEAR's
    # `continue`s; HOTA and Identity only sum over timesteps), so every score is unchanged,
    # while time and memory follow the rows, not the largest frame number (a hostile 1e9 hung).
    g_order, t_order = np.argsort(gt.frame, kind="stable"), np.argsort(res.frame, kind="stable")
    g_frames, t_frames = gt.frame[g_order], res.frame[t_order]
    for f in np.union1d(g_frames, t_frames):
        g = g_order[np.searchsorted(g_frames, f):np.searchsorted(g_frames, f, side="right")]
        t = t_order[np.searchsorted(t_frames, f):np.searchsorted(t_frames, f, side="right")]
        if len(np.unique(gt.id[g])) != len(g):
            raise ValueError(f"ground truth has a repeated id in frame {f}")
        if len(np.unique(res.id[t])) != len(t):
            raise ValueError(f"results have a repeated track id in frame {f}")
        data["gt_ids"].append(gt_ids[g])
        data["tracker_ids"].append(tr_ids[t])
        data["similarity_scores"].append(iou_matrix(gt_boxes[g], tr_boxes[t]))
    data.update(num_timesteps=len(data["gt_ids"]), num_gt_ids=n_gt, num_tracker_ids=n_tr,
                num_gt_dets=len(gt), num_tracker_dets=len(res), sequence_frames=int(frames))
    return data


def evaluate_tracking(gt: MotTable, res: MotTable, *, num_frames: int | None = None) -> dict[str, float | int]:
    """HOTA, MOTA, IDF1 and friends of one sequence.

    Args:
        gt: ground truth, e.g. ``read_mot("gt.txt")``.
        res: tracker output, e.g. ``read_mot("res.txt")``.
        num_frames: sequence length; default the last frame of either table.

    Returns:
        dict with the keys of :data:`METRIC_KEYS`: fractions as floats (HOTA, DetA, AssA, LocA
        averaged over trackeval's 19 IoU thresholds; MOTP is the mean IoU of CLEAR matches),
        counts as ints.
    """
    return _summary(*_scores(trackeval_data(gt, res, num_frames=num_frames)))


def evaluate_tracking_together(sequences: list[tuple[MotTable, MotTable, int | None]]) -> dict[str, float | int]:
    """The metrics of several sequences taken together, as the MOTChallenge devkit reports a
    benchmark: trackeval's ``combine_sequences`` (CLEAR and identity counts summed, HOTA's per
    threshold), not the mean of the sequences' scores.

    Args:
        sequences: ``(gt, res, num_frames)`` per sequence, as :func:`evaluate_tracking` takes them.

    Returns:
        dict with the keys of :data:`METRIC_KEYS` (ids, detections and frames summed).
    """
    if not sequences:
        raise ValueError("no sequences to evaluate")
    datas = [trackeval_data(gt, res, num_frames=n) for gt, res, n in sequences]
    per = [_scores(d) for d in datas]
    hota_m, clear_m, ident_m = _metric_objects()
    combined = (hota_m.combine_sequences({i: p[0] for i, p in enumerate(per)}),
                clear_m.combine_sequences({i: p[1] for i, p in enumerate(per)}),
                ident_m.combine_sequences({i: p[2] for i, p in enumerate(per)}))
    totals = {k: sum(d[k] for d in datas) for k in ("num_gt_ids", "num_tracker_ids", "num_gt_dets",
                                                     "num_tracker_dets", "sequence_frames")}
    return _summary(*combined, totals)


def _metric_objects():
    from trackeval.metrics import CLEAR, HOTA, Identity  # heavy; only needed here

    quiet = {"PRINT_CONFIG": False}
    return HOTA(), CLEAR(quiet), Identity(quiet)


def _scores(data: dict[str, Any]) -> tuple[dict, dict, dict, dict]:
    """trackeval's raw HOTA, CLEAR and identity results of one sequence's data, and the data."""
    hota_m, clear_m, ident_m = _metric_objects()
    return hota_m.eval_sequence(data), clear_m.eval_sequence(data), ident_m.eval_sequence(data), data


def _summary(hota: dict, clear: dict, ident: dict, data: dict) -> dict[str, float | int]:
    out: dict[str, float | int] = {
        "HOTA": float(np.mean(hota["HOTA"])),
        "DetA": float(np.mean(hota["DetA"])),
        "AssA": float(np.mean(hota["AssA"])),
        # trackeval's LocA is 1e-10 / 1e-10 = 1 with no match at all: no localisation, not a perfect one
        "LocA": float(np.mean(hota["LocA"])) if np.any(hota["HOTA_TP"] > 0) else 0.0,
        "MOTA": float(clear["MOTA"]),
        "MOTP": float(clear["MOTP"]),
        "IDF1": float(ident["IDF1"]),
        "IDP": float(ident["IDP"]),
        "IDR": float(ident["IDR"]),
        "Recall": float(clear["CLR_Re"]),
        "Precision": float(clear["CLR_Pr"]),
        "IDSW": int(clear["IDSW"]),
        "FP": int(clear["CLR_FP"]),
        "FN": int(clear["CLR_FN"]),
        "TP": int(clear["CLR_TP"]),
        "Frag": int(clear["Frag"]),
        "MT": int(clear["MT"]),
        "PT": int(clear["PT"]),
        "ML": int(clear["ML"]),
        "GT_IDs": int(data["num_gt_ids"]),
        "Tracker_IDs": int(data["num_tracker_ids"]),
        "GT_Dets": int(data["num_gt_dets"]),
        "Tracker_Dets": int(data["num_tracker_dets"]),
        "Frames": int(data["sequence_frames"]),
    }
    return out


def format_table(metrics: dict[str, float | int], *, title: str = "") -> str:
    """A two-column text table; fractions shown as percentages."""
    lines = [title] if title else []
    for key in METRIC_KEYS:
        if key not in metrics:
            continue
        value = metrics[key]
        text = f"{100 * value:7.2f} %" if key in _FRACTIONS else f"{value:7d}"
        lines.append(f"  {key:<13}{text}")
    return "\n".join(lines)
