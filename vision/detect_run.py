"""Run the detector over a source (dataset folder, image folder or one image) and write
COCO-results ``detections.json`` plus overlay PNGs. A bad file is skipped and reported."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from common.classes import ALL_CATEGORIES
from common.dataset_format import DatasetError, open_dataset
from common.files import atomic_write_bytes, atomic_write_json, output_folder_problem
from common.images import ImageError, read_rgb
from vision.detections import Detections
from vision.detector import DEFAULT_CONF, Detector, WeightsError, check_weights_file, default_weights
from vision.segmenter import MASK_SOURCES

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DETECT_OUTPUTS = ("detections.json", "summary.json", "overlays")
_COLOURS_BGR = ((0, 200, 255), (255, 160, 0), (80, 255, 80))


class DetectError(ValueError):
    """The source, weights or options are unusable; the message says why."""


def list_images(source: Path, split: str | None) -> list[tuple[Path, int]]:
    """(path, image_id) pairs. In one of our dataset folders the ids are its COCO ids."""
    source = Path(source)
    if source.is_file():
        return [(source, 1)]
    if not source.is_dir():
        raise DetectError(f"source {source} does not exist")
    if (source / "meta.json").exists() or (source / "annotations").is_dir():
        try:
            ds = open_dataset(source, split=split)
        except DatasetError as exc:
            raise DetectError(str(exc)) from None
        splits = [split] if split else (["test"] if "test" in ds.splits else sorted(ds.splits))
        return [(f.image_path, f.image_id) for s in splits for f in ds.frames(s)]
    if split:
        raise DetectError("--split needs a dataset folder (one with annotations/)")
    files = sorted(p for p in source.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise DetectError(f"no images ({', '.join(IMAGE_EXTS)}) in {source}")
    return [(p, i + 1) for i, p in enumerate(files)]


def source_task(source: Path) -> str:
    """The task of a dataset folder (its meta.json ``task``), "peg" for anything else."""
    meta = Path(source) / "meta.json"
    if Path(source).is_dir() and meta.is_file():
        try:
            return str(json.loads(meta.read_text()).get("task", "peg"))
        except (OSError, ValueError):
            return "peg"
    return "peg"


def check_detect_options(*, conf: float, imgsz: int | None, weights: Path | None) -> None:
    """DetectError naming the flag if the score threshold, the inference size or the weights
    file cannot be used (checked before any image is read or model loaded)."""
    if not 0.0 <= conf <= 1.0:
        raise DetectError(f"--conf must lie in [0, 1], got {conf}")
    if imgsz is not None and (imgsz < 32 or imgsz % 32):
        raise DetectError(f"--imgsz must be a positive multiple of 32 (the detector's stride), got {imgsz}")
    if weights is not None:
        try:
            check_weights_file(Path(weights))
        except WeightsError as exc:
            raise DetectError(f"--weights: {exc}") from None


def draw_overlay(rgb: np.ndarray, dets: Detections, masks: list[dict] | None = None) -> np.ndarray:
    """BGR uint8 image with each detection's box, class and score; with ``masks`` (one COCO RLE
    per detection) each mask tinted in its class colour."""
    import cv2

    img = np.ascontiguousarray(rgb[..., ::-1])
    if masks:
        from pycocotools import mask as mask_utils

        tint = img.astype(np.float32)
        for rle, cls in zip(masks, dets.classes):
            m = mask_utils.decode(rle).astype(bool)
            tint[m] = 0.5 * tint[m] + 0.5 * np.asarray(_COLOURS_BGR[int(cls) % 3], np.float32)
        img = tint.astype(np.uint8)
    for x1, y1, x2, y2, score, cls in dets.rows():
        c = _COLOURS_BGR[int(cls) % 3]
        cv2.rectangle(img, (int(x1), int(y1)), (int(x2), int(y2)), c, 1)
        cv2.putText(img, f"{ALL_CATEGORIES[int(cls)]} {score:.2f}", (int(x1), max(8, int(y1) - 3)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, c, 1, cv2.LINE_AA)
    return img


def detect_source(source: Path, *, out: Path, weights: Path | None = None, split: str | None = None,
                  masks: bool = False, segmenter_weights: Path | None = None, mask_source: str = "boxes",
                  conf: float = DEFAULT_CONF, imgsz: int | None = None, max_overlays: int = 50, progress: bool = True,
                  backend: str = "auto", refiner: str | Path | None = "auto") -> dict:
    """Detect in every image of ``source``; returns a summary (also written to summary.json).

    With ``masks``, each detection gets a mask from the segmenter (``segmenter_weights``, default
    the shipped ones): its mask head on the detection's box (``mask_source="boxes"``) or the
    segmenter's own instance that best matches the box (``"instances"``)."""
    import cv2
    from tqdm import tqdm

    check_detect_options(conf=conf, imgsz=imgsz, weights=weights)
    if max_overlays < 0:
        raise DetectError(f"--max-overlays must be >= 0, got {max_overlays}")
    # ours: what a run writes (an interrupted one leaves overlays and no summary.json)
    bad = output_folder_problem(out, overwrite=True, marker="summary.json", what="detection run",
                                is_ours=lambda d: all(p.name in DETECT_OUTPUTS for p in d.iterdir()))
    if bad:
        raise DetectError(bad)
    items = list_images(Path(source), split)
    task = source_task(Path(source))
    if weights is None:   # the shipped model of the dataset's task (meta.json "task"; peg if absent)
        weights = default_weights(task)
    try:
        detector = Detector(weights, conf=conf, imgsz=imgsz, backend=backend, refiner=refiner)
    except (WeightsError, ValueError) as exc:
        raise DetectError(str(exc)) from exc
    segmenter = None
    if masks and mask_source not in MASK_SOURCES:
        raise DetectError(f"mask source must be one of {', '.join(MASK_SOURCES)}, got {mask_source!r}")
    if masks:
        try:
            from vision.segmenter import Segmenter, default_segmenter_weights

            segmenter = Segmenter(segmenter_weights or default_segmenter_weights(task))
        except (ImportError, WeightsError, FileNotFoundError) as exc:
            raise DetectError(f"--masks needs the segmenter: {exc}") from exc
    out = Path(out)
    # results of an earlier run must not survive into (or look like) this one
    for stale in (out / "detections.json", out / "summary.json"):
        stale.unlink(missing_ok=True)
    if (out / "overlays").is_dir():
        for old in (out / "overlays").glob("*.png"):
            old.unlink()
    (out / "overlays").mkdir(parents=True, exist_ok=True)
    results, skipped = [], []
    t0 = time.perf_counter()
    for k, (path, image_id) in enumerate(tqdm(items, desc="detect", unit="img", disable=not progress)):
        try:
            rgb = read_rgb(path)
        except ImageError as exc:
            skipped.append({"file": str(path), "error": str(exc)})
            continue
        dets = detector.predict(rgb)
        rles = segmenter.masks_for_boxes(rgb, dets, source=mask_source) if segmenter is not None else None
        for j, (x1, y1, x2, y2, score, cls) in enumerate(dets.rows()):
            r = {"image_id": image_id, "category_id": int(cls) + 1, "score": round(float(score), 5),
                 "bbox": [round(float(x1), 2), round(float(y1), 2), round(float(x2 - x1), 2), round(float(y2 - y1), 2)]}
            if rles is not None:
                r["segmentation"] = rles[j]
            results.append(r)
        if k < max_overlays:
            ok, buf = cv2.imencode(".png", draw_overlay(rgb, dets, rles))
            if ok:
                atomic_write_bytes(out / "overlays" / f"{path.stem}.png", buf.tobytes())
    seconds = time.perf_counter() - t0
    if len(skipped) == len(items):
        for empty in (out / "overlays", out):      # nothing of this run's is left
            try:
                empty.rmdir()
            except OSError:
                pass
        names = ", ".join(Path(s["file"]).name for s in skipped[:5]) + (" ..." if len(skipped) > 5 else "")
        raise DetectError(f"none of the {len(items)} images could be read ({names}): {skipped[0]['error']}")
    atomic_write_json(out / "detections.json", results, indent=None)
    summary = {"images": len(items) - len(skipped), "detections": len(results), "skipped": skipped,
               "weights": str(detector.weights), "imgsz": detector.imgsz, "backend": detector.backend_in_use,
               "refiner": detector.refiner_in_use,
               **({"mask_source": mask_source} if masks else {}),
               "detections_json": str(out / "detections.json")}
    atomic_write_json(out / "summary.json", summary)   # no timings in files: same input, same bytes
    return {**summary, "seconds": round(seconds, 2)}
