"""``asap eval fp``: the turbulence sweep behind evaluation/fp_rates.py, end to end.

Generates (or reads) test sequences per turbulence level with a seed disjoint from training
(the same seed at every level, so the scenes differ only in the blood's turbulence), runs the
detector, every stage and the tracker, and writes fp.json, fp.csv, fp.png and report.md, with
95 % intervals from a bootstrap over each level's sequences.
With ``compare``, a second detector (e.g. one trained on calm blood only) runs on the same
frames and the report sets the two side by side (fp_compare.png).
"""

from __future__ import annotations

import importlib.metadata
import platform
import time
from dataclasses import dataclass
from pathlib import Path

from common.dataset_format import open_dataset
from common.files import read_json
from evaluation.fp_rates import STAGES, evaluate_level, load_truth, write_outputs


@dataclass(frozen=True)
class FpSweepRequest:
    out: Path
    levels: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
    # 10 sequences per level, enough for the bootstrap intervals over them (2 before the twelfth
    # session); 60 frames each: in 30-frame sequences the presence stage's 4-frame confirmation
    # is an eighth of every track (seed 9000, turbulence 1: recall 0.77 at 30 frames, 0.84 at 60)
    sequences: int = 10
    frames: int = 60
    seed: int = 9000
    weights: Path | None = None
    compare: Path | None = None          # a second detector's weights, reported side by side
    refiner: str | Path | list | None = "auto"  # box refiners: "auto" (the shipped ones where they fit), "off", path(s)
    data: Path | None = None
    filters: Path | None = None
    tracker: Path | None = None          # tracker YAML (default tracking/sort.yaml); presence off is it with presence: false
    raw_conf: float = 0.1
    workers: int = 2
    size: tuple[int, int] = (640, 480)
    progress: bool = True
    title: str = "False positives under blood turbulence"
    command: str | None = None           # the command line that asked for this run (provenance)


def _level_dir(root: Path, level: float) -> Path:
    return root / f"turb_{level:.2f}"


def ensure_datasets(req: FpSweepRequest) -> dict[str, Path]:
    """One test dataset per level; reused when an earlier run made the same one (same seed,
    counts, size, generator config and package version)."""
    from common.config import load_yaml
    from synthetic.config import DEFAULT_CONFIG, GeneratorConfig
    from synthetic.generate import GenerateRequest, generate

    if req.data is not None:
        root = Path(req.data)
        dirs = [root] if (root / "meta.json").is_file() else sorted(p for p in root.iterdir() if (p / "meta.json").is_file())
        if not dirs:
            raise ValueError(f"no datasets (folders with meta.json) in {root}")
        found = {}
        for d in dirs:
            meta = open_dataset(d).meta       # DatasetError (a ValueError) if incomplete
            lo, hi = meta["turbulence"]
            if lo != hi:
                raise ValueError(f"{d}: the sweep needs one turbulence level per dataset, got {lo}..{hi}")
            if not meta.get("sequence"):
                raise ValueError(f"{d}: the sweep needs sequences (asap generate peg --sequence)")
            if f"{lo:.2f}" in found:
                raise ValueError(f"{d} and {found[f'{lo:.2f}']} have the same turbulence level {lo}")
            found[f"{lo:.2f}"] = d
        return dict(sorted(found.items(), key=lambda kv: float(kv[0])))
    gen_config = load_yaml(GeneratorConfig, DEFAULT_CONFIG)
    out = {}
    for level in req.levels:
        d = _level_dir(req.out / "data", level)
        d.parent.mkdir(parents=True, exist_ok=True)
        meta = read_json(d / "meta.json") if (d / "meta.json").is_file() else {}
        same = (meta.get("seed") == req.seed and meta.get("sequences") == req.sequences
                and meta.get("frames_per_sequence") == req.frames and meta.get("turbulence") == [level, level]
                and meta.get("size") == list(req.size) and _same_config(meta.get("config"), gen_config)
                and meta.get("versions", {}).get("asap-vision") == importlib.metadata.version("asap-vision"))
        if not same:
            generate(GenerateRequest(out=d, frames=req.frames, seed=req.seed, turbulence=(level, level),
                                     config=gen_config,
                                     size=req.size, split="test", sequence=True, sequences=req.sequences,
                                     workers=req.workers, overwrite=True, progress=req.progress))
        out[f"{level:.2f}"] = d
    return out


# Keys whose default changed after datasets were made without them: a recorded config that
# predates the key was made with the value here, not with today's default.
_PREDATED_VALUES = {("tools", "p_insulated_shaft"): 0.0}   # the default was 0 until session 49


def _same_config(recorded: dict | None, config) -> bool:
    """Whether a dataset's recorded generator config is ``config``: read back with the defaults
    for keys it predates (a key added with a default that changes nothing, such as
    ``tools.p_at_peg``, leaves the datasets made before it valid), except the keys of
    ``_PREDATED_VALUES``, read back with the value they had then."""
    from common.config import ConfigError, from_dict

    if not isinstance(recorded, dict):        # none recorded, or a damaged meta.json
        return False
    recorded = {k: dict(v) if isinstance(v, dict) else v for k, v in recorded.items()}
    for (section, key), value in _PREDATED_VALUES.items():
        if isinstance(recorded.get(section), dict):
            recorded[section].setdefault(key, value)
    try:
        return from_dict(type(config), recorded) == config
    except (ConfigError, TypeError):
        return False


