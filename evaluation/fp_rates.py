"""False-positive rates under blood turbulence, stage by stage (the paper's experiment).

For each turbulence level the detector runs on test sequences, then each stage of the stack in
order: ``raw`` (detector at a permissive threshold), ``score`` (+ per-class score threshold),
``area`` (+ board-ROI filter), ``shape`` (+ aspect-ratio filter), ``overlap`` (+ one box per
object of the classes whose objects cannot overlap: :func:`vision.filters.overlap_filter`),
``presence`` (+ the tracker's presence confidence: what confirmed tracks report). Definitions,
per level, stage and class:

* a detection is a true positive if it matches a visible ground-truth instance of its class with
  IoU >= 0.5, one to one (greedy in order of decreasing score); otherwise a false positive;
* ``fp_ratio`` = FP / all detections (0 when there are none); ``fp_per_frame`` = FP / frames;
* ``recall`` = TP / ground-truth instances; ``precision`` = TP / detections (1 when none);
* ``fp_ratio_ci95``, ``recall_ci95``: 95 % bootstrap intervals, the sequences resampled with
  replacement (the frames of one sequence are not independent); None with fewer than 2;
* ``fp_kinds``: why each false positive is one (:data:`FP_KINDS`, :func:`fp_kinds`): a second box
  on a taken instance, a loose box (IoU 0.3-0.5), a partial overlap, a box on an instance of
  another class, a box on an object seen with too few pixels to be annotated (``faint``), or none
  of these (``stray``: a ghost);
* ``recall_by_contact``: recall of the instances whose box overlaps (shares area with) the box of
  an instance of another class (``touching``: a pole with a peg on it, jaws at a peg) and of the
  rest (``clear``);
* ``goal_classes``: the same figures for pegs and poles together (:data:`GOAL_CLASSES`), the
  classes of issue 16's full-stack goal (FP ratio <= 0.01, recall >= 0.95), with intervals.

The board ROI of the area stage is the union of the per-frame pole ROIs seen so far in the
sequence (the camera is fixed): one frame's poles may be partly missed.

Ground-truth instances are the annotated ones (at least ``min_visible_pixels`` visible).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.dataset_format import Dataset
from common.boxes import iou_matrix, xywh_to_xyxy
from vision.detections import Detections
from vision.detector import CLASS_NAMES

STAGES = ("raw", "score", "area", "shape", "overlap", "presence")
#: The classes whose full-stack FP ratio and recall the project's goal names, taken together.
GOAL_CLASSES = ("peg", "pole")
_GOAL_INDEX = [CLASS_NAMES.index(n) for n in GOAL_CLASSES]


def match_frame(dets: np.ndarray, gt_boxes: np.ndarray, gt_cls: np.ndarray, iou_threshold: float = 0.5) -> np.ndarray:
    """bool (N,): which detections (N, 6) are true positives, greedy by score, same class, 1-to-1."""
    return match_frame_both(dets, gt_boxes, gt_cls, iou_threshold)[0]


def match_frame_both(dets: np.ndarray, gt_boxes: np.ndarray, gt_cls: np.ndarray,
                     iou_threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """:func:`match_frame`'s matching seen from both sides: bool (N,) true-positive detections
    and bool (G,) matched ground-truth instances."""
    tp = np.zeros(len(dets), bool)
    taken = np.zeros(len(gt_boxes), bool)
    if len(dets) == 0 or len(gt_boxes) == 0:
        return tp, taken
    iou = iou_matrix(dets[:, :4], gt_boxes)
    iou[dets[:, 5][:, None].astype(int) != gt_cls[None].astype(int)] = 0.0
    for i in np.argsort(-dets[:, 4], kind="stable"):
        cand = np.where(taken, -1.0, iou[i])
        j = int(np.argmax(cand))
        if cand[j] >= iou_threshold:
            tp[i] = True
            taken[j] = True
    return tp, taken


def touching_other_class(gt_boxes: np.ndarray, gt_cls: np.ndarray) -> np.ndarray:
    """bool (G,): which instances' boxes (G, 4) xyxy share area with a box of an instance of
    another class (a pole with a peg on it, jaws at a peg; boxes that only meet at an edge do
    not): where occlusion and clutter make detection hardest."""
    if len(gt_boxes) < 2:
        return np.zeros(len(gt_boxes), bool)
    b = np.asarray(gt_boxes, float)
    other = gt_cls[:, None].astype(int) != gt_cls[None, :].astype(int)
    return ((iou_matrix(b, b) > 0) & other).any(axis=1)


#: Why a false positive is one, from its overlaps with the frame's visible instances:
#: ``duplicate`` IoU >= the match threshold with a same-class instance another detection took;
#: ``loose`` 0.3 <= IoU < the threshold with a same-class instance (mostly a near miss in the
#: localisation of a small box; also a loose second box on an instance another detection took);
#: ``partial`` 0 < IoU < 0.3 with a same-class instance; ``other_class`` no same-class overlap
#: but IoU >= the threshold with an instance of another class; ``faint`` none of these, but it
#: overlaps a same-class object seen with too few pixels to be annotated (under the generator's
#: ``min_visible_pixels``: a real object, not a ghost); ``stray`` none of these (a ghost).
FP_KINDS = ("duplicate", "loose", "partial", "other_class", "faint", "stray")
LOOSE_IOU = 0.3


def _best_overlaps(dets: np.ndarray, boxes: np.ndarray, cls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each detection's (N, 6) best IoU with an instance of its class and of another class among
    ``boxes`` (G, 4) of classes ``cls`` (G,): two float (N,) arrays (0 with no instance)."""
    if not len(boxes) or not len(dets):
        return np.zeros(len(dets)), np.zeros(len(dets))
    iou = iou_matrix(dets[:, :4], boxes)
    same = dets[:, 5][:, None].astype(int) == np.asarray(cls)[None].astype(int)
    return np.where(same, iou, 0.0).max(axis=1), np.where(same, 0.0, iou).max(axis=1)


