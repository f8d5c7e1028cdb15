"""Detection and mask AP per class and per turbulence level, through pycocotools' COCOeval.

Inputs are our COCO ground-truth files (images carry a ``turbulence`` field) and detections in
the COCO results format (``asap detect`` writes them). AP50 is COCOeval's AP at IoU 0.5,
AP50-95 the mean over IoU 0.50:0.05:0.95, both with 101-point interpolation and up to 100
detections per image.

95 % intervals on AP50 (``bootstrap``): the images are resampled with replacement, by
sequence where they carry one (the frames of a sequence are not independent); the matches of
the COCOeval that gave the AP are reused, and each resample's AP is COCOeval's accumulation
of those matches with every image weighted by how often it was drawn (``weighted_ap50``); the
interval is the 2.5 and 97.5 percentiles.
"""

from __future__ import annotations

import contextlib
import copy
import io
from collections import defaultdict

import numpy as np

from common.classes import TASK_CATEGORIES
from vision.detector import CLASS_NAMES

CATEGORY_NAMES = {i + 1: name for i, name in enumerate(CLASS_NAMES)}   # the peg task's COCO category ids


def task_category_names(gt_dict: dict) -> dict[int, str]:
    """COCO category id -> name of the classes a ground truth's task has: a skin dataset
    declares the global list up to ``burn`` but holds only tool, skin and burn."""
    declared = {c["id"]: c["name"] for c in gt_dict.get("categories", [])} or CATEGORY_NAMES
    task = "skin" if {"skin", "burn"} & set(declared.values()) else "peg"
    return {cid: name for cid, name in sorted(declared.items()) if name in TASK_CATEGORIES[task]}


def _class_names(result: dict) -> list[str]:
    """The classes of an :func:`evaluate_detections` result, in id order."""
    return [n for n in result["overall"]["bbox"] if n != "all"]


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


def coco_eval(gt, dt, iou_type: str, img_ids: list[int], cat_ids: list[int]):
    """A COCOeval over ``img_ids`` and ``cat_ids``, evaluated and accumulated (its standard
    parameters: IoU 0.50:0.05:0.95, four area ranges, up to 100 detections per image)."""
    from pycocotools.cocoeval import COCOeval

    ev = COCOeval(gt, dt, iou_type)
    ev.params.imgIds = img_ids
    ev.params.catIds = cat_ids
    with contextlib.redirect_stdout(io.StringIO()):
        ev.evaluate()
        ev.accumulate()
    return ev


def _i50(ev) -> int:
    return int(np.argmin(np.abs(ev.params.iouThrs - 0.5)))


def _aps(ev) -> dict:
    """{category id or "all": (AP50, AP50-95)} of an accumulated COCOeval: a class's figures are
    its slice of the precision array, "all" the mean over the classes with ground truth
    (``summarize``'s numbers; NaN where COCOeval has -1, no ground truth)."""
    # precision (T iou thresholds, R recall thresholds, K classes, A areas, M max dets): area
    # "all" and 100 detections, as summarize's AP and AP50
    prec = ev.eval["precision"][:, :, :, 0, -1]
    i50 = _i50(ev)

    def mean(a: np.ndarray) -> float:
        valid = a[a > -1]
        return float(valid.mean()) if valid.size else float("nan")

    out = {cid: (mean(prec[i50, :, k]), mean(prec[:, :, k])) for k, cid in enumerate(ev.params.catIds)}
    out["all"] = (mean(prec[i50]), mean(prec))
    return out


def sampling_units(images: list[dict], img_ids: list[int]) -> list[list[int]]:
    """Positions in ``img_ids`` grouped into the bootstrap's resampling units: one unit per
    sequence (images with the same ``sequence``), every image without one its own unit."""
    by_id = {im["id"]: im for im in images}
    units: dict = {}
    for pos, i in enumerate(img_ids):
        seq = by_id[i].get("sequence")
        units.setdefault(("seq", seq) if seq is not None else ("img", i), []).append(pos)
    return list(units.values())


