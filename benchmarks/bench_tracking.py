"""Tracker benchmark: updates per second, and accuracy on MOT15 TUD-Campus and TUD-Stadtmitte.

    .venv/bin/python benchmarks/bench_tracking.py [--json bench/tracking.json]
        [--tud-det sort/data/TUD-Campus/det.txt --tud-det sort/data/TUD-Stadtmitte/det.txt]

1. Speed: synthetic frames with 5, 20 and 100 moving boxes per frame (seeded), timed for our
   tracker (batched numpy Kalman bank) and the baseline, the same tracker with one filterpy
   ``KalmanFilter`` per track updated in a Python loop, in the same process, best of
   ``--repeats`` runs each, interleaved.
2. TUD-Campus, noisy ground truth as detections (2 px jitter, 10 % missed, one random false
   positive every other frame; seeds 0-4): HOTA / MOTA / IDF1 / IDSW with SORT's settings and
   presence off, versus the defaults (presence on, max_age 10).
3. With ``--tud-det`` (once per sequence), the Faster R-CNN detections shipped with the SORT
   repository (``data/<sequence>/det.txt`` of abewley/sort, not vendored here: GPL repository;
   the sequence is named by the file's folder) run with SORT's settings, with our defaults
   (presence on and off) and with the defaults plus a ByteTrack score split, per sequence and
   over the sequences together (trackeval's combine_sequences: counts summed, as the MOTChallenge
   devkit does); TUD-Campus beside the row the SORT README
   publishes. The ground truth is vendored (tests/data/mot15, from py-motmetrics).

Prints a table and writes JSON (the seed and versions included).
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing

from common.files import atomic_write_json  # noqa: E402
from evaluation.tracking_metrics import evaluate_tracking, evaluate_tracking_together  # noqa: E402
from tracking import MotTable, Sort, detections_by_frame, read_mot  # noqa: E402

MOT15_DIR = ROOT / "tests" / "data" / "mot15"
TUD_GT = MOT15_DIR / "TUD-Campus-gt.txt"
TUD_SEQUENCES = ("TUD-Campus", "TUD-Stadtmitte")
TUD_WIDTH_PX = 640        # both TUD sequences are 640 x 480
# SORT's own: a matched track reported with its Kalman state (report_box "filter"); without it
# (our default since the thirteenth session is the matched detection's box) "SORT settings" read
# MOTA 0.591 on TUD-Campus instead of 0.641 (thirty-sixth session)
SORT_SETTINGS = dict(max_age=1, min_hits=3, iou_threshold=0.3, presence=False, report_box="filter")
# SORT README, "Main Results", TUD-Campus row (MOT devkit, FrRCNN detections).
PUBLISHED_SORT_TUD_CAMPUS = {"MOTA": 0.627, "Recall": 0.685, "Precision": 0.943, "FP": 15, "FN": 113,
                             "IDSW": 6, "MT": 6, "PT": 2, "ML": 0}
# ByteTrack's split (detections under 0.9 only extend confirmed tracks), the threshold picked on
# TUD-Campus alone (thirty-seventh session): not a default, because it is the detector's
# calibration, not the tracker's; on our synthetic sequences it removes 3/4 of the recall (docs/tracking.md)
BYTE_SPLIT = dict(low_below=0.9)


def synthetic_frames(n_objects: int, n_frames: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Boxes moving at constant velocity in a 1920 x 1080 image, bouncing off the borders.

    Returns per frame float64 (N, 6) detections; each box is missed with probability 0.05 and
    jittered by 1 px.
    """
    size = rng.uniform(30, 80, (n_objects, 2))
    pos = rng.uniform(0, 1, (n_objects, 2)) * ([1920, 1080] - size)
    vel = rng.uniform(-3, 3, (n_objects, 2))
    cls = rng.integers(0, 3, n_objects)
    frames = []
    for _ in range(n_frames):
        pos += vel
        out = (pos < 0) | (pos + size > [1920, 1080])
        vel[out] *= -1
        pos = np.clip(pos, 0, [1920, 1080] - size)
        seen = rng.random(n_objects) > 0.05
        p = pos[seen] + rng.normal(0, 1.0, (seen.sum(), 2))
        frames.append(np.column_stack([p, p + size[seen], rng.uniform(0.5, 1, seen.sum()), cls[seen]]))
    return frames


def time_tracker(frames: list[np.ndarray], **config) -> float:
    """Seconds for one fresh tracker to process ``frames``."""
    tracker = Sort(**config)
    t0 = time.perf_counter()
    for f in frames:
        tracker.update(f)
    return time.perf_counter() - t0


