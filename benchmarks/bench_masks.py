"""The robot's two ways to get a mask per detection, on the same frames in one process.

``instances``: the whole Mask R-CNN, each detector box paired with its same-class instance of
best box IoU (>= 0.3), or none; ``boxes``: the mask head alone on the detector's boxes
(``Segmenter.masks_in_boxes``, the vision service's default). For every detection that matches
a true instance (same class, box IoU > 0.3) it reports the mask IoU with the true visible mask,
and the time per frame of each path and their ratio. Writes JSON (default bench/masks.json).

    python benchmarks/bench_masks.py [--data DIR] [--frames 24] [--seed 39500] [--turbulence 1.0]

Without ``--data`` it generates ``--frames`` test frames at ``--turbulence`` with ``--seed``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def _mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 0.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="a dataset folder (asap generate); its test split")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--seed", type=int, default=39500)
    ap.add_argument("--turbulence", type=float, default=1.0)
    ap.add_argument("--json", type=Path, default=Path("bench/masks.json"))
    args = ap.parse_args(argv)
    from pycocotools import mask as mask_utils

    from common.boxes import iou_matrix
    from common.images import read_rgb
    from synthetic.generate import GenerateRequest, generate
    from vision.detector import Detector
    from vision.segmenter import Segmenter

    with tempfile.TemporaryDirectory(prefix="asap-masks-") as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "ds"
            generate(GenerateRequest(out=data, frames=args.frames, seed=args.seed, split="test",
                                     turbulence=(args.turbulence, args.turbulence), progress=False))
        coco = json.loads((data / "annotations" / "test.json").read_text())
        truth: dict[int, list] = {}
        for a in coco["annotations"]:
            truth.setdefault(a["image_id"], []).append(a)
        detector, segmenter = Detector(), Segmenter.load_default()
        ious = {"instances": [], "boxes": []}
        spent = {"instances": 0.0, "boxes": 0.0}
        without = 0
        for img in coco["images"]:
            rgb = read_rgb(data / img["file_name"])
            dets = detector.predict(rgb)
            t0 = time.perf_counter()
            inst = segmenter.predict(rgb)
            paired = [inst.masks[j] if j >= 0 else None for j in inst.owners(dets, 0.3)]
            t1 = time.perf_counter()
            boxed = segmenter.masks_in_boxes(rgb, dets)
            spent["instances"] += t1 - t0
            spent["boxes"] += time.perf_counter() - t1
            gts = truth.get(img["id"], [])
            if not gts or not len(dets.boxes):
                continue
            # the true instance of each detection: same class, best box IoU (> 0.3)
            gt_xyxy = np.array([[x, y, x + w, y + h] for x, y, w, h in (a["bbox"] for a in gts)], np.float64)
            iou = iou_matrix(np.asarray(dets.boxes, np.float64), gt_xyxy)
            iou[dets.classes[:, None] != np.array([a["category_id"] - 1 for a in gts])[None, :]] = 0.0
            for k in range(len(dets.boxes)):
                j = int(np.argmax(iou[k]))
                if iou[k, j] <= 0.3:
                    continue
                gt = mask_utils.decode(gts[j]["segmentation"]).astype(bool)
                without += paired[k] is None
                ious["instances"].append(0.0 if paired[k] is None else _mask_iou(paired[k], gt))
                ious["boxes"].append(_mask_iou(boxed[k], gt))
    n_img = len(coco["images"])
    out = {"benchmark": "masks", "data": str(args.data) if args.data else None, "seed": args.seed,
           "turbulence": args.turbulence, "frames": n_img, "detections_matched": len(ious["boxes"]),
           "instances_without_mask": int(without),
           "mask_iou_mean": {k: round(float(np.mean(v)), 4) for k, v in ious.items()},
           "mask_iou_median": {k: round(float(np.median(v)), 4) for k, v in ious.items()},
           "ms_per_frame": {k: round(1000 * v / n_img, 1) for k, v in spent.items()},
           "time_ratio_boxes_vs_instances": round(spent["boxes"] / spent["instances"], 3)}
    print(f"{n_img} frames, {out['detections_matched']} detections matched to a true instance")
    for k in ("instances", "boxes"):
        print(f"  {k:9s} mask IoU mean {out['mask_iou_mean'][k]:.3f} median {out['mask_iou_median'][k]:.3f}, "
              f"{out['ms_per_frame'][k]:.0f} ms per frame")
    print(f"  instances left without a mask: {without}; boxes / instances time: {out['time_ratio_boxes_vs_instances']:.2f}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