def _match_tables(ev) -> tuple[list[dict], np.ndarray]:
    """The matches of an evaluated COCOeval at IoU 0.5 (area "all", 100 detections per image),
    per category: the detections of all images in descending score order as (image position,
    true positive, false positive) and each image's count of ground truth that is not ignored;
    and the recall thresholds (COCOeval's 101)."""
    p = ev.params
    n_img, n_area, i50 = len(p.imgIds), len(p.areaRng), _i50(ev)
    tables = []
    for k in range(len(p.catIds)):
        scores, tp, fp, pos_of, n_gt = [], [], [], [], np.zeros(n_img)
        for pos in range(n_img):
            e = ev.evalImgs[k * n_area * n_img + pos]       # evaluate's layout: class, area, image; area 0 is "all"
            if e is None:
                continue
            matched = e["dtMatches"][i50] > 0
            ignored = e["dtIgnore"][i50].astype(bool)
            scores.append(np.asarray(e["dtScores"], float))
            tp.append(matched & ~ignored)
            fp.append(~matched & ~ignored)
            pos_of.append(np.full(len(matched), pos))
            n_gt[pos] = np.count_nonzero(np.asarray(e["gtIgnore"]) == 0)
        cat = lambda parts, dtype: np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)   # noqa: E731
        order = np.argsort(-cat(scores, float), kind="mergesort")
        tables.append({"tp": cat(tp, float)[order], "fp": cat(fp, float)[order], "pos": cat(pos_of, int)[order],
                       "n_gt": n_gt})
    return tables, p.recThrs


def weighted_ap50(table: dict, weights: np.ndarray, rec_thrs: np.ndarray) -> float:
    """COCOeval's AP50 of one category (its ``accumulate``: precision made monotone, read at the
    recall thresholds) with every image counted ``weights[position]`` times (a bootstrap
    resample; all ones: the AP itself, up to the order of equal scores). NaN without ground truth."""
    n_gt = float(table["n_gt"] @ weights)
    if n_gt == 0:
        return float("nan")
    w = weights[table["pos"]]
    tps, fps = np.cumsum(table["tp"] * w), np.cumsum(table["fp"] * w)
    if len(tps) == 0:
        return 0.0
    recall = tps / n_gt
    precision = np.maximum.accumulate((tps / (tps + fps + np.spacing(1)))[::-1])[::-1]
    idx = np.searchsorted(recall, rec_thrs, side="left")
    return float(np.where(idx < len(precision), precision[np.minimum(idx, len(precision) - 1)], 0.0).mean())


def ap50_intervals(ev, units: list[list[int]], *, resamples: int, rng: np.random.Generator) -> dict:
    """Bootstrap 95 % intervals of AP50 from an evaluated COCOeval (its matches are reused),
    {category id or "all": [lo, hi]}. ``units``: positions in its image ids (``sampling_units``).
    A resample draws ``len(units)`` units with replacement; a class without ground truth in a
    resample's images is left out of that resample (its interval: NaN if it never has any);
    "all" is the mean over the classes, as COCOeval's."""
    tables, rec_thrs = _match_tables(ev)
    cat_ids = ev.params.catIds
    unit_of = np.zeros(len(ev.params.imgIds), int)
    for u, positions in enumerate(units):
        unit_of[positions] = u
    draws: dict = {c: [] for c in [*cat_ids, "all"]}
    for _ in range(resamples):
        weights = np.bincount(rng.integers(0, len(units), len(units)), minlength=len(units))[unit_of].astype(float)
        aps = [weighted_ap50(t, weights, rec_thrs) for t in tables]
        for c, v in zip(cat_ids, aps):
            draws[c].append(v)
        valid = [v for v in aps if v == v]
        draws["all"].append(float(np.mean(valid)) if valid else float("nan"))
    out = {}
    for c, vals in draws.items():
        v = np.array([x for x in vals if x == x])
        out[c] = [float(np.percentile(v, 2.5)), float(np.percentile(v, 97.5))] if len(v) else [float("nan")] * 2
    return out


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