def speed(seed: int, n_frames: int, repeats: int) -> list[dict]:
    rows = []
    for n in (5, 20, 100):
        frames = synthetic_frames(n, n_frames, np.random.default_rng(seed))
        best = {"vectorised": np.inf, "filterpy": np.inf}
        for _ in range(repeats):
            for kalman in best:
                best[kalman] = min(best[kalman], time_tracker(frames, kalman=kalman))
        rows.append({"objects": n, "frames": n_frames,
                     "ours_updates_per_s": n_frames / best["vectorised"],
                     "baseline_updates_per_s": n_frames / best["filterpy"]})
    return rows


def track_table(dets: MotTable, num_frames: int, **config) -> tuple[MotTable, float]:
    tracker = Sort(**config)
    frames = list(detections_by_frame(dets, num_frames=num_frames))
    t0 = time.perf_counter()
    out = [(f, tracker.update(d).tracks) for f, d in frames]
    return MotTable.from_tracks(out, with_class=False), num_frames / (time.perf_counter() - t0)


def noisy_gt(gt: MotTable, rng: np.random.Generator) -> MotTable:
    """Ground truth as detections: jitter, 10 % misses, a random false positive per 2 frames."""
    keep = rng.random(len(gt)) > 0.1
    xywh = gt.xywh[keep] + rng.normal(0, 2.0, (keep.sum(), 4)) * [1, 1, 0.5, 0.5]
    n_fp = gt.num_frames // 2
    fp = np.column_stack([rng.uniform(0, 560, n_fp), rng.uniform(0, 300, n_fp), np.full(n_fp, 40.0), np.full(n_fp, 100.0)])
    frame = np.concatenate([gt.frame[keep], rng.integers(1, gt.num_frames + 1, n_fp)])
    n = len(frame)
    return MotTable(frame, np.full(n, -1), np.concatenate([xywh, fp]), rng.uniform(0.5, 1, n),
                    np.full(n, -1), np.full(n, -1.0))


KEYS = ("HOTA", "MOTA", "IDF1", "IDSW", "FP", "FN")


def tud_noisy(seeds: range) -> list[dict]:
    gt = read_mot(TUD_GT)
    rows = []
    for name, config in (("SORT settings, presence off", SORT_SETTINGS), ("defaults (sort.yaml)", {})):
        per_seed = []
        for seed in seeds:
            res, fps = track_table(noisy_gt(gt, np.random.default_rng(seed)), gt.num_frames, **config)
            m = evaluate_tracking(gt, res)
            per_seed.append({k: m[k] for k in KEYS} | {"fps": fps})
        rows.append({"setting": name, "config": config, "seeds": list(seeds),
                     **{k: float(np.mean([s[k] for s in per_seed])) for k in (*KEYS, "fps")}})
    return rows


def read_sort_det(path: Path) -> tuple[MotTable, bool]:
    """A SORT repository det.txt as MOT rows, and whether it held corners.

    The repository's files are MOT rows ``[x, y, w, h]``, except TUD-Stadtmitte's at commit
    d415d6e, whose columns 3-6 hold ``[x1, y1, x2, y2]``; a file is read as corners when some box
    read as a width would reach past 1.1 x the 640 px frame (impossible for this detector, whose
    boxes are clipped to the frame), and then every row must be a valid corner box.
    """
    det = read_mot(path)
    xywh = det.xywh
    if not len(det) or (xywh[:, 0] + xywh[:, 2]).max() <= 1.1 * TUD_WIDTH_PX:
        return det, False
    x1y1, x2y2 = xywh[:, :2], xywh[:, 2:]
    if not (x2y2 > x1y1).all():
        raise ValueError(f"{path}: boxes reach past the {TUD_WIDTH_PX} px frame as [x, y, w, h], and are "
                         "not [x1, y1, x2, y2] either (some x2 <= x1 or y2 <= y1)")
    return dataclasses.replace(det, xywh=np.column_stack([x1y1, x2y2 - x1y1])), True


def _sequence_of(path: Path) -> str:
    for part in reversed(path.absolute().parts):
        if part in TUD_SEQUENCES:
            return part
    raise ValueError(f"{path}: name its sequence by its folder, as the SORT repository does "
                     f"(data/<sequence>/det.txt, <sequence> one of {', '.join(TUD_SEQUENCES)})")


TUD_SETTINGS = (("ours, SORT settings", SORT_SETTINGS), ("ours, defaults", {}),
                ("defaults, presence off", dict(presence=False)), ("defaults + ByteTrack split 0.9", BYTE_SPLIT))