def fp_kinds(dets: np.ndarray, tp: np.ndarray, gt_boxes: np.ndarray, gt_cls: np.ndarray,
             iou_threshold: float = 0.5, *, faint_boxes: np.ndarray | None = None,
             faint_cls: np.ndarray | None = None) -> np.ndarray:
    """int64 (N,): for each detection (N, 6) its index in :data:`FP_KINDS`, or -1 for a true
    positive (``tp``, bool (N,), from :func:`match_frame` with the same threshold).
    ``faint_boxes`` (F, 4) and ``faint_cls`` (F,): the frame's objects seen with too few pixels
    to be annotated (:attr:`FrameTruth.faint`); without them no false positive is ``faint``."""
    kind = np.full(len(dets), -1, np.int64)
    fp = np.flatnonzero(~tp)
    if not len(fp):
        return kind
    best_same, best_other = _best_overlaps(dets[fp], gt_boxes, gt_cls)
    faint = np.zeros(len(fp), bool)
    if faint_boxes is not None and len(faint_boxes):
        faint = _best_overlaps(dets[fp], faint_boxes, faint_cls)[0] > 0.0
    kind[fp] = np.select([best_same >= iou_threshold, best_same >= LOOSE_IOU, best_same > 0.0,
                          best_other >= iou_threshold, faint],
                         [FP_KINDS.index(k) for k in ("duplicate", "loose", "partial", "other_class", "faint")],
                         FP_KINDS.index("stray"))
    return kind


BOOTSTRAP_RESAMPLES = 2000


def _recall_by_contact(row: np.ndarray) -> dict:
    """{"touching"|"clear": {"gt", "tp", "recall"}} from (touching gt, tp, clear gt, tp) counts."""
    return {name: {"gt": int(row[i]), "tp": int(row[i + 1]),
                   "recall": float(row[i + 1] / row[i]) if row[i] else float("nan")}
            for name, i in (("touching", 0), ("clear", 2))}


