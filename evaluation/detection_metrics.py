"""Detection and mask AP per class and per turbulence level, through pycocotools' COCOeval.

Inputs are our COCO ground-truth files (images carry a ``turbulence`` field) and detections in
the COCO results format (``asap detect`` writes them). AP50 is COCOeval's AP at IoU 0.5,
AP50-95 the mean over IoU 0.50:0.05:0.95, both with 101-point interpolation and up to 100
detections per image.
"""

from __future__ import annotations

import contextlib
import copy
import io
from collections import defaultdict


from vision.detector import CLASS_NAMES

CATEGORY_NAMES = {i + 1: name for i, name in enumerate(CLASS_NAMES)}   # COCO category ids


def turbulence_groups(images: list[dict], max_levels: int = 8) -> dict[str, list[int]]:
    """Image ids grouped by turbulence: exact levels (2 decimals) if few, else 0.25-wide bins."""
    levels = defaultdict(list)
    for im in images:
        levels[round(float(im.get("turbulence", 0.0)), 2)].append(im["id"])
    if len(levels) <= max_levels:
        return {f"{k:.2f}": v for k, v in sorted(levels.items())}
    bins = defaultdict(list)
    for im in images:
        t = float(im.get("turbulence", 0.0))
        lo = min(int(t / 0.25), 3) * 0.25
        bins[f"{lo:.2f}-{lo + 0.25:.2f}"].append(im["id"])
    return dict(sorted(bins.items()))


def _coco_eval(gt, dt, iou_type: str, img_ids: list[int], cat_ids: list[int]) -> tuple[float, float]:
    from pycocotools.cocoeval import COCOeval

    ev = COCOeval(gt, dt, iou_type)
    ev.params.imgIds = img_ids
    ev.params.catIds = cat_ids
    with contextlib.redirect_stdout(io.StringIO()):
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    ap, ap50 = float(ev.stats[0]), float(ev.stats[1])
    # COCOeval reports -1 where there is no ground truth of the category
    return (ap50 if ap50 >= 0 else float("nan")), (ap if ap >= 0 else float("nan"))


def merge_coco(parts: list[tuple[dict, list[dict]]]) -> tuple[dict, list[dict]]:
    """One COCO ground truth and one results list from several (ground truth, detections)
    pairs (several datasets evaluated together): each part's image ids are shifted past the
    previous parts' largest id, so that they stay distinct, and annotation ids run 1..N.

    Returns:
        (ground-truth dict with images, annotations and the last part's categories, detections).
    """
    merged: dict = {"images": [], "annotations": [], "categories": None}
    dets: list[dict] = []
    offset = 0
    for gt, part_dets in parts:
        for im in gt["images"]:
            merged["images"].append({**im, "id": im["id"] + offset})
        for a in gt["annotations"]:
            merged["annotations"].append({**a, "id": len(merged["annotations"]) + 1, "image_id": a["image_id"] + offset})
        merged["categories"] = gt["categories"]
        dets += [{**d, "image_id": d["image_id"] + offset} for d in part_dets]
        offset += max((im["id"] for im in gt["images"]), default=0)
    return merged, dets