TUD_KEYS = ("MOTA", "IDF1", "HOTA", "Recall", "Precision", "FP", "FN", "IDSW", "MT", "PT", "ML")


def tud_sort_det(paths: list[Path]) -> dict:
    """Our tracker on SORT's detections of the TUD sequences: every setting of TUD_SETTINGS per
    sequence and over them together, beside SORT's published TUD-Campus row."""
    seqs = {}
    for path in paths:
        name = _sequence_of(path)
        if name in seqs:
            raise ValueError(f"{path}: {name} given twice")
        det, corners = read_sort_det(path)
        seqs[name] = (read_mot(MOT15_DIR / f"{name}-gt.txt"), det, str(path), corners)
    out: dict = {"published_sort": {"TUD-Campus": PUBLISHED_SORT_TUD_CAMPUS},
                 "det": {n: {"path": p, "read_as_corners": c} for n, (_, _, p, c) in seqs.items()},
                 "settings": {}}
    keep = (*TUD_KEYS, "TP", "GT_Dets", "Tracker_Dets")
    for label, config in TUD_SETTINGS:
        row, pairs = {}, []
        for name, (gt, det, _, _) in sorted(seqs.items()):
            res, fps = track_table(det, gt.num_frames, **config)
            m = evaluate_tracking(gt, res)
            row[name] = {k: m[k] for k in keep}
            pairs.append((gt, res, gt.num_frames))
            out.setdefault("fps", fps)
        if len(row) > 1:            # trackeval's combine_sequences: counts summed, as the devkit does
            t = evaluate_tracking_together(pairs)
            row["together"] = {k: t[k] for k in keep}
        out["settings"][label] = {"config": config, **row}
    return out


def _fmt(k: str, v: float) -> str:
    if k in ("HOTA", "MOTA", "IDF1", "Recall", "Precision"):
        return f"{100 * v:6.1f}"
    return f"{int(v)}" if float(v).is_integer() else f"{v:6.1f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", type=Path, default=ROOT / "bench" / "tracking.json")
    p.add_argument("--frames", type=int, default=300, help="frames per speed run")
    p.add_argument("--repeats", type=int, default=3, help="speed runs per tracker (best is kept)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tud-det", type=Path, action="append", default=[],
                   help="SORT repo's data/TUD-Campus/det.txt or data/TUD-Stadtmitte/det.txt (repeat for both)")
    args = p.parse_args(argv)

    result: dict = {"seed": args.seed, "python": platform.python_version(), "numpy": np.__version__,
                    "machine": platform.machine(), "processor": platform.processor() or "unknown"}
    result["speed"] = speed(args.seed, args.frames, args.repeats)
    print(f"{'objects/frame':>13} {'ours upd/s':>11} {'baseline upd/s':>15} {'speed-up':>9}")
    for r in result["speed"]:
        print(f"{r['objects']:>13} {r['ours_updates_per_s']:>11.0f} {r['baseline_updates_per_s']:>15.0f} "
              f"{r['ours_updates_per_s'] / r['baseline_updates_per_s']:>8.1f}x")

    result["tud_campus_noisy_gt"] = tud_noisy(range(args.seed, args.seed + 5))
    print("\nTUD-Campus, noisy ground truth as detections (mean of 5 seeds)")
    print(f"{'setting':<30}" + "".join(f"{k:>7}" for k in (*KEYS, "fps")))
    for r in result["tud_campus_noisy_gt"]:
        print(f"{r['setting']:<30}" + "".join(f"{_fmt(k, r[k]):>7}" for k in KEYS) + f"{r['fps']:>7.0f}")

    if args.tud_det:
        r = result["tud_sort_det"] = tud_sort_det(args.tud_det)
        print(f"\nTUD, SORT's FrRCNN detections ({r['fps']:.0f} frames/s: SORT settings on the first sequence)")
        print(f"{'':<34}{'sequence':<16}" + "".join(f"{k:>10}" for k in TUD_KEYS))
        for label, row in r["settings"].items():
            for name, m in ((n, m) for n, m in row.items() if n != "config"):
                print(f"{label:<34}{name:<16}" + "".join(f"{_fmt(k, m[k]) if k in m else '-':>10}" for k in TUD_KEYS))
        pub = r["published_sort"]["TUD-Campus"]
        print(f"{'published SORT (README)':<34}{'TUD-Campus':<16}"
              + "".join(f"{_fmt(k, pub[k]) if k in pub else '-':>10}" for k in TUD_KEYS))

    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, result)
    print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