@dataclass
class Counts:
    """Running counts of detections, true positives and ground truth per sequence (for the
    bootstrap) and class; the totals are their sums (``_totals``)."""

    frames: int = 0
    units: dict = field(default_factory=dict)     # sequence -> (3, 3) int64 rows dets, tp, gt; columns classes
    kinds: np.ndarray = field(default_factory=lambda: np.zeros((3, len(FP_KINDS)), np.int64))  # class x FP kind
    # class x (instances touching another class's, of them matched, instances clear, of them matched)
    by_contact: np.ndarray = field(default_factory=lambda: np.zeros((3, 4), np.int64))

    def add(self, dets: np.ndarray, tp: np.ndarray, gt_cls: np.ndarray, unit: int = 0,
            kinds: np.ndarray | None = None, matched: np.ndarray | None = None,
            touching: np.ndarray | None = None) -> None:
        """One frame: detections (N, 6), their TP flags (N,), the instances' classes and, if
        given, the detections' :func:`fp_kinds` and the instances' matched and
        :func:`touching_other_class` flags (bool (G,) each)."""
        cls = dets[:, 5].astype(int) if len(dets) else np.zeros(0, int)
        row = np.stack([np.bincount(cls, minlength=3)[:3], np.bincount(cls[tp], minlength=3)[:3],
                        np.bincount(gt_cls.astype(int), minlength=3)[:3]])
        self.frames += 1
        self.units[unit] = self.units.get(unit, np.zeros((3, 3), np.int64)) + row
        if kinds is not None:
            fp = kinds >= 0
            np.add.at(self.kinds, (cls[fp], kinds[fp]), 1)
        if matched is not None and touching is not None:
            g = gt_cls.astype(int)
            for col, sel in ((0, touching), (1, touching & matched), (2, ~touching), (3, ~touching & matched)):
                np.add.at(self.by_contact, (g[sel], col), 1)

    def _totals(self) -> np.ndarray:
        """(3 rows dets, tp, gt; 3 classes) summed over the sequences."""
        return sum(self.units.values(), np.zeros((3, 3), np.int64))

    def intervals(self, rng: np.random.Generator, resamples: int = BOOTSTRAP_RESAMPLES) -> dict | None:
        """95 % bootstrap intervals over the sequences: {"all"|class|"goal_classes": {"fp_ratio":
        [lo, hi], "recall": [lo, hi] or None}}; None with fewer than 2 sequences."""
        if len(self.units) < 2:
            return None
        table = np.stack([self.units[u] for u in sorted(self.units)]).astype(float)      # (U, 3 rows, 3 classes)
        n = len(table)
        draws = np.stack([np.bincount(rng.integers(0, n, n), minlength=n) for _ in range(resamples)]).astype(float)
        sums = np.einsum("ru,uqc->rqc", draws, table)                                     # (R, 3 rows, 3 classes)
        sums = np.concatenate([sums.sum(axis=2, keepdims=True), sums,                      # "all" first,
                               sums[:, :, _GOAL_INDEX].sum(axis=2, keepdims=True)], axis=2)  # the goal's last
        out = {}
        for c, name in enumerate(["all", *CLASS_NAMES, "goal_classes"]):
            dets, tp, gt = sums[:, 0, c], sums[:, 1, c], sums[:, 2, c]
            fp_ratio = np.where(dets > 0, (dets - tp) / np.maximum(dets, 1), 0.0)
            recall = tp[gt > 0] / gt[gt > 0]
            out[name] = {"fp_ratio": [float(v) for v in np.percentile(fp_ratio, [2.5, 97.5])],
                         "recall": [float(v) for v in np.percentile(recall, [2.5, 97.5])] if len(recall) else None}
        return out

    @staticmethod
    def _metrics(dets: int, tp: int, gt: int, frames: int) -> dict:
        fp = dets - tp
        return {"detections": int(dets), "tp": int(tp), "fp": int(fp), "gt": int(gt), "frames": int(frames),
                "fp_ratio": fp / dets if dets else 0.0, "fp_per_frame": fp / frames if frames else 0.0,
                "recall": tp / gt if gt else float("nan"), "precision": tp / dets if dets else 1.0}

    def _figures(self, classes: list[int]) -> dict:
        """Counts, rates, FP kinds and recall by contact of the classes ``classes`` (indices
        into :data:`CLASS_NAMES`) taken together."""
        dets, tp, gt = self._totals()[:, classes].sum(axis=1)
        out = self._metrics(dets, tp, gt, self.frames)
        out["fp_kinds"] = dict(zip(FP_KINDS, (int(v) for v in self.kinds[classes].sum(axis=0))))
        out["recall_by_contact"] = _recall_by_contact(self.by_contact[classes].sum(axis=0))
        return out

    def summary(self, rng: np.random.Generator | None = None) -> dict:
        """Totals and rates, overall, per class and for the goal's classes together
        (``goal_classes``); with ``rng``, their 95 % intervals too."""
        out = self._figures(list(range(len(CLASS_NAMES))))
        out["per_class"] = {n: self._figures([i]) for i, n in enumerate(CLASS_NAMES)}
        out["goal_classes"] = {**self._figures(_GOAL_INDEX), "classes": list(GOAL_CLASSES)}
        if rng is not None:
            ci = self.intervals(rng)
            out["sequences"] = len(self.units)
            for name, x in _rows(out):
                x["fp_ratio_ci95"] = ci[name]["fp_ratio"] if ci else None
                x["recall_ci95"] = ci[name]["recall"] if ci else None
        return out