def evaluate_detections(gt_dict: dict, detections: list[dict], *, masks: bool = False, bootstrap: int = 0,
                        seed: int = 0) -> dict:
    """AP per turbulence level and class.

    Args:
        gt_dict: a COCO ground-truth dict (one of our ``annotations/<split>.json``).
        detections: COCO results (image_id, category_id, bbox xywh, score[, segmentation]).
        masks: also compute mask AP (needs ``segmentation`` in every detection).
        bootstrap: resamples for 95 % intervals on AP50 (0: none); ``seed`` seeds them.
    Returns:
        ``{"levels": {level: {"images": n, "units": resampling units, "bbox": {"all"|class:
        {"AP50", "AP50_95"[, "AP50_ci95": [lo, hi]]}}, "segm": ...}}, "overall": {...}}`` with
        NaN where a class has no ground truth.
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
    names = task_category_names(gt_dict)
    cat_ids = sorted(names)
    result: dict = {"levels": {}}
    if not dets:
        # nothing detected: AP 0 where there is ground truth, NaN where there is none (as COCOeval)
        for level, ids in groups.items():
            idset = set(ids)
            present = {a["category_id"] for a in gt_dict["annotations"] if a["image_id"] in idset}
            per = {names[c]: ({"AP50": 0.0, "AP50_95": 0.0} if c in present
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
    rng = np.random.default_rng(seed)
    for level, ids in groups.items():
        same = next((e for lv, e in result["levels"].items() if groups[lv] == ids), None)
        if same is not None:            # one turbulence level: "all" is that level's images
            result["levels"][level] = copy.deepcopy(same)
            continue
        units = sampling_units(gt_dict["images"], ids)
        entry = {"images": len(ids), "units": len(units)}
        for iou_type in (["bbox", "segm"] if masks else ["bbox"]):
            ev = coco_eval(gt, dt, iou_type, ids, cat_ids)
            aps = _aps(ev)
            per = {"all": dict(zip(("AP50", "AP50_95"), aps["all"]))}
            for cid in cat_ids:
                per[names[cid]] = dict(zip(("AP50", "AP50_95"), aps[cid]))
            if bootstrap > 0:
                ci = ap50_intervals(ev, units, resamples=bootstrap, rng=rng)
                per["all"]["AP50_ci95"] = ci["all"]
                for cid in cat_ids:
                    per[names[cid]]["AP50_ci95"] = ci[cid]
            entry[iou_type] = per
        result["levels"][level] = entry
    if bootstrap > 0:
        result["bootstrap"] = {"resamples": bootstrap, "seed": seed, "unit": "sequence, else image"}
    result["overall"] = result["levels"].pop("all")
    return result


def _ci(entry: dict) -> str:
    lo, hi = entry.get("AP50_ci95", (None, None))
    return f"{lo:.3f}-{hi:.3f}" if lo is not None and lo == lo else "-"


def format_table(result: dict, title: str = "detection") -> str:
    """A plain-text table: one row per level and class (with the AP50 intervals if bootstrapped)."""
    segm = any("segm" in e for e in result["levels"].values())
    cis = "bootstrap" in result
    rows = [title, f"{'level':>10} {'class':>6} {'images':>6} {'AP50':>7}" + (f" {'95% CI':>11}" if cis else "")
            + f" {'AP50-95':>8}" + (f" {'maskAP50':>9}" if segm else "") + (f" {'95% CI':>11}" if segm and cis else "")]
    entries = list(result["levels"].items()) + [("overall", result["overall"])]
    for level, e in entries:
        for name in ["all", *_class_names(result)]:
            b = e["bbox"][name]
            line = f"{level:>10} {name:>6} {e['images']:>6} {b['AP50']:>7.3f}" + (f" {_ci(b):>11}" if cis else "")
            line += f" {b['AP50_95']:>8.3f}"
            if "segm" in e:
                line += f" {e['segm'][name]['AP50']:>9.3f}" + (f" {_ci(e['segm'][name]):>11}" if cis else "")
            rows.append(line)
    if cis:
        b = result["bootstrap"]
        rows.append(f"95 % intervals: {b['resamples']} bootstrap resamples of the images (by sequence where "
                    f"they have one), seed {b['seed']}")
    return "\n".join(rows)


def write_reports(result: dict, out_dir, json_path=None) -> None:
    """detection.json, detection.csv (level, class, images, AP50, AP50_95[, mask_AP50][, the AP50
    intervals' ends]) and detection.md."""
    from pathlib import Path

    from common.files import atomic_write_json, atomic_write_text, json_safe

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(json_path) if json_path else out_dir / "detection.json", json_safe(result))
    has_segm = "segm" in result["overall"]
    cis = "bootstrap" in result
    lines = ["level,class,images,AP50,AP50_95" + (",mask_AP50" if has_segm else "")
             + (",AP50_lo,AP50_hi" + (",mask_AP50_lo,mask_AP50_hi" if has_segm else "") if cis else "")]
    for level, e in list(result["levels"].items()) + [("overall", result["overall"])]:
        for name in ["all", *_class_names(result)]:
            b = e["bbox"][name]
            row = f"{level},{name},{e['images']},{b['AP50']:.4f},{b['AP50_95']:.4f}"
            if has_segm:
                row += f",{e['segm'][name]['AP50']:.4f}"
            if cis:
                for part in ([b, e["segm"][name]] if has_segm else [b]):
                    row += ",{:.4f},{:.4f}".format(*part["AP50_ci95"])
            lines.append(row)
    atomic_write_text(out_dir / "detection.csv", "\n".join(lines) + "\n")
    atomic_write_text(out_dir / "detection.md", "```\n" + format_table(result) + "\n```\n")
