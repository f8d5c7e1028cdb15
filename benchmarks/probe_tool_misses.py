"""Which tool tips a detector (the shipped one by default) misses, and how it boxes the ones it half finds.

Runs the detector (score >= 0.01) on every frame of a dataset split and matches each
ground-truth tool (COCO box; pose from ``poses/``) to the best-scored tool detection at IoU >=
0.5, 0.3 and 0.1. Reports recall at the detector's threshold per group: visible fraction, box
area, the tip's height over the board, and whether the image behind the tip is the board or
what lies beyond it (the camera ray through the tip meets the board plane outside the board).
For the detections that overlap a tool only at IoU 0.1-0.5, and for those at 0.5 or more:
their score, box area against the truth's, and centre shift up the shaft's image (px; the
shaft's direction from the tool's pose) and across it.

On a dataset of sequences (``asap generate peg --sequence``, the FP sweep's test sets) also
per phase of the pick-and-place (approach, descend, close jaws, lift, transfer, lower, open
jaws, retreat: ``synthetic.sequence.PHASES``), and on any dataset per contact: the tip's box
touching another class's true box (at a peg or a pole; the FP sweep's ``recall_by_contact``)
or clear of them, and, touching, per phase.

Also: for the tips with >= 75 % visible, their best IoU-0.5 score's percentiles, and how many
of those missed at the threshold carry another class's box (IoU >= 0.3, at the threshold).

    python benchmarks/probe_tool_misses.py --data DIR [--split test] [--weights W [--imgsz S]]
        [--json bench/tool_misses.json]

A dataset of fresh frames: ``asap generate peg --frames 300 --seed 9740 --turbulence 1 --split
test --out DIR``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common.boxes import iou_matrix, xywh_to_xyxy
from common.files import atomic_write_json
from evaluation.fp_rates import touching_other_class
from synthetic.sequence import PHASES, phase_index

TOOL_CATEGORY_ID = 3            # COCO id of the tool class (class 2 + 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="a dataset written by `asap generate peg`")
    ap.add_argument("--split", default="test")
    ap.add_argument("--weights", type=Path, default=None, help="detector weights (default: the shipped ones)")
    ap.add_argument("--imgsz", type=int, default=None, help="inference size (default: the weights' own)")
    ap.add_argument("--json", type=Path, default=Path("bench/tool_misses.json"))
    args = ap.parse_args(argv)
    ann_file = args.data / "annotations" / f"{args.split}.json"
    if not ann_file.is_file():
        raise SystemExit(f"error: {ann_file} not found: --data must be a dataset with a {args.split!r} split")
    import cv2

    from vision.torch_env import import_torch

    import_torch()
    from vision.detector import Detector

    detector = Detector(args.weights, imgsz=args.imgsz)
    coco = json.loads(ann_file.read_text())
    board = None
    by_image: dict[int, list[dict]] = {}
    for a in coco["annotations"]:
        by_image.setdefault(a["image_id"], []).append(a)
    tools = {i: t for i, anns in by_image.items() if (t := [a for a in anns if a["category_id"] == TOOL_CATEGORY_ID])}
    touching: dict[int, bool] = {}          # annotation id -> its box touches another class's
    for anns in by_image.values():
        near = touching_other_class(xywh_to_xyxy([a["bbox"] for a in anns]), np.array([a["category_id"] for a in anns]))
        touching.update({a["id"]: bool(t) for a, t in zip(anns, near)})
    meta = json.loads((args.data / "meta.json").read_text())
    n_seq = meta.get("frames_per_sequence") if meta.get("sequence") else None
    board = np.array(meta["config"]["board"]["size"]) / 2
    rows, boxes = [], []
    for im in coco["images"]:
        if im["id"] not in tools:
            continue
        rgb = cv2.imread(str(args.data / im["file_name"]))[..., ::-1]
        pose = json.loads((args.data / "poses" / args.split / f"{Path(im['file_name']).stem}.json").read_text())
        K, T_world_cam = np.array(pose["camera"]["K"]), np.array(pose["T_world_cam"])
        objects = {o["instance_id"]: o for o in pose["objects"]}
        dets = detector.predict(rgb, conf=0.01)
        keep = dets.classes == 2
        det_boxes, scores = dets.boxes[keep], dets.scores[keep]
        others = dets.boxes[~keep & (dets.scores >= detector.conf)]
        for a in tools[im["id"]]:
            x, y, w, h = a["bbox"]
            gt = np.array([x, y, x + w, y + h])
            ious = iou_matrix(gt[None], det_boxes)[0]
            best = {t: float(max(scores[ious >= t], default=0.0)) for t in (0.5, 0.3, 0.1)}
            obj = objects[a["instance_id"]]
            T_cam_obj, tip = np.array(obj["T_cam_obj"]), np.array(obj["T_world_obj"])[:3, 3]
            ray = tip - T_world_cam[:3, 3]
            hit = T_world_cam[:3, 3] - ray * T_world_cam[2, 3] / ray[2] if ray[2] < 0 else np.full(3, np.inf)
            rows.append({"score_iou50": best[0.5], "score_iou30": best[0.3], "score_iou10": best[0.1],
                         "visible_fraction": a["visible_fraction"], "area_px": a["area"], "tip_height_m": float(tip[2]),
                         "behind_is_board": bool(np.all(np.abs(hit[:2]) < board)),
                         "touching": touching[a["id"]],
                         "phase": PHASES[phase_index(im["frame_in_sequence"], n_seq)] if n_seq else None,
                         "other_class_there": bool(len(others) and iou_matrix(gt[None], others)[0].max() >= 0.3)})
            if len(ious) and ious.max() >= 0.1:
                k = int(np.argmax(np.where(ious >= 0.1, scores + 1e-3, 0.0)))
                p0 = K @ T_cam_obj[:3, 3]
                p1 = K @ (T_cam_obj[:3, 3] + 0.02 * T_cam_obj[:3, 2])
                up = p1[:2] / p1[2] - p0[:2] / p0[2]
                up /= max(float(np.linalg.norm(up)), 1e-9)
                b = det_boxes[k]
                shift = (b[:2] + b[2:]) / 2 - (gt[:2] + gt[2:]) / 2
                boxes.append({"iou": float(ious[k]), "score": float(scores[k]),
                              "area_ratio": float(np.prod(b[2:] - b[:2]) / max(w * h, 1e-9)),
                              "shift_up_shaft_px": float(shift @ up), "shift_across_px": float(shift @ [-up[1], up[0]])})
    conf = detector.conf

    def recall(group):
        return {**{f"iou{t}": f"{sum(r[f'score_iou{t}'] >= conf for r in group)}/{len(group)}" for t in (50, 30, 10)},
                "visible_median": round(float(np.median([r["visible_fraction"] for r in group])), 2) if group else None}

    groups = {"all": lambda r: True, "visible < 0.5": lambda r: r["visible_fraction"] < 0.5,
              "visible >= 0.5": lambda r: r["visible_fraction"] >= 0.5, "area < 200 px": lambda r: r["area_px"] < 200,
              "area 200-600 px": lambda r: 200 <= r["area_px"] < 600, "area >= 600 px": lambda r: r["area_px"] >= 600,
              "tip < 3 cm over the board": lambda r: r["tip_height_m"] < 0.03,
              "tip >= 3 cm": lambda r: r["tip_height_m"] >= 0.03,
              "board behind the tip": lambda r: r["behind_is_board"], "beyond the board behind it": lambda r: not r["behind_is_board"],
              "touching another class": lambda r: r["touching"], "clear of other classes": lambda r: not r["touching"],
              "touching, tip < 3 cm": lambda r: r["touching"] and r["tip_height_m"] < 0.03,
              "touching, tip >= 3 cm (carrying?)": lambda r: r["touching"] and r["tip_height_m"] >= 0.03}
    if n_seq:
        for name in PHASES:
            groups[f"phase {name}"] = lambda r, name=name: r["phase"] == name
        for name in PHASES:
            groups[f"touching, phase {name}"] = lambda r, name=name: r["touching"] and r["phase"] == name
    out = {"benchmark": "tool_misses", "data": str(args.data), "split": args.split, "detector_conf": conf,
           "tools": len(rows), "recall_at_conf": {name: recall([r for r in rows if f(r)]) for name, f in groups.items()},
           "score_histogram_iou50": np.histogram([r["score_iou50"] for r in rows],
                                                 [0, 0.01, 0.05, 0.1, 0.15, 0.25, 0.4, 0.6, 0.8, 1])[0].tolist(),
           "boxes": {}}
    seen = [r for r in rows if r["visible_fraction"] >= 0.75]
    missed = [r for r in seen if r["score_iou50"] < conf]
    out["visible_75"] = {"n": len(seen), "score_iou50_p10_25_50_75_90": np.round(np.percentile(
        [r["score_iou50"] for r in seen], [10, 25, 50, 75, 90]), 3).tolist() if seen else [],
        "missed": len(missed), "missed_with_another_class_there": sum(r["other_class_there"] for r in missed)}
    for name, lo, hi in (("iou 0.1-0.5", 0.1, 0.5), ("iou >= 0.5", 0.5, 1.01)):
        sel = [b for b in boxes if lo <= b["iou"] < hi]
        out["boxes"][name] = {"n": len(sel), **{k: np.round(np.percentile([b[k] for b in sel], [10, 50, 90]), 2).tolist()
                                                for k in ("score", "area_ratio", "shift_up_shaft_px", "shift_across_px")}
                              } if sel else {"n": 0}
    for name, r in out["recall_at_conf"].items():
        print(f"{name:30s} recall at {conf}: IoU 0.5 {r['iou50']}, 0.3 {r['iou30']}, 0.1 {r['iou10']}; "
              f"visible median {r['visible_median']}")
    for name, b in out["boxes"].items():
        print(f"detections at {name}: {b} (p10, median, p90)")
    print(f"tips >= 75 % visible: {out['visible_75']}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
