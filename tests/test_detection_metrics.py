"""Detection AP through pycocotools and its bootstrap intervals (evaluation/detection_metrics.py)."""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from evaluation.detection_metrics import (_match_tables, coco_eval, evaluate_detections, format_table,
                                          sampling_units, weighted_ap50)


def _scene(n_images: int = 24, seed: int = 0, sequences: int | None = None) -> tuple[dict, list[dict]]:
    """Ground truth of 2 pegs and 2 poles per image; pegs found exactly, poles half the time
    found, now and then a pole false positive with a high score."""
    rng = np.random.default_rng(seed)
    images, anns, dets = [], [], []
    for i in range(1, n_images + 1):
        images.append({"id": i, "width": 640, "height": 480, "turbulence": 1.0, "file_name": f"{i}.png",
                       "sequence": None if sequences is None else (i - 1) % sequences})
        for k, cat in enumerate((1, 1, 2, 2)):
            box = [40.0 + 100 * k, 50.0 + 10 * (i % 5), 30.0, 30.0]
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": cat, "bbox": box, "area": 900.0,
                         "iscrowd": 0})
            if cat == 1 or rng.random() < 0.5:
                dets.append({"image_id": i, "category_id": cat, "bbox": box, "score": float(rng.uniform(0.3, 0.9))})
        if rng.random() < 0.3:
            dets.append({"image_id": i, "category_id": 2, "bbox": [500.0, 400.0, 20.0, 20.0],
                         "score": float(rng.uniform(0.5, 1.0))})
    cats = [{"id": 1, "name": "peg"}, {"id": 2, "name": "pole"}, {"id": 3, "name": "tool"}]
    return {"images": images, "annotations": anns, "categories": cats}, dets


def _coco_ap50(gt_dict: dict, dets: list[dict], cat: int) -> float:
    """AP50 straight from COCOeval.summarize, one class (the reference)."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = gt_dict
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(dets), "bbox")
        ev.params.catIds = [cat]
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return float(ev.stats[1])


def test_ap_per_class_is_cocoevals_and_the_intervals_hold_it():
    gt, dets = _scene()
    r = evaluate_detections(gt, dets, bootstrap=300, seed=3)
    peg, pole = r["overall"]["bbox"]["peg"], r["overall"]["bbox"]["pole"]
    assert peg["AP50"] == pytest.approx(_coco_ap50(gt, dets, 1)) == pytest.approx(1.0)
    assert pole["AP50"] == pytest.approx(_coco_ap50(gt, dets, 2))
    assert 0.2 < pole["AP50"] < 0.8
    assert math.isnan(r["overall"]["bbox"]["tool"]["AP50"])             # no tool in the ground truth
    assert peg["AP50_ci95"] == [1.0, 1.0]                               # found every time, in every resample
    lo, hi = pole["AP50_ci95"]
    assert lo < pole["AP50"] < hi and hi - lo > 0.05
    assert r["overall"]["bbox"]["all"]["AP50"] == pytest.approx((peg["AP50"] + pole["AP50"]) / 2)
    assert r["bootstrap"]["resamples"] == 300 and r["overall"]["units"] == 24
    again = evaluate_detections(gt, dets, bootstrap=300, seed=3)        # seeded: the same intervals
    assert json.dumps(again, sort_keys=True) == json.dumps(r, sort_keys=True)
    assert "95% CI" in format_table(r) and "AP50_ci95" not in str(evaluate_detections(gt, dets))


def test_weighted_ap_is_cocoevals_accumulation():
    from pycocotools.coco import COCO

    gt_dict, dets = _scene(seed=1)
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = gt_dict
        gt.createIndex()
        dt = gt.loadRes(dets)
    ids = [im["id"] for im in gt_dict["images"]]
    tables, rec_thrs = _match_tables(coco_eval(gt, dt, "bbox", ids, [1, 2]))
    ones = np.ones(len(ids))
    assert weighted_ap50(tables[1], ones, rec_thrs) == pytest.approx(_coco_ap50(gt_dict, dets, 2))
    # each image twice is the same test set twice: the same AP
    assert weighted_ap50(tables[1], 2 * ones, rec_thrs) == pytest.approx(weighted_ap50(tables[1], ones, rec_thrs))
    # the first half of the images only: the AP of that half
    half = np.r_[np.ones(12), np.zeros(12)]
    sub = [im for im in gt_dict["images"] if im["id"] <= 12]
    sub_gt = {**gt_dict, "images": sub, "annotations": [a for a in gt_dict["annotations"] if a["image_id"] <= 12]}
    sub_dets = [d for d in dets if d["image_id"] <= 12]
    assert weighted_ap50(tables[1], half, rec_thrs) == pytest.approx(_coco_ap50(sub_gt, sub_dets, 2))


def test_frames_of_a_sequence_are_resampled_together():
    gt, _ = _scene(n_images=12, sequences=3)
    units = sampling_units(gt["images"], [im["id"] for im in gt["images"]])
    assert sorted(map(len, units)) == [4, 4, 4]
    assert all(len({gt["images"][p]["sequence"] for p in u}) == 1 for u in units)
    alone, _ = _scene(n_images=5)
    assert sampling_units(alone["images"], [1, 2, 3, 4, 5]) == [[0], [1], [2], [3], [4]]
