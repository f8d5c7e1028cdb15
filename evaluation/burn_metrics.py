"""Burn geometry error on a skin dataset: the 3D centroid and boundary that
:func:`vision.burn_geometry.patch_geometry` finds from a mask and the sensor depth, against the
exact ground truth (``poses/``: the burn piece's area centroid and its outline vertices).

Masks are the ground truth's (the geometry step alone) or the segmenter's (the whole stack: a
predicted burn's edge sharpened by colour, :func:`vision.mask_refine.refine_edge_by_colour`,
then matched to a true one by mask IoU >= 0.5; a true burn with no match is a miss).
"Deforming" frames are those where the burn's centroid is lifted more than 3 mm off the bed;
burns a tool hides in part (visible fraction < 0.9) are grouped apart: their visible mask has
a different outline and centroid. In sequences the outline an occluder hides is completed from
the burn's last whole outline (:class:`vision.burn_geometry.OutlineMemory`); ``chamfer_visible_mm``
is the visible mask's outline as it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calibration.camera import PinholeCamera
from common.dataset_format import open_dataset
from common.stats import mean_ci95
from vision.burn_geometry import OutlineMemory, chamfer_distance, patch_geometry
from vision.mask_refine import refine_edge_by_colour

LIFTED_M = 0.003       # a burn's centroid this far above the bed counts as deforming
MATCH_IOU = 0.5
VISIBLE = 0.9          # burns at least this visible (not hidden by a tool) form their own group
BURN_TRACKER_CONFIG = Path(__file__).resolve().parents[1] / "tracking" / "burns.yaml"
LOW_SCORE_FLOOR = 0.1  # ByteTrack's low threshold: the detector runs this low for a second round


@dataclass
class BurnEval:
    records: list[dict]
    summary: dict


def _match(pred_masks: np.ndarray, truth: np.ndarray) -> int | None:
    """Index of the predicted mask with the highest IoU >= MATCH_IOU with ``truth``, or None."""
    best, arg = MATCH_IOU, None
    for k, m in enumerate(pred_masks):
        inter = np.count_nonzero(m & truth)
        if inter == 0:
            continue
        iou = inter / np.count_nonzero(m | truth)
        if iou >= best:
            best, arg = iou, k
    return arg


def evaluate_burns(data: Path, *, split: str | None = None, masks: str = "gt", segmenter=None,
                   max_frames: int | None = None, memory: bool = True, refine: bool = True,
                   progress: bool = False) -> BurnEval:
    """Per annotated burn of every frame: centroid error and boundary chamfer (mm).

    ``memory`` (sequence datasets): each burn's outline is completed where an occluder hides it
    from the last outline of it seen whole (:class:`vision.burn_geometry.OutlineMemory`, one per
    burn and sequence, in frame order; with predicted masks the burn is the true one its mask
    matched, i.e. a tracker that keeps identities, as ``--track`` measures). ``chamfer_visible_mm``
    keeps the uncompleted outline's error beside it. ``refine``: the segmenter's masks get their
    edges sharpened by colour first (:func:`vision.mask_refine.refine_edge_by_colour`)."""
    from tqdm import tqdm

    ds = open_dataset(data, split=split)
    if ds.meta.get("task") != "skin":
        raise ValueError(f"{data} is not a skin dataset (meta.json task {ds.meta.get('task', 'peg')!r}); "
                         "generate one with `asap generate skin`")
    splits = [split] if split else list(ds.splits)
    frames = [f for s in splits for f in ds.frames(s)][:max_frames]
    burn_class = 4      # global class id of "burn"
    records = []
    memories: dict[tuple[int, int], OutlineMemory] = {}
    for f in tqdm(frames, desc="burns", unit="frame", disable=not progress):
        info = f.poses()
        camera = PinholeCamera.from_dict(info["camera"])
        T = np.asarray(info["T_world_cam"])
        depth = f.depth()
        ids = f.instance_ids()
        pred = None
        if masks == "pred":
            rgb = f.rgb()
            dets = segmenter.predict(rgb)
            pred = dets.masks[dets.classes == burn_class] if dets.masks is not None else np.zeros((0, *ids.shape), bool)
            if refine and len(pred):
                pred = np.array([refine_edge_by_colour(rgb, m) for m in pred])
        for o in info["objects"]:
            if o["category"] != "burn" or not o["annotated"]:
                continue
            truth = ids == o["instance_id"]
            mask = truth
            if pred is not None:
                k = _match(pred, truth)
                mask = pred[k] if k is not None else None
            rec = {"image_id": f.image_id, "instance_id": o["instance_id"], "blood": f.turbulence,
                   "sequence": f.sequence, "visible_fraction": o["visible_fraction"],
                   "lifted": bool(o["centroid"][2] > LIFTED_M), "matched": mask is not None}
            if mask is not None:
                g = patch_geometry(mask, depth, camera, T)
                if g.valid:
                    truth_outline = np.asarray(o["boundary"])
                    outline = g.boundary
                    if memory and f.sequence is not None:
                        outline = memories.setdefault((f.sequence, o["instance_id"]), OutlineMemory()).complete(g)
                    rec["centroid_error_mm"] = float(np.linalg.norm(g.centroid - np.asarray(o["centroid"])) * 1e3)
                    rec["chamfer_mm"] = chamfer_distance(outline, truth_outline) * 1e3
                    rec["chamfer_visible_mm"] = chamfer_distance(g.boundary, truth_outline) * 1e3
                    rec["occluded_points"] = int(g.occluded.sum())
            records.append(rec)
    return BurnEval(records, summarize(records) | {"frames": len(frames), "masks": masks, "data": str(data),
                                                 "refined": refine and masks == "pred"})


def _stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    v = np.asarray(values, float)
    lo, hi = mean_ci95(v)
    return {"n": len(v), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "mean": float(v.mean()), "mean_ci95": [lo, hi]}


def summarize(records: list[dict]) -> dict:
    """Median, p90 and mean (95 % bootstrap interval) of both errors: all, deforming, by blood."""
    seen = [r for r in records if r["visible_fraction"] >= VISIBLE]
    groups = {"all": records, f"visible>={VISIBLE:g}": seen, f"visible<{VISIBLE:g}": [r for r in records if r not in seen],
              "deforming": [r for r in records if r["lifted"]], "deforming seen": [r for r in seen if r["lifted"]],
              "flat": [r for r in records if not r["lifted"]]}
    for lo in (0.0, 0.5):
        groups[f"blood {lo:.1f}-{lo + 0.5:.1f}"] = [r for r in records if lo <= r["blood"] < lo + 0.5
                                                    or (lo == 0.5 and r["blood"] == 1.0)]
    out = {}
    for name, rs in groups.items():
        if not rs:
            continue
        out[name] = {"burns": len(rs), "matched": sum(r["matched"] for r in rs),
                     "centroid_error_mm": _stats([r["centroid_error_mm"] for r in rs if "centroid_error_mm" in r]),
                     "chamfer_mm": _stats([r["chamfer_mm"] for r in rs if "chamfer_mm" in r]),
                     "chamfer_visible_mm": _stats([r["chamfer_visible_mm"] for r in rs if "chamfer_visible_mm" in r])}
    return {"groups": out}


def format_table(summary: dict, title: str) -> str:
    rows = [title, f"{'group':>14} {'burns':>6} {'matched':>7} {'centroid med':>12} {'p90':>6} {'chamfer med':>11} {'p90':>6} "
                   f"{'visible-only med':>16} {'p90':>6}"]
    for name, g in summary["groups"].items():
        c, b, v = g["centroid_error_mm"], g["chamfer_mm"], g.get("chamfer_visible_mm", {})
        fmt = lambda s, k: f"{s[k]:.2f}" if s.get("n") else "-"  # noqa: E731
        rows.append(f"{name:>14} {g['burns']:>6} {g['matched']:>7} {fmt(c, 'median'):>12} {fmt(c, 'p90'):>6} "
                    f"{fmt(b, 'median'):>11} {fmt(b, 'p90'):>6} {fmt(v, 'median'):>16} {fmt(v, 'p90'):>6}")
    rows.append("errors in mm; centroid = area centroid of the burn's surface, chamfer = symmetric mean "
                "distance between boundaries (sequences: outlines an occluder hides completed from the burn's "
                "last whole outline; visible-only: the visible mask's outline as it is)")
    return "\n".join(rows)


def burn_tracker_config(path: Path | None = None):
    """The burn tracker's :class:`~tracking.sort.SortConfig`: ``tracking/burns.yaml`` (or ``path``)."""
    from tracking.sort import load_config

    return load_config(path or BURN_TRACKER_CONFIG)


