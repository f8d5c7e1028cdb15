"""The dataset writers: per-frame files, and the COCO / YOLO / MOTChallenge / meta files.

The layout, label codes, depth encoding and frame names are defined in
:mod:`common.dataset_format` (the readers use the same definitions); ``meta.json`` is written
last with ``"complete": true``, and the folder only gets its final name after that, so an
interrupted run never leaves a dataset that looks complete.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from common.dataset_format import CLOT_ID, FORMAT_VERSION, LIQUID_ID, SHAFT_ID, SPLITS, depth_to_png16, frame_name
from common.files import atomic_write_json, atomic_write_text
from common.mask_boxes import box_to_coco
from common.rle import encode_rle
from common.classes import CATEGORIES, TASK_CATEGORIES, dataset_categories
from synthetic.ground_truth import InstanceTruth


@dataclass
class FrameRecord:
    """What the parent process needs of one written frame (small; no pixel arrays)."""

    index: int
    split: str
    width: int
    height: int
    turbulence: float
    sequence: int | None
    frame_in_sequence: int | None
    annotations: list[dict] = field(default_factory=list)


_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB,
             cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]


def _imwrite(path: Path, image: np.ndarray) -> None:
    # zlib level 1 with the SUB filter and RLE strategy: half the time of OpenCV's default
    # settings for files of about the same size (measured on our frames)
    ok, buf = cv2.imencode(".png", image, _PNG_FAST)
    if not ok:
        raise OSError(f"could not encode {path}")
    path.write_bytes(buf.tobytes())


def _columns(box: tuple[slice, slice] | None) -> tuple[int, int] | None:
    """The column band of a tight box, for :func:`encode_rle` (None: the whole mask)."""
    return None if box is None else (box[1].start, box[1].stop)


def write_frame(root: Path, record: FrameRecord, *, rgb: np.ndarray, depth: np.ndarray,
                depth_clean: np.ndarray, labels: np.ndarray, truths: list[InstanceTruth],
                camera_dict: dict, T_world_cam: np.ndarray, min_visible_pixels: int,
                seed: int) -> None:
    """Write every per-frame file of one frame and fill ``record.annotations``.

    Args:
        labels: int32 (H, W) instance ids (>= 1), negative codes for liquid (-1), clot (-2) and
            tool shaft (-3).
    """
    name, split = frame_name(record.index), record.split
    H, W = labels.shape
    _imwrite(root / "images" / split / f"{name}.png", np.ascontiguousarray(rgb[..., ::-1]))
    _imwrite(root / "depth" / split / f"{name}.png", depth_to_png16(depth))
    _imwrite(root / "depth_clean" / split / f"{name}.png", depth_to_png16(depth_clean))
    ids = np.where(labels > 0, labels, 0).astype(np.uint16)
    ids[labels == -1] = LIQUID_ID
    ids[labels == -2] = CLOT_ID
    ids[labels == -3] = SHAFT_ID
    _imwrite(root / "masks" / split / f"{name}.png", ids)
    yolo_lines, anns, objects = [], [], []
    for t in truths:
        n_vis = t.visible_pixels
        annotated = n_vis >= min_visible_pixels
        bbox = box_to_coco(t.visible_box)
        objects.append({
            "instance_id": t.instance_id, "category": t.category, "name": t.name, "shape": t.shape,
            "symmetry": t.symmetry, "annotated": annotated, "visible_pixels": n_vis,
            "amodal_pixels": t.amodal_pixels, "visible_fraction": round(t.visible_fraction, 6),
            "submerged_fraction": round(t.submerged_fraction, 6), "bbox": bbox,
            "T_world_obj": np.round(t.T_world_obj, 9).tolist(), "T_cam_obj": np.round(t.T_cam_obj, 9).tolist(),
            **t.extra})
        if not annotated:
            continue
        x, y, w, h = bbox
        yolo_lines.append(f"{t.category_index} {(x + w / 2) / W:.6f} {(y + h / 2) / H:.6f} {w / W:.6f} {h / H:.6f}")
        anns.append({
            "instance_id": t.instance_id, "category_id": t.category_index + 1, "bbox": bbox,
            "area": float(n_vis), "iscrowd": 0, "segmentation": encode_rle(t.visible_mask, _columns(t.visible_box)),
            "amodal_segmentation": encode_rle(t.amodal_mask, _columns(t.amodal_box)),
            "amodal_bbox": box_to_coco(t.amodal_box),
            "visible_fraction": round(t.visible_fraction, 6),
            "submerged_fraction": round(t.submerged_fraction, 6)})
    (root / "labels" / split / f"{name}.txt").write_text("".join(line + "\n" for line in yolo_lines))
    pose = {"index": record.index, "split": split, "seed": seed, "turbulence": record.turbulence,
            "sequence": record.sequence, "frame_in_sequence": record.frame_in_sequence,
            "camera": camera_dict, "T_world_cam": np.round(T_world_cam, 9).tolist(),
            "depth_units": "mm", "objects": objects}
    (root / "poses" / split / f"{name}.json").write_text(json.dumps(pose, sort_keys=True) + "\n")
    record.annotations = anns


def make_dirs(root: Path, splits) -> None:
    for split in splits:
        for sub in ("images", "depth", "depth_clean", "masks", "labels", "poses"):
            (root / sub / split).mkdir(parents=True, exist_ok=True)
    (root / "annotations").mkdir(parents=True, exist_ok=True)


def coco_categories(categories: tuple[str, ...] = CATEGORIES) -> list[dict]:
    """COCO categories of a dataset declaring ``categories`` (global ids: index + 1)."""
    task = {c: t for t in ("skin", "peg") for c in TASK_CATEGORIES[t]}
    supercategory = {"peg": "peg_transfer", "skin": "debridement"}
    return [{"id": i + 1, "name": name, "supercategory": supercategory[task[name]]} for i, name in enumerate(categories)]


_DESCRIPTIONS = {"peg": "ASAP synthetic peg transfer in artificial blood",
                 "skin": "ASAP synthetic burned skin for debridement"}


def write_coco(root: Path, split: str, records: list[FrameRecord], seed: int, task: str = "peg") -> dict:
    """``annotations/<split>.json``; image ids are frame index + 1 (COCO ids start at 1)."""
    images, annotations = [], []
    for r in records:
        image_id = r.index + 1
        images.append({"id": image_id, "file_name": f"images/{split}/{frame_name(r.index)}.png",
                       "depth_file": f"depth/{split}/{frame_name(r.index)}.png",
                       "width": r.width, "height": r.height, "turbulence": r.turbulence,
                       "sequence": r.sequence, "frame_in_sequence": r.frame_in_sequence})
        for a in r.annotations:
            annotations.append({"id": len(annotations) + 1, "image_id": image_id, **a})
    coco = {"info": {"description": _DESCRIPTIONS[task], "version": str(FORMAT_VERSION), "seed": seed},
            "licenses": [], "categories": coco_categories(dataset_categories(task)), "images": images,
            "annotations": annotations}
    atomic_write_json(root / "annotations" / f"{split}.json", coco, indent=None)
    return coco


def write_mot(root: Path, sequence: int, records: list[FrameRecord], fps: float) -> None:
    """MOTChallenge ``gt.txt``: frame, id, x, y, w, h, 1, class (1-based), visibility.

    Boxes are the visible boxes (what a detector can see); visibility is visible / amodal area.
    """
    name = f"seq{sequence:04d}"
    rows = []
    for r in sorted(records, key=lambda r: r.frame_in_sequence):
        for a in r.annotations:
            x, y, w, h = a["bbox"]
            rows.append(f"{r.frame_in_sequence + 1},{a['instance_id']},{x:.2f},{y:.2f},{w:.2f},{h:.2f},1,"
                        f"{a['category_id']},{a['visible_fraction']:.4f}")
    d = root / "mot" / name
    (d / "gt").mkdir(parents=True, exist_ok=True)
    atomic_write_text(d / "gt" / "gt.txt", "".join(row + "\n" for row in rows))
    first = records[0]
    split = first.split
    frames = [frame_name(r.index) for r in sorted(records, key=lambda r: r.frame_in_sequence)]
    atomic_write_text(d / "seqinfo.ini", "[Sequence]\n"
                      f"name={name}\nimDir=../../images/{split}\nframeRate={fps:g}\nseqLength={len(records)}\n"
                      f"imWidth={first.width}\nimHeight={first.height}\nimExt=.png\n"
                      f"firstImage={frames[0]}\n")
    atomic_write_json(d / "frames.json", {"split": split, "images": [f"images/{split}/{f}.png" for f in frames]})


def write_data_yaml(root: Path, splits_present: list[str], categories: tuple[str, ...] = CATEGORIES) -> None:
    """Ultralytics dataset YAML. No ``path`` key: ultralytics then uses this file's folder."""
    lines = ["# Ultralytics dataset file written by `asap generate`; paths relative to this file"]
    for split in SPLITS:
        if split in splits_present:
            lines.append(f"{split}: images/{split}")
    lines.append(f"nc: {len(categories)}")
    lines.append("names:")
    lines += [f"  {i}: {n}" for i, n in enumerate(categories)]
    atomic_write_text(root / "data.yaml", "\n".join(lines) + "\n")
