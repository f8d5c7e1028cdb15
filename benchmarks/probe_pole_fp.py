"""Where the full stack's pole false positives and missed poles are: at a tool's jaws, at a peg,
or clear of both; with the visible fraction of the poles they miss.

Runs the detector (the shipped one by default, score >= ``--raw-conf`` as ``asap eval fp``) on
every frame of a dataset of sequences, then the whole stack of ``asap eval fp`` (filters and the
tracker, ``evaluation.fp_rates.stage_outputs``; the same counts as its report's full-stack
pole row). Each pole box the stack reports is a true positive or not (IoU >= 0.5, same class,
one to one) and each true pole is found or missed; both are split by contact: the box overlaps
(shares area with) a true tool box (the jaws), else a true peg box, else neither. The true
positives' split is the base rate: a place where false positives are over-represented against
it is where the detector's pole boxes go wrong. Missed poles are also split by their visible
fraction (of the pole's whole projection; the rest is under a peg, the liquid or a tool).

    python benchmarks/probe_pole_fp.py --data DIR [--weights W] [--json bench/pole_fp.json]

A dataset: the data folder ``asap eval fp`` writes (``OUT/data/turb_1.00``) or ``asap generate
peg --sequence --sequences 10 --frames 60 --turbulence 1 --split test --seed S --out DIR``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from common.boxes import iou_matrix
from common.files import atomic_write_json

PLACES = ("at a tool", "at a peg", "clear")
VISIBLE_BINS = (0.0, 0.25, 0.5, 0.75, 1.01)


def place_of(boxes: np.ndarray, gt_boxes: np.ndarray, gt_cls: np.ndarray) -> np.ndarray:
    """int (N,): for each box (N, 4) xyxy the index in :data:`PLACES`: it shares area with a
    true tool box, else with a true peg box, else neither."""
    out = np.full(len(boxes), 2, int)
    for index, cls in ((1, 0), (0, 2)):              # a tool overrides a peg
        other = gt_boxes[gt_cls == cls]
        if len(boxes) and len(other):
            out[(iou_matrix(boxes, other) > 0).any(axis=1)] = index
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="a dataset of sequences (`asap generate peg --sequence`)")
    ap.add_argument("--weights", type=Path, default=None, help="detector weights (default: the shipped ones)")
    ap.add_argument("--raw-conf", type=float, default=0.1, help="the raw stage's score threshold (asap eval fp's)")
    ap.add_argument("--json", type=Path, default=Path("bench/pole_fp.json"))
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from common.dataset_format import open_dataset
    from common.images import read_rgb
    from evaluation.fp_rates import fp_kinds, load_truth, match_frame_both, stage_outputs, FP_KINDS
    from tracking import Sort
    from vision.detector import Detector
    from vision.filters import FilterConfig, RoiAccumulator

    ds = open_dataset(args.data, split="test")
    paths, truths, _ = load_truth(ds)
    if not paths:
        raise SystemExit(f"error: {args.data} has no test frames")
    anns = ds.annotations_by_image("test")
    visible = [np.array([a.get("visible_fraction", np.nan) for a in anns.get(f.image_id, [])])
               for frames in ds.sequences("test").values() for f in frames]      # load_truth's order
    detector = Detector(args.weights, conf=args.raw_conf)
    cfg = FilterConfig.load()
    fp = np.zeros((len(PLACES), len(FP_KINDS)), int)
    tp = np.zeros(len(PLACES), int)
    gt = np.zeros(len(PLACES), int)
    found = np.zeros(len(PLACES), int)
    missed_vis = np.zeros(len(VISIBLE_BINS) - 1, int)
    all_vis = np.zeros(len(VISIBLE_BINS) - 1, int)
    current = None
    for path, truth, vis in zip(tqdm(paths, desc="frames", unit="frame", mininterval=10), truths, visible):
        if truth.sequence != current:
            tracker, roi, current = Sort(), RoiAccumulator(cfg), truth.sequence
        rows = stage_outputs(detector.predict(read_rgb(path)), cfg, tracker, roi).by_stage["presence"]
        is_tp, matched = match_frame_both(rows, truth.boxes, truth.cls)
        kinds = fp_kinds(rows, is_tp, truth.boxes, truth.cls, faint_boxes=truth.faint, faint_cls=truth.faint_cls)
        poles = rows[:, 5] == 1 if len(rows) else np.zeros(0, bool)
        where = place_of(rows[poles, :4], truth.boxes, truth.cls)
        np.add.at(tp, where[is_tp[poles]], 1)
        np.add.at(fp, (where[~is_tp[poles]], kinds[poles][~is_tp[poles]]), 1)
        true_poles = truth.cls == 1
        gwhere = place_of(truth.boxes[true_poles], truth.boxes, truth.cls)
        np.add.at(gt, gwhere, 1)
        np.add.at(found, gwhere[matched[true_poles]], 1)
        vbin = np.clip(np.digitize(vis[true_poles], VISIBLE_BINS) - 1, 0, len(VISIBLE_BINS) - 2)
        np.add.at(all_vis, vbin, 1)
        np.add.at(missed_vis, vbin[~matched[true_poles]], 1)
    rows_out = {p: {"fp": int(fp[i].sum()), "fp_kinds": dict(zip(FP_KINDS, fp[i].tolist())), "tp": int(tp[i]),
                    "true_poles": int(gt[i]), "found": int(found[i]),
                    "recall": float(found[i] / gt[i]) if gt[i] else float("nan")} for i, p in enumerate(PLACES)}
    bins = [f"{lo:.2f}-{min(hi, 1.0):.2f}" for lo, hi in zip(VISIBLE_BINS[:-1], VISIBLE_BINS[1:])]
    by_visible = {b: {"true_poles": int(n), "missed": int(m)} for b, n, m in zip(bins, all_vis, missed_vis)}
    print(f"poles, full stack, {len(paths)} frames of {args.data} (FP: IoU < 0.5 with every free true pole)")
    print(f"{'place':<10} {'FP':>5} {'of all FP':>10} {'TP':>6} {'of all TP':>10} {'recall':>8}   FP kinds")
    for p, r in rows_out.items():
        kinds_text = ", ".join(f"{k} {v}" for k, v in r["fp_kinds"].items() if v)
        print(f"{p:<10} {r['fp']:>5} {r['fp'] / max(1, fp.sum()):>10.1%} {r['tp']:>6} {r['tp'] / max(1, tp.sum()):>10.1%} "
              f"{r['recall']:>8.3f}   {kinds_text}")
    print("missed poles by visible fraction: " + ", ".join(f"{b} {v['missed']} / {v['true_poles']}"
                                                          for b, v in by_visible.items()))
    atomic_write_json(args.json, {"data": str(args.data), "frames": len(paths), "weights": str(detector.weights),
                                  "raw_conf": args.raw_conf, "places": rows_out, "missed_by_visible_fraction": by_visible})
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