@dataclass(frozen=True)
class FrameTruth:
    sequence: int
    frame: int            # 0-based within its sequence
    boxes: np.ndarray     # (G, 4) xyxy visible boxes
    cls: np.ndarray       # (G,) 0 peg, 1 pole, 2 tool
    # objects in sight with too few pixels to be annotated (the generator's min_visible_pixels):
    # not to be found, but a box on one is a real object's (FP kind "faint"), not a ghost's
    faint: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))     # (F, 4) xyxy visible boxes
    faint_cls: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # (F,)


def _faint_objects(frame) -> list[dict]:
    """The frame's objects (its ``poses/`` record) in sight but not annotated: too few visible
    pixels. Empty without the record (a dataset of only images and COCO boxes)."""
    if not frame.pose_path.is_file():
        return []
    return [o for o in frame.poses()["objects"]
            if not o.get("annotated", True) and o.get("visible_pixels", 0) > 0 and o.get("category") in CLASS_NAMES]


def load_truth(ds: Dataset, split: str = "test") -> tuple[list[Path], list[FrameTruth], list[float]]:
    """Image paths, per-frame ground truth and turbulence of a split of ``ds``, in (sequence, frame) order."""
    anns = ds.annotations_by_image(split)
    paths, truths, turb = [], [], []
    for seq, frames in ds.sequences(split).items():
        for f in frames:
            a = anns.get(f.image_id, [])
            faint = _faint_objects(f)
            truths.append(FrameTruth(seq, f.frame_in_sequence or 0, xywh_to_xyxy([b["bbox"] for b in a]),
                                     np.array([b["category_id"] - 1 for b in a], int),
                                     xywh_to_xyxy([o["bbox"] for o in faint]).reshape(-1, 4),
                                     np.array([CLASS_NAMES.index(o["category"]) for o in faint], int)))
            paths.append(f.image_path)
            turb.append(f.turbulence)
    return paths, truths, turb


@dataclass(frozen=True)
class StageOutputs:
    """One frame's detections after each cumulative stage."""

    by_stage: dict[str, np.ndarray]   # stage name -> (K, 6) float64 rows [x1, y1, x2, y2, score, class]
    tracks: np.ndarray                # (M, 8) the tracker's reported tracks (``tracking.sort`` rows)


def stage_outputs(dets: Detections, filter_cfg, tracker, roi_accumulator) -> StageOutputs:
    """``dets`` (one frame of a sequence) after each cumulative stage; the sequence's
    ``tracker`` and board-ROI accumulator are updated."""
    from vision.filters import apply_filters

    d = dets.rows().astype(np.float64)
    reports = apply_filters(dets, filter_cfg, roi_accumulator=roi_accumulator).reports
    out = {"raw": d}
    alive = np.ones(len(d), bool)
    for r in reports:
        alive[r.removed_index] = False
        out[r.name] = d[alive]
    t = tracker.update(out[reports[-1].name]).tracks      # what every filter kept
    # what a confirmed track reports: its box, the score of its last detection, its class
    out["presence"] = np.column_stack([t[:, :4], t[:, 5], t[:, 6]]) if len(t) else np.zeros((0, 6))
    return StageOutputs(by_stage=out, tracks=t)


