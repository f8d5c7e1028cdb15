"""Do the tool tips get positive anchors in training? The detector's own label assignment, counted.

ultralytics trains its head with the task-aligned assigner (TAL, Feng et al. 2021): each
ground-truth box takes its ``topk`` (10) best-aligned anchor points among those whose centre
lies inside it, and an anchor point claimed by two boxes is given to the one its predicted box
overlaps most (``TaskAlignedAssigner.select_highest_overlaps``). A tool tip's box is small and
often lies inside a peg's box (the jaws on the ring's wall, a ring carried in them) or over a
pole's: its few anchor points are then contested by a larger box that the network already
predicts well, and FCOS (Tian et al. 2019) gives such an ambiguous point to the *smaller* box
for this reason.

This runs the training loss's assignment, as it happens in training (the model's own
predictions; batch-norm frozen, no gradient), on a dataset split's frames letterboxed to
``--imgsz``, and counts per ground-truth box the anchor points it had as candidates and the
ones it kept after the contests, and the best IoU of a kept anchor's predicted box with it
(TAL scales the box's class targets, and so the weight of its box loss, by that IoU), split into tool tips touching another class's box (at a peg
or a pole; ``evaluation.fp_rates.touching_other_class``) and tips clear of them, with pegs and
poles for comparison.

    python benchmarks/probe_tool_assignment.py --data DIR [--split test] [--weights W]
        [--imgsz 576] [--images 100] [--assign tal|smallest] [--json bench/tool_assignment.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common.boxes import xywh_to_xyxy
from common.files import atomic_write_json
from evaluation.fp_rates import touching_other_class
from vision.training.assignment import ASSIGNERS

NAMES = {1: "peg", 2: "pole", 3: "tool"}       # COCO category ids


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="a dataset written by `asap generate peg`")
    ap.add_argument("--split", default="test")
    ap.add_argument("--weights", type=Path, default=None, help="detector weights (default: the shipped ones)")
    ap.add_argument("--imgsz", type=int, default=576, help="training size the frames are letterboxed to")
    ap.add_argument("--assign", choices=ASSIGNERS, default="tal",
                    help="the assigner whose contests are counted (vision/training/assignment.py)")
    ap.add_argument("--images", type=int, default=100, help="frames to look at (the first N with a tool)")
    ap.add_argument("--json", type=Path, default=Path("bench/tool_assignment.json"))
    args = ap.parse_args(argv)
    ann_file = args.data / "annotations" / f"{args.split}.json"
    if not ann_file.is_file():
        raise SystemExit(f"error: {ann_file} not found: --data must be a dataset with a {args.split!r} split")
    import cv2

    from vision.torch_env import import_torch

    torch = import_torch()
    from vision.ultralytics_env import import_ultralytics

    import_ultralytics()
    from ultralytics.cfg import get_cfg
    from ultralytics.data.augment import LetterBox

    from vision.detector import default_weights, load_yolo
    from vision.training.assignment import install_assigner

    model = load_yolo(args.weights or default_weights()).model.float()
    model.args = get_cfg()                                  # the loss's gains (box, cls, dfl)
    model.train()
    for m in model.modules():                               # train-mode head, statistics untouched
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    install_assigner(model, args.assign)
    if getattr(model, "criterion", None) is None:
        model.criterion = model.init_criterion()
    criterion = model.criterion
    caught = {}
    resolve = criterion.assigner.select_highest_overlaps

    def spy(mask_pos, overlaps, n_max_boxes, align_metric):
        caught["before"], caught["iou"] = mask_pos.clone(), overlaps.clone()
        out = resolve(mask_pos, overlaps, n_max_boxes, align_metric)
        caught["after"] = out[2].clone()
        return out

    criterion.assigner.select_highest_overlaps = spy
    coco = json.loads(ann_file.read_text())
    by_image: dict[int, list[dict]] = {}
    for a in coco["annotations"]:
        by_image.setdefault(a["image_id"], []).append(a)
    letterbox = LetterBox((args.imgsz, args.imgsz), auto=False, scale_fill=False, scaleup=True)
    rows = []
    done = 0
    for im in coco["images"]:
        anns = [a for a in by_image.get(im["id"], []) if a["bbox"][2] > 1 and a["bbox"][3] > 1]
        if not any(a["category_id"] == 3 for a in anns):
            continue
        if done >= args.images:
            break
        done += 1
        bgr = cv2.imread(str(args.data / im["file_name"]))
        h0, w0 = bgr.shape[:2]
        r = min(args.imgsz / h0, args.imgsz / w0)
        pad = (round((args.imgsz - round(w0 * r)) / 2 - 0.1), round((args.imgsz - round(h0 * r)) / 2 - 0.1))  # LetterBox's
        img = letterbox(image=bgr)
        xyxy = xywh_to_xyxy([a["bbox"] for a in anns]) * r + np.array([*pad, *pad])
        xywh = np.concatenate([(xyxy[:, :2] + xyxy[:, 2:]) / 2, xyxy[:, 2:] - xyxy[:, :2]], 1) / args.imgsz
        cats = np.array([a["category_id"] for a in anns])
        touching = touching_other_class(xywh_to_xyxy([a["bbox"] for a in anns]), cats)
        batch = {"img": torch.from_numpy(img[..., ::-1].transpose(2, 0, 1).copy()).float()[None] / 255,
                 "batch_idx": torch.zeros(len(anns)), "cls": torch.tensor(cats - 1, dtype=torch.float32)[:, None],
                 "bboxes": torch.tensor(xywh, dtype=torch.float32)}
        with torch.no_grad():
            model.loss(batch)
        before = caught["before"][0].sum(-1).numpy()       # (n_boxes,) candidate anchor points
        after = caught["after"][0].sum(-1).numpy()         # ... kept after the contests
        # the best IoU of a kept anchor's predicted box with its box: TAL scales the box's class
        # targets (and so the weight of its box loss) by it
        best_iou = (caught["iou"][0] * caught["after"][0]).amax(-1).numpy()
        for k, a in enumerate(anns):
            rows.append({"class": NAMES[a["category_id"]], "touching": bool(touching[k]),
                         "area_px": float(a["area"]), "before": int(before[k]), "after": int(after[k]),
                         "best_iou": float(best_iou[k])})

    def summary(sel):
        if not sel:
            return {"n": 0}
        b, a = np.array([r["before"] for r in sel]), np.array([r["after"] for r in sel])
        return {"n": len(sel), "candidates_mean": round(float(b.mean()), 2), "kept_mean": round(float(a.mean()), 2),
                "kept_share": round(float(a.sum() / max(b.sum(), 1)), 3),
                "with_none_kept": round(float(np.mean(a == 0)), 3),
                "best_iou_p25_50_75": np.round(np.percentile([r["best_iou"] for r in sel], [25, 50, 75]), 3).tolist()}

    groups = {"tool, touching another class": [r for r in rows if r["class"] == "tool" and r["touching"]],
              "tool, clear of other classes": [r for r in rows if r["class"] == "tool" and not r["touching"]],
              "peg": [r for r in rows if r["class"] == "peg"], "pole": [r for r in rows if r["class"] == "pole"]}
    out = {"benchmark": "tool_assignment", "data": str(args.data), "split": args.split, "imgsz": args.imgsz,
           "weights": str(args.weights or default_weights()), "images": done, "assign": args.assign,
           "groups": {name: summary(sel) for name, sel in groups.items()}}
    for name, s in out["groups"].items():
        print(f"{name:30s} {s}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