def evaluate_detections(gt_dict: dict, detections: list[dict], *, masks: bool = False) -> dict:
    """AP per turbulence level and class.

    Args:
        gt_dict: a COCO ground-truth dict (one of our ``annotations/<split>.json``).
        detections: COCO results (image_id, category_id, bbox xywh, score[, segmentation]).
        masks: also compute mask AP (needs ``segmentation`` in every detection).
    Returns:
        ``{"levels": {level: {"images": n, "bbox": {"all"|class: {"AP50", "AP50_95"}},
        "segm": ...}}, "overall": {...}}`` with NaN where a class has no ground truth.
    """
    from pycocotools.coco import COCO

    gt = COCO()
    gt.dataset = copy.deepcopy(gt_dict)
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
    known = {im["id"] for im in gt_dict["images"]}
    dets = [d for d in detections if d["image_id"] in known]
    if masks and any("segmentation" not in d for d in dets):
        raise ValueError("mask AP needs a 'segmentation' in every detection (run asap detect --masks)")
    groups = {"all": [im["id"] for im in gt_dict["images"]], **turbulence_groups(gt_dict["images"])}
    cat_ids = sorted(CATEGORY_NAMES)
    result: dict = {"levels": {}}
    if not dets:
        # nothing detected: AP 0 where there is ground truth, NaN where there is none (as COCOeval)
        for level, ids in groups.items():
            idset = set(ids)
            present = {a["category_id"] for a in gt_dict["annotations"] if a["image_id"] in idset}
            per = {CATEGORY_NAMES[c]: ({"AP50": 0.0, "AP50_95": 0.0} if c in present
                                       else {"AP50": float("nan"), "AP50_95": float("nan")}) for c in cat_ids}
            per["all"] = {"AP50": 0.0, "AP50_95": 0.0} if present else {"AP50": float("nan"), "AP50_95": float("nan")}
            entry = {"images": len(ids), "bbox": per}
            if masks:
                entry["segm"] = per
            result["levels"][level] = entry
        result["overall"] = result["levels"].pop("all")
        return result
    with contextlib.redirect_stdout(io.StringIO()):
        dt = gt.loadRes(copy.deepcopy(dets))
    for level, ids in groups.items():
        entry = {"images": len(ids)}
        for iou_type in (["bbox", "segm"] if masks else ["bbox"]):
            per = {}
            ap50, ap = _coco_eval(gt, dt, iou_type, ids, cat_ids)
            per["all"] = {"AP50": ap50, "AP50_95": ap}
            for cid in cat_ids:
                ap50, ap = _coco_eval(gt, dt, iou_type, ids, [cid])
                per[CATEGORY_NAMES[cid]] = {"AP50": ap50, "AP50_95": ap}
            entry[iou_type] = per
        result["levels"][level] = entry
    result["overall"] = result["levels"].pop("all")
    return result


def format_table(result: dict, title: str = "detection") -> str:
    """A plain-text table: one row per level and class."""
    rows = [title, f"{'level':>10} {'class':>6} {'images':>6} {'AP50':>7} {'AP50-95':>8}" +
            (f" {'maskAP50':>9}" if any("segm" in e for e in result["levels"].values()) else "")]
    entries = list(result["levels"].items()) + [("overall", result["overall"])]
    for level, e in entries:
        for name in ["all", *CATEGORY_NAMES.values()]:
            b = e["bbox"][name]
            line = f"{level:>10} {name:>6} {e['images']:>6} {b['AP50']:>7.3f} {b['AP50_95']:>8.3f}"
            if "segm" in e:
                line += f" {e['segm'][name]['AP50']:>9.3f}"
            rows.append(line)
    return "\n".join(rows)


def write_reports(result: dict, out_dir, json_path=None) -> None:
    """detection.json, detection.csv (level, class, images, AP50, AP50_95[, mask_AP50]) and detection.md."""
    from pathlib import Path

    from common.files import atomic_write_json, atomic_write_text, json_safe

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(json_path) if json_path else out_dir / "detection.json", json_safe(result))
    has_segm = "segm" in result["overall"]
    lines = ["level,class,images,AP50,AP50_95" + (",mask_AP50" if has_segm else "")]
    for level, e in list(result["levels"].items()) + [("overall", result["overall"])]:
        for name in ["all", *CATEGORY_NAMES.values()]:
            b = e["bbox"][name]
            row = f"{level},{name},{e['images']},{b['AP50']:.4f},{b['AP50_95']:.4f}"
            if has_segm:
                row += f",{e['segm'][name]['AP50']:.4f}"
            lines.append(row)
    atomic_write_text(out_dir / "detection.csv", "\n".join(lines) + "\n")
    atomic_write_text(out_dir / "detection.md", "```\n" + format_table(result) + "\n```\n")