def evaluate_level(truths: list[FrameTruth], detections: list[Detections], filter_cfg,
                   tracker_factory, *, seed: int = 0) -> tuple[dict, dict[int, list[tuple[int, np.ndarray]]]]:
    """Counts per stage for one turbulence level, with bootstrap intervals over its sequences
    (``seed``); also the presence-stage tracks per sequence."""
    from vision.filters import RoiAccumulator

    counts = {s: Counts() for s in STAGES}
    tracks: dict[int, list] = {}
    tracker, roi, current = None, None, None
    for truth, dets in zip(truths, detections):
        if truth.sequence != current:
            tracker, roi, current = tracker_factory(), RoiAccumulator(filter_cfg), truth.sequence
        outs = stage_outputs(dets, filter_cfg, tracker, roi)
        touching = touching_other_class(truth.boxes, truth.cls)
        for s in STAGES:
            rows = outs.by_stage[s]
            tp, matched = match_frame_both(rows, truth.boxes, truth.cls)
            kinds = fp_kinds(rows, tp, truth.boxes, truth.cls, faint_boxes=truth.faint, faint_cls=truth.faint_cls)
            counts[s].add(rows, tp, truth.cls, unit=truth.sequence, kinds=kinds, matched=matched, touching=touching)
        tracks.setdefault(truth.sequence, []).append((truth.frame + 1, outs.tracks))
    rng = np.random.default_rng(seed)
    return {s: c.summary(rng) for s, c in counts.items()}, tracks


def plot(result: dict, path: Path) -> None:
    """FP ratio vs turbulence (one line per stage) beside recall vs turbulence."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    levels = [float(v) for v in result["levels"]]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for s in result["stages"]:
        m = [result["metrics"][lv][s] for lv in result["levels"]]
        axes[0].plot(levels, [x["fp_ratio"] for x in m], marker="o", label=s)
        axes[1].plot(levels, [x["recall"] for x in m], marker="o", label=s)
    axes[0].set(xlabel="turbulence", ylabel="FP / detections", title="false-positive ratio")
    axes[1].set(xlabel="turbulence", ylabel="TP / ground truth", title="recall", ylim=(0, 1.02))
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(title="stage (cumulative)")
    fig.suptitle(result.get("title", "false positives under blood turbulence"))
    fig.tight_layout()
    _save_figure(fig, path)


def _save_figure(fig, path: Path) -> None:
    # written under a temporary name first: a crash never leaves a half-written PNG
    import matplotlib.pyplot as plt

    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def plot_comparison(result: dict, path: Path) -> None:
    """Raw and full-stack FP ratio, and full-stack recall, vs turbulence for both detectors."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    levels = [float(v) for v in result["levels"]]
    last = result["stages"][-1]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for (label, metrics), colour in zip(_detectors(result), ("tab:blue", "tab:red")):
        for stage, style in (("raw", "--"), (last, "-")):
            axes[0].plot(levels, [metrics[lv][stage]["fp_ratio"] for lv in result["levels"]], style, marker="o",
                         color=colour, label=f"{label}: {stage}")
        axes[1].plot(levels, [metrics[lv][last]["recall"] for lv in result["levels"]], "-", marker="o",
                     color=colour, label=f"{label}: {last}")
    axes[0].set(xlabel="turbulence", ylabel="FP / detections", title="false-positive ratio")
    axes[1].set(xlabel="turbulence", ylabel="TP / ground truth", title="recall", ylim=(0, 1.02))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("two detectors on the same sequences")
    fig.tight_layout()
    _save_figure(fig, path)


def _detectors(result: dict) -> list[tuple[str, dict]]:
    """(label, metrics) of the main detector and, if the sweep had one, the compared one."""
    out = [(result.get("label") or "detector", result["metrics"])]
    if result.get("compare"):
        out.append((result["compare"].get("label") or "compare", result["compare"]["metrics"]))
    return out


def write_outputs(result: dict, out: Path) -> None:
    """fp.json, fp.csv, fp.png and report.md under ``out`` (and fp_compare.png with a compared
    detector). CSV column ``detector`` is ``main`` or ``compare``."""
    from common.files import atomic_write_json, atomic_write_text, json_safe

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "fp.json", json_safe(result))
    rows = ["detector,level,stage,class,detections,tp,fp,gt,frames,fp_ratio,fp_per_frame,recall,precision,"
            "fp_ratio_lo,fp_ratio_hi,recall_lo,recall_hi"]
    for which, (_, metrics) in zip(("main", "compare"), _detectors(result)):
        for lv in result["levels"]:
            for s in result["stages"]:
                m = metrics[lv][s]
                for name, x in _rows(m):
                    ends = [f"{v:.4f}" for key in ("fp_ratio_ci95", "recall_ci95")
                            for v in (x.get(key) or (float("nan"),) * 2)]
                    rows.append(f"{which},{lv},{s},{name},{x['detections']},{x['tp']},{x['fp']},{x['gt']},"
                                f"{x['frames']},{x['fp_ratio']:.4f},{x['fp_per_frame']:.4f},{x['recall']:.4f},"
                                f"{x['precision']:.4f}," + ",".join(ends))
    atomic_write_text(out / "fp.csv", "\n".join(rows) + "\n")
    plot(result, out / "fp.png")
    if result.get("compare"):
        plot_comparison(result, out / "fp_compare.png")
    atomic_write_text(out / "report.md", report_markdown(result))


