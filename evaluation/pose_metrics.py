"""Pose error of :class:`vision.pose.PoseEstimator` on a rendered dataset with exact ground truth.

For every annotated object of every frame: run the estimator on the sensor depth with the
ground-truth visible mask (``masks="gt"``) or with a predicted mask matched to it by mask IoU
(``masks="pred"``, through ``vision.segmenter.Segmenter``), and compare with ``T_world_obj``:

- pegs and poles: centre position error (mm); pegs: yaw error modulo 2 pi / symmetry (deg);
- tools: jaw-pivot position error (mm) and shaft-axis angle error (deg).

A failure is an invalid pose, a position error above ``fail_mm``, or (predicted masks) a
ground-truth object no prediction matched. Errors are grouped by turbulence level (the
frame's ``turbulence``) and by how much of the object is submerged (blood level relative to
the object).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from calibration.camera import CameraError, PinholeCamera
from common.classes import CATEGORIES
from common.dataset_format import CLOT_ID, LIQUID_ID, DatasetError, Frame, open_dataset
from common.images import ImageError
from vision.pose import PoseEstimator, load_config, yaw_error

SUBMERGED_BINS = ((0.0, 0.34), (0.34, 0.67), (0.67, 1.01))
from vision.detector import CLASS_NAMES as SEGMENTER_CLASSES  # noqa: E402


class PoseEvalError(ValueError):
    """The dataset or the requested mask source cannot be used; the message says why."""


@dataclass
class PoseEvaluation:
    """Per-object records and their summary (see :func:`summarize`)."""

    records: list[dict]
    summary: dict


def load_segmenter(weights: Path | None = None):
    """``vision.segmenter.Segmenter(weights)`` (default: the shipped weights), or a clear
    :class:`PoseEvalError`."""
    try:
        from vision.segmenter import Segmenter  # lazily: torch and torchvision load only for --masks pred
    except ImportError as exc:
        raise PoseEvalError(f"--masks pred needs vision.segmenter.Segmenter, which cannot be imported ({exc}); "
                            "train/install the segmenter or use --masks gt") from exc
    try:
        return Segmenter(weights)
    except (OSError, FileNotFoundError, RuntimeError, ValueError) as exc:
        raise PoseEvalError(f"--masks pred: the segmenter's weights cannot be loaded ({exc}); "
                            "train the segmenter first or use --masks gt") from exc


def match_masks(pred_masks: np.ndarray, pred_classes: np.ndarray, gt_masks: list[np.ndarray],
                gt_classes: list[int], min_iou: float = 0.5) -> dict[int, int]:
    """Hungarian matching of predicted to ground-truth masks by IoU (same class only).

    Returns {gt index: pred index} for pairs with IoU >= ``min_iou``.
    """
    from scipy.optimize import linear_sum_assignment

    if len(pred_masks) == 0 or not gt_masks:
        return {}
    P = np.asarray(pred_masks, dtype=bool).reshape(len(pred_masks), -1)
    G = np.stack(gt_masks).reshape(len(gt_masks), -1)
    inter = G.astype(np.float32) @ P.T.astype(np.float32)
    union = G.sum(1)[:, None] + P.sum(1)[None, :] - inter
    iou = np.where(union > 0, inter / np.maximum(union, 1), 0.0)
    iou[np.asarray(gt_classes)[:, None] != np.asarray(pred_classes)[None, :]] = 0.0
    rows, cols = linear_sum_assignment(-iou)
    return {int(r): int(c) for r, c in zip(rows, cols) if iou[r, c] >= min_iou}


def evaluate_pose(root: str | Path, *, split: str | None = None, masks: str = "gt", dilate: bool = True,
                  estimator: PoseEstimator | None = None, segmenter=None, fail_mm: float = 10.0,
                  max_frames: int | None = None, categories=CATEGORIES,
                  progress: bool = False) -> PoseEvaluation:
    """Run the estimator over a dataset and measure its errors.

    Args:
        root: dataset folder written by ``asap generate``.
        split: one split, or None for every split present.
        masks: "gt" (visible ground-truth masks) or "pred" (the segmenter's, IoU-matched).
        dilate: dilate-and-fill depth holes (``vision/pose.yaml`` ``fill``); False estimates
            from the raw valid depth under the mask.
        estimator: default ``PoseEstimator()`` (``vision/pose.yaml``).
        segmenter: for ``masks="pred"``; default :func:`load_segmenter`.
        fail_mm: a position error above this counts as a failure.
        max_frames: evaluate at most this many frames (in name order).
        categories: which object classes to evaluate.
    Raises:
        PoseEvalError: not a dataset, unreadable files, bad camera, missing segmenter.
    """
    root = Path(root)
    if masks not in ("gt", "pred"):
        raise PoseEvalError(f"masks must be 'gt' or 'pred', got {masks!r}")
    if estimator is None:
        estimator = PoseEstimator(load_config())
    if not dilate:
        estimator = PoseEstimator(replace(estimator.config, fill=replace(estimator.config.fill, enabled=False)))
    try:
        ds = open_dataset(root, split=split)
    except DatasetError as exc:
        raise PoseEvalError(str(exc)) from None
    if ds.meta.get("task", "peg") == "skin":
        raise PoseEvalError(f"{root} is a skin dataset: its burns' 3D geometry is measured by `asap eval burns`")
    if masks == "pred" and segmenter is None:
        segmenter = load_segmenter()
    frames = [f for s in ([split] if split is not None else ds.splits) for f in ds.frames(s)]
    if max_frames is not None:
        frames = frames[:max_frames]
    if not frames:
        raise PoseEvalError(f"{root}: no frames to evaluate")
    it = frames
    if progress:
        from tqdm import tqdm

        it = tqdm(frames, desc="eval pose", unit="frame")
    records: list[dict] = []
    for frame in it:
        try:
            records += _evaluate_frame(frame, masks, estimator, segmenter, fail_mm, categories)
        except (DatasetError, ImageError) as exc:      # an unreadable file of the dataset
            raise PoseEvalError(str(exc)) from None
    summary = summarize(records, fail_mm=fail_mm)
    summary.update(data=str(root), masks=masks, dilate=dilate, frames=len(frames), fail_mm=fail_mm,
                   fill=dict(vars(estimator.config.fill)) if dilate else None)
    return PoseEvaluation(records=records, summary=summary)


def _evaluate_frame(frame: Frame, masks, estimator, segmenter, fail_mm, categories) -> list[dict]:
    meta = frame.poses()
    try:
        camera = PinholeCamera.from_dict(meta["camera"])
        T = np.asarray(meta["T_world_cam"], dtype=np.float64)
    except (KeyError, CameraError) as exc:
        raise PoseEvalError(f"bad pose file {frame.pose_path}: {exc}") from exc
    name, split = frame.name, frame.split
    depth = frame.depth()
    ids = frame.instance_ids()
    objs = [o for o in meta["objects"] if o.get("annotated") and o["category"] in categories]
    gt_masks = [ids == o["instance_id"] for o in objs]
    turb = float(meta.get("turbulence", math.nan))
    if masks == "gt":
        # every solid object occludes: instances and the tool shafts (not the liquid or clots)
        instances = (ids > 0) & (ids != CLOT_ID) & (ids != LIQUID_ID)
        use = [(m, instances & ~m) for m in gt_masks]
    else:
        rgb = frame.rgb()
        pred = segmenter.predict(rgb)
        pm = np.asarray(pred.masks, dtype=bool).reshape(-1, *ids.shape)
        pc = np.asarray(pred.classes, dtype=int).reshape(-1)
        match = match_masks(pm, pc, gt_masks, [SEGMENTER_CLASSES.index(o["category"]) for o in objs])
        union = pm.any(axis=0) if len(pm) else np.zeros(ids.shape, bool)
        use = [(pm[match[i]], union & ~pm[match[i]]) if i in match else None for i in range(len(objs))]
    out = []
    for o, u in zip(objs, use):
        Tg = np.asarray(o["T_world_obj"], dtype=np.float64)
        rec = {"frame": name, "split": split, "instance_id": o["instance_id"], "category": o["category"],
               "shape": o.get("shape", ""), "symmetry": int(o.get("symmetry", 0)), "turbulence": turb,
               "submerged_fraction": float(o.get("submerged_fraction", math.nan)),
               "visible_pixels": int(o.get("visible_pixels", 0))}
        if u is None:
            rec.update(valid=False, matched=False, reason="no predicted mask matched", failure=True)
            out.append(rec)
            continue
        mask, occ = u
        pose = estimator.estimate(mask, depth, camera, T, category=o["category"], occluders=occ)
        rec.update(matched=True, valid=pose.valid, reason=pose.reason, confidence=pose.confidence,
                   height_source=pose.height_source, point_count=pose.point_count,
                   valid_before=pose.valid_before, valid_after=pose.valid_after)
        if not pose.valid:
            rec["failure"] = True
            out.append(rec)
            continue
        err = float(np.linalg.norm(pose.position - Tg[:3, 3]) * 1000.0)
        rec.update(err_mm=err, err_xy_mm=float(np.linalg.norm(pose.position[:2] - Tg[:2, 3]) * 1000.0),
                   err_z_mm=float((pose.position[2] - Tg[2, 3]) * 1000.0), shape_pred=pose.shape)
        if o["category"] == "peg":
            gyaw = math.atan2(Tg[1, 0], Tg[0, 0])
            rec["yaw_err_deg"] = math.degrees(yaw_error(pose.yaw, gyaw, rec["symmetry"]))
        elif o["category"] == "tool":
            rec["axis_err_deg"] = math.degrees(math.acos(float(np.clip(pose.rotation[:, 2] @ Tg[:3, 2], -1, 1))))
        rec["failure"] = err > fail_mm
        out.append(rec)
    return out


def _stats(recs: list[dict], fail_mm: float) -> dict:
    errs = np.array([r["err_mm"] for r in recs if "err_mm" in r])
    yaws = np.array([r["yaw_err_deg"] for r in recs if "yaw_err_deg" in r])
    axes = np.array([r["axis_err_deg"] for r in recs if "axis_err_deg" in r])
    def q(a, p):
        return float(np.percentile(a, p)) if len(a) else None

    out = {"n": len(recs), "estimated": int(len(errs)), "median_mm": q(errs, 50), "p95_mm": q(errs, 95),
           "mean_mm": float(errs.mean()) if len(errs) else None,
           "yaw_median_deg": q(yaws, 50), "yaw_p95_deg": q(yaws, 95),
           "failures": int(sum(bool(r.get("failure")) for r in recs)),
           "invalid": int(sum(r.get("matched", True) and not r.get("valid", False) for r in recs)),
           "unmatched": int(sum(not r.get("matched", True) for r in recs)),
           "gross": int(np.sum(errs > fail_mm))}
    if len(axes):
        out["axis_median_deg"] = q(axes, 50)
    shapes = [r for r in recs if r.get("shape_pred") and r.get("shape")]
    if shapes:
        out["shape_accuracy"] = float(np.mean([r["shape_pred"] == r["shape"] for r in shapes]))
    return out


def summarize(records: list[dict], *, fail_mm: float = 10.0) -> dict:
    """Summary: top-level keys for pegs (``median_mm``, ``p95_mm``, ``yaw_median_deg``,
    ``failures``, ...), ``levels`` {turbulence: stats} for pegs, ``submerged`` {bin: stats} for
    pegs, ``categories`` {peg|pole|tool: stats}."""
    pegs = [r for r in records if r["category"] == "peg"]
    summary = dict(_stats(pegs, fail_mm))
    levels: dict[str, dict] = {}
    for t in sorted({round(r["turbulence"], 2) for r in pegs if math.isfinite(r["turbulence"])}):
        levels[f"{t:g}"] = _stats([r for r in pegs if round(r["turbulence"], 2) == t], fail_mm)
    summary["levels"] = levels
    summary["submerged"] = {f"{lo:.2f}-{min(hi, 1.0):.2f}": _stats([r for r in pegs if lo <= r["submerged_fraction"] < hi],
                                                                   fail_mm)
                            for lo, hi in SUBMERGED_BINS}
    summary["categories"] = {c: _stats([r for r in records if r["category"] == c], fail_mm)
                             for c in CATEGORIES if any(r["category"] == c for r in records)}
    return summary


def format_table(summary: dict, title: str = "pose") -> str:
    """Plain-text table: pegs per turbulence level and submerged share, then every class."""
    def f(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    head = f"{'':>16} {'n':>5} {'median mm':>10} {'p95 mm':>8} {'yaw med':>8} {'yaw p95':>8} {'fail':>5} {'invalid':>7}"
    lines = [title, head]

    def row(label, s):
        lines.append(f"{label:>16} {s['n']:>5} {f(s['median_mm']):>10} {f(s['p95_mm']):>8} "
                     f"{f(s['yaw_median_deg']):>8} {f(s['yaw_p95_deg']):>8} {s['failures']:>5} {s['invalid']:>7}")

    for level, s in summary["levels"].items():
        row(f"peg turb {level}", s)
    for b, s in summary["submerged"].items():
        if s["n"]:
            row(f"peg sub {b}", s)
    row("peg all", summary)
    for c, s in summary["categories"].items():
        if c != "peg":
            row(c, s)
            if c == "tool" and s.get("axis_median_deg") is not None:
                lines.append(f"{'':>16} tool shaft axis error median {s['axis_median_deg']:.2f} deg "
                             "(position = jaw pivot)")
    if summary.get("shape_accuracy") is not None:
        lines.append(f"peg shape (hex/tri) recognised: {100 * summary['shape_accuracy']:.1f} %")
    return "\n".join(lines)


def plot_histogram(records: list[dict], path: str | Path, title: str = "peg position error") -> None:
    """Histogram PNG of peg position errors (mm), one series per turbulence level."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    pegs = [r for r in records if r["category"] == "peg" and "err_mm" in r]
    fig = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    levels = sorted({round(r["turbulence"], 2) for r in pegs})
    top = max([5.0] + [min(r["err_mm"], 20.0) for r in pegs])
    bins = np.linspace(0.0, top, 41)
    for t in levels:
        e = np.clip([r["err_mm"] for r in pegs if round(r["turbulence"], 2) == t], 0, top)
        ax.hist(e, bins=bins, histtype="step", linewidth=1.5, label=f"turbulence {t:g} (n={len(e)})")
    ax.axvline(2.0, color="grey", linestyle="--", linewidth=1)
    ax.axvline(5.0, color="grey", linestyle=":", linewidth=1)
    ax.set_xlabel("position error (mm); dashed 2 mm median goal, dotted 5 mm p95 goal")
    ax.set_ylabel("pegs")
    ax.set_title(title)
    if levels:
        ax.legend()
    fig.tight_layout()
    fig.savefig(str(path))