def burn_detector_conf(tracker_config) -> float:
    """The score floor to run the detector at for ``tracker_config``: ``LOW_SCORE_FLOOR`` when
    its second round (``low_below``) wants low detections, else the detector's default."""
    from vision.detector import DEFAULT_CONF

    return LOW_SCORE_FLOOR if tracker_config.low_below > LOW_SCORE_FLOOR else DEFAULT_CONF


def evaluate_burn_tracking(data: Path, detector, *, tracker_config=None, suppress: bool = True,
                           progress: bool = False) -> dict:
    """Detector -> tracker on every sequence of a skin dataset; identity metrics of the burns.

    The detector's burn boxes (global class 4; run it at :func:`burn_detector_conf`), fragments
    dropped (``suppress``: :func:`vision.filters.suppress_fragments`), go through
    :class:`tracking.sort.Sort` with the burn settings (:func:`burn_tracker_config`, or
    ``tracker_config``); each sequence's result is scored against its
    MOTChallenge ground truth's burns (COCO category 5) by :func:`evaluation.tracking_metrics.
    evaluate_tracking`. Returns per-sequence metrics and the share of sequences with no
    identity switch (Wilson 95 % interval).
    """
    from tqdm import tqdm

    from common.stats import wilson_interval
    from evaluation.tracking_metrics import evaluate_tracking
    from tracking.mot import MotTable, read_mot
    from tracking.sort import Sort
    from vision.filters import suppress_fragments

    ds = open_dataset(data)
    if ds.meta.get("task") != "skin" or not ds.meta.get("sequence"):
        raise ValueError(f"{data} is not a skin sequence dataset (`asap generate skin --sequence`)")
    burn = 4
    per_seq = {}
    seqs = {s: f for split in ds.splits for s, f in ds.sequences(split).items()}
    for s, frames in tqdm(sorted(seqs.items()), desc="burn tracks", unit="seq", disable=not progress):
        tracker = Sort(tracker_config or burn_tracker_config())
        out = []
        for f in sorted(frames, key=lambda f: f.frame_in_sequence):
            rows = detector.predict(f.rgb()).rows()
            burns = rows[rows[:, 5] == burn]
            if suppress:
                burns = suppress_fragments(burns, (burn,))
            res = tracker.update(burns)
            out.append((f.frame_in_sequence + 1, res.tracks))
        gt = read_mot(ds.mot_gt_path(s))
        gt = gt.select(gt.cls == burn + 1)
        m = evaluate_tracking(gt, MotTable.from_tracks(out, with_class=False), num_frames=len(frames))
        per_seq[int(s)] = {k: m[k] for k in ("HOTA", "MOTA", "IDF1", "IDSW", "FP", "FN") if k in m}
    clean = sum(1 for m in per_seq.values() if m["IDSW"] == 0)
    lo, hi = wilson_interval(clean, len(per_seq))
    return {"sequences": len(per_seq), "no_id_switch": clean, "no_id_switch_rate": clean / max(len(per_seq), 1),
            "no_id_switch_ci95": [lo, hi], "IDSW_total": int(sum(m["IDSW"] for m in per_seq.values())),
            "MOTA_mean": float(np.mean([m["MOTA"] for m in per_seq.values()])) if per_seq else float("nan"),
            "HOTA_mean": float(np.mean([m["HOTA"] for m in per_seq.values()])) if per_seq else float("nan"),
            "fragments_suppressed": suppress, "per_sequence": per_seq}