def _ends(ci) -> str:
    return f"{ci[0]:.3f}-{ci[1]:.3f}" if ci else "-"


def report_markdown(result: dict) -> str:
    lines = [f"# {result.get('title', 'False positives under blood turbulence')}", "",
             f"Command: `{result.get('command', '')}`  ", f"Seed: {result.get('seed')}  ",
             f"Weights: {result.get('weights')}  ", f"Pole box refiner: {result.get('refiner') or 'none'}  ",
             f"Versions: {result.get('versions')}", "",
             "FP ratio = FP / all detections; recall = TP / visible ground-truth instances; a TP needs "
             "IoU >= 0.5 with a same-class instance, one to one. Stages are cumulative.", "",
             "| turbulence | " + " | ".join(f"{s} FP ratio / recall" for s in result["stages"]) + " |",
             "|---" * (len(result["stages"]) + 1) + "|"]
    for lv in result["levels"]:
        cells = [f"{result['metrics'][lv][s]['fp_ratio']:.3f} / {result['metrics'][lv][s]['recall']:.3f}"
                 for s in result["stages"]]
        lines.append(f"| {lv} | " + " | ".join(cells) + " |")
    lines += _presence_share_markdown(result)
    last = result["stages"][-1]
    lines += ["", f"Full stack ({last} stage) with 95 % intervals (bootstrap over the level's sequences; "
              "- with fewer than 2), overall and per class:", "",
              "| turbulence | class | FP ratio (95 % CI) | FP/frame | recall (95 % CI) | precision |",
              "|---|---|---|---|---|---|"]
    for lv, name, x in _full_stack_rows(result, last):
        lines.append(f"| {lv} | {name} | {x['fp_ratio']:.3f} ({_ends(x.get('fp_ratio_ci95'))}) | "
                     f"{x['fp_per_frame']:.3f} | {x['recall']:.3f} ({_ends(x.get('recall_ci95'))}) | "
                     f"{x['precision']:.3f} |")
    lines += ["", f"Why the full stack's false positives are false ({last} stage; duplicate: IoU >= 0.5 with a "
              "same-class instance another box took; loose: IoU 0.3-0.5 with one, mostly a near miss; partial: "
              "IoU under 0.3; other class: IoU >= 0.5 with another class's instance only; stray: none of these):", "",
              "| turbulence | class | FP | " + " | ".join(k.replace("_", " ") for k in FP_KINDS) + " |",
              "|---|---|---|" + "---|" * len(FP_KINDS)]
    for lv, name, x in _full_stack_rows(result, last):
        # results written before a kind existed show "-" for it
        lines.append(f"| {lv} | {name} | {x['fp']} | " + " | ".join(str(x["fp_kinds"].get(n, "-")) for n in FP_KINDS) + " |")
    lines += ["", f"Full stack recall ({last} stage) of instances whose box overlaps another class's "
              "(a pole with a peg on it, jaws at a peg) and of those clear of every other class:", "",
              "| turbulence | class | touching: recall (TP / instances) | clear: recall (TP / instances) |",
              "|---|---|---|---|"]
    for lv, name, x in _full_stack_rows(result, last):
        c = x["recall_by_contact"]
        lines.append(f"| {lv} | {name} | " + " | ".join(
            f"{c[k]['recall']:.3f} ({c[k]['tp']} / {c[k]['gt']})" for k in ("touching", "clear")) + " |")
    if result.get("tracking"):
        scored = ("the sequences taken together, as the MOTChallenge devkit" if result.get("tracking_scored") == "together"
                  else "the mean of the sequences' scores")
        lines += ["", f"Tracking (all classes, trackeval; {scored}):", "", "| turbulence | presence | HOTA | MOTA | IDF1 | IDSW |",
                  "|---|---|---|---|---|---|"]
        for lv, t in result["tracking"].items():
            for mode, m in t.items():
                lines.append(f"| {lv} | {mode} | {m['HOTA']:.3f} | {m['MOTA']:.3f} | {m['IDF1']:.3f} | {m['IDSW']} |")
    lines += ["", "![FP ratio and recall vs turbulence](fp.png)", ""]
    if result.get("compare"):
        lines += _comparison_markdown(result)
    return "\n".join(lines)