def detector_label(weights: Path) -> str:
    """A short name for a detector: the turbulence range of its training data, from its provenance."""
    from vision.detector import provenance

    rec = provenance(weights) or {}
    turb = (rec.get("dataset") or {}).get("turbulence")
    if turb and len(turb) == 2:
        return f"trained on turbulence {turb[0]:g}-{turb[1]:g}"
    return Path(weights).name


def _sweep_detector(detector, levels: dict, filter_cfg, progress: bool, tracker_cfg=None) -> tuple[dict, dict]:
    """Stage metrics and tracking scores of one detector: ({level: {stage: metrics}},
    {level: {"on"|"off": HOTA, MOTA, IDF1, IDSW}}), the tracking scores of a level's sequences
    taken together as the MOTChallenge devkit scores a benchmark (trackeval's
    ``combine_sequences``; before the thirty-eighth session, the mean of the sequences' scores).
    ``levels``: {level: (dataset, paths, truths)}."""
    from tqdm import tqdm

    from evaluation.tracking_metrics import evaluate_tracking_together
    from tracking import MotTable, Sort, read_mot
    from common.images import read_rgb

    metrics, tracking = {}, {}
    for level, (d, paths, truths) in levels.items():
        dets = [detector.predict(read_rgb(p)) for p in tqdm(paths, desc=f"detect turbulence {level}",
                                                            unit="frame", disable=not progress)]
        metrics[level], tracks_on = evaluate_level(truths, dets, filter_cfg, lambda: Sort(tracker_cfg))
        _, tracks_off = evaluate_level(truths, dets, filter_cfg, lambda: Sort(tracker_cfg, presence=False))
        per_mode = {}
        for mode, tracks in (("on", tracks_on), ("off", tracks_off)):
            together = evaluate_tracking_together([(read_mot(d.mot_gt_path(seq)), MotTable.from_tracks(frames, with_class=False),
                                                    len(frames)) for seq, frames in sorted(tracks.items())])
            per_mode[mode] = {k: together[k] for k in ("HOTA", "MOTA", "IDF1", "IDSW")}
        tracking[level] = per_mode
    return metrics, tracking


def run_fp_sweep(req: FpSweepRequest) -> dict:
    from vision.detector import Detector
    from vision.filters import FilterConfig

    for lv in req.levels:
        if not 0.0 <= lv <= 1.0:
            raise ValueError(f"turbulence levels must lie in [0, 1], got {lv}")
    # load every detector before the (long) generation, so bad weights fail at once
    detector = Detector(req.weights, conf=req.raw_conf, refiner=req.refiner)
    other = Detector(req.compare, conf=req.raw_conf, refiner=req.refiner) if req.compare is not None else None
    datasets = ensure_datasets(req)
    filter_cfg = FilterConfig.load(req.filters)
    from tracking.sort import load_config

    tracker_cfg = load_config(req.tracker) if req.tracker is not None else None
    result = {"title": req.title, "levels": list(datasets), "stages": list(STAGES), "metrics": {}, "tracking": {},
              "raw_conf": req.raw_conf, "weights": str(detector.weights), "label": detector_label(detector.weights),
              "refiner": detector.refiner_in_use, "datasets": {},
              "command": req.command,
              "definition": {"fp_ratio": "FP / all detections", "fp_per_frame": "FP / frames",
                             "recall": "TP / visible ground-truth instances", "precision": "TP / detections",
                             "match": "IoU >= 0.5, same class, one to one, greedy by score"},
              "versions": {"python": platform.python_version(),
                           **{p: importlib.metadata.version(p) for p in ("numpy", "torch", "ultralytics", "mujoco")}}}
    t0 = time.perf_counter()
    levels = {}
    for level, path in datasets.items():
        d = open_dataset(path, split="test")
        meta = d.meta
        result["datasets"][level] = {"path": str(path), "seed": meta["seed"], "sequences": meta["sequences"],
                                     "frames_per_sequence": meta["frames_per_sequence"]}
        paths, truths, _ = load_truth(d)
        levels[level] = (d, paths, truths)
    if tracker_cfg is not None:         # only then: a run on the defaults keeps its bytes
        from common.config import to_dict

        result["tracker"] = {"path": str(req.tracker), "config": to_dict(tracker_cfg)}
    result["metrics"], result["tracking"] = _sweep_detector(detector, levels, filter_cfg, req.progress, tracker_cfg)
    result["tracking_scored"] = "together"
    if other is not None:
        metrics, tracking = _sweep_detector(other, levels, filter_cfg, req.progress, tracker_cfg)
        result["compare"] = {"weights": str(other.weights), "label": detector_label(other.weights),
                             "refiner": other.refiner_in_use,
                             "metrics": metrics, "tracking": tracking}
    seeds = sorted({v["seed"] for v in result["datasets"].values()})
    result["seed"] = seeds[0] if len(seeds) == 1 else seeds
    write_outputs(result, req.out)   # no timings in the files: a rerun gives the same bytes
    return {**result, "seconds": round(time.perf_counter() - t0, 1)}