def presence_share(metrics: dict, stages: list[str]) -> dict[str, dict]:
    """What the presence stage removes of the false positives that reach it (the stage before
    it), per row of :func:`_rows` of one level's ``metrics``: {row: {"reach", "left", "removed"}};
    ``removed`` is the fraction (NaN when none reach it). Empty without a presence stage."""
    if "presence" not in stages or stages.index("presence") == 0:
        return {}
    before = stages[stages.index("presence") - 1]
    out = {}
    for (name, b), (_, a) in zip(_rows(metrics[before]), _rows(metrics["presence"])):
        out[name] = {"reach": int(b["fp"]), "left": int(a["fp"]),
                     "removed": 1.0 - a["fp"] / b["fp"] if b["fp"] else float("nan")}
    return out


def _presence_share_markdown(result: dict) -> list[str]:
    stages = result["stages"]
    if "presence" not in stages or stages.index("presence") == 0:
        return []
    lines = ["", f"What the presence stage removes of the false positives that reach it (from the "
             f"{stages[stages.index('presence') - 1]} stage):", "",
             "| turbulence | class | FP reaching it | FP left | removed |", "|---|---|---|---|---|"]
    for lv in result["levels"]:
        for name, x in presence_share(result["metrics"][lv], stages).items():
            label = " + ".join(GOAL_CLASSES) if name == "goal_classes" else name
            lines.append(f"| {lv} | {label} | {x['reach']} | {x['left']} | {100 * x['removed']:.1f} % |")
    return lines


def _rows(m: dict) -> list[tuple[str, dict]]:
    """("all", m), each class's, then the goal's classes together ("goal_classes"; results
    written before it have none) of one level and stage's metrics ``m``."""
    return [("all", m), *m["per_class"].items(), *([("goal_classes", m["goal_classes"])] if "goal_classes" in m else [])]


def _full_stack_rows(result: dict, stage: str):
    """(level, row name, metrics) of :func:`_rows` for every level of ``result``'s ``stage``;
    the goal's row named as its classes ("peg + pole")."""
    for lv in result["levels"]:
        for name, x in _rows(result["metrics"][lv][stage]):
            yield lv, " + ".join(x["classes"]) if name == "goal_classes" else name, x


def _comparison_markdown(result: dict) -> list[str]:
    (a_label, a), (b_label, b) = _detectors(result)
    last = result["stages"][-1]
    lines = ["## Side by side", "", f"A: {a_label} (`{result.get('weights')}`)  ",
             f"B: {b_label} (`{result['compare'].get('weights')}`)  ", "Same sequences, filters and tracker.", "",
             "| turbulence | A raw FP ratio | B raw FP ratio | A raw FP/frame | B raw FP/frame | "
             f"A {last} FP ratio / recall | B {last} FP ratio / recall |", "|---|---|---|---|---|---|---|"]
    for lv in result["levels"]:
        ra, rb, fa, fb = a[lv]["raw"], b[lv]["raw"], a[lv][last], b[lv][last]
        lines.append(f"| {lv} | {ra['fp_ratio']:.3f} | {rb['fp_ratio']:.3f} | {ra['fp_per_frame']:.2f} | "
                     f"{rb['fp_per_frame']:.2f} | {fa['fp_ratio']:.3f} / {fa['recall']:.3f} | "
                     f"{fb['fp_ratio']:.3f} / {fb['recall']:.3f} |")
    lines += ["", "B, every stage (FP ratio / recall):", "",
              "| turbulence | " + " | ".join(result["stages"]) + " |", "|---" * (len(result["stages"]) + 1) + "|"]
    for lv in result["levels"]:
        lines.append(f"| {lv} | " + " | ".join(f"{b[lv][s]['fp_ratio']:.3f} / {b[lv][s]['recall']:.3f}"
                                              for s in result["stages"]) + " |")
    lines += ["", "![both detectors](fp_compare.png)", ""]
    return lines
