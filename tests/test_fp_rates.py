"""evaluation/fp_rates: each stage's accounting on hand-built sequences."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vision.detections import Detections
from evaluation.fp_rates import (FP_KINDS, STAGES, Counts, FrameTruth, _rows, evaluate_level, fp_kinds, match_frame,
                                 match_frame_both, touching_other_class, write_outputs)
from tracking import Sort
from vision.filters import FilterConfig

N_FRAMES = 20


def _scene():
    """12 poles in a 2x6 grid and 2 pegs: boxes (G, 4), classes, ids."""
    boxes, cls = [], []
    for gx in (100, 140, 400, 440):
        for gy in (100, 150, 200):
            boxes.append([gx - 4, gy - 8, gx + 4, gy + 8])
            cls.append(1)
    boxes += [[90, 90, 112, 112], [390, 190, 412, 212]]
    cls += [0, 0]
    return np.array(boxes, float), np.array(cls), np.arange(1, len(cls) + 1)


def _truths():
    boxes, cls, ids = _scene()
    return [FrameTruth(0, k, boxes, cls) for k in range(N_FRAMES)]


def _perfect(extra=None):
    boxes, cls, _ = _scene()
    out = []
    for k in range(N_FRAMES):
        d = np.column_stack([boxes, np.full(len(boxes), 0.9), cls])
        if extra is not None and extra(k) is not None:
            d = np.vstack([d, extra(k)])
        out.append(Detections.from_rows(d))
    return out


def _run(dets, **tracker):
    truths = _truths()
    metrics, _ = evaluate_level(truths, dets, FilterConfig(), lambda: Sort(**tracker))
    return metrics


def test_perfect_detector_has_no_false_positives_and_full_recall():
    m = _run(_perfect())
    for s in ("raw", "score", "area", "shape"):
        assert m[s]["fp_ratio"] == 0.0 and m[s]["recall"] == 1.0 and m[s]["precision"] == 1.0
    # the score rule (default) confirms 0.9 detections at once; the count rule reports an
    # object from its 5th frame on (confirmation latency)
    assert m["presence"]["fp_ratio"] == 0.0 and m["presence"]["recall"] == 1.0
    m = _run(_perfect(), presence_rule="count")
    assert m["presence"]["fp_ratio"] == 0.0
    assert m["presence"]["recall"] == pytest.approx((N_FRAMES - 4) / N_FRAMES)


def test_false_positive_outside_the_roi_is_removed_by_the_area_stage():
    m = _run(_perfect(lambda k: np.array([[600, 400, 622, 422, 0.9, 0]])))
    assert m["raw"]["fp"] == N_FRAMES and m["score"]["fp"] == N_FRAMES
    assert m["area"]["fp"] == 0 and m["area"]["recall"] == 1.0


def test_sliver_is_removed_by_the_shape_stage():
    m = _run(_perfect(lambda k: np.array([[200, 150, 240, 156, 0.9, 0]])))   # inside the ROI, w/h ~ 6.7
    assert m["area"]["fp"] == N_FRAMES and m["shape"]["fp"] == 0


def test_two_frame_flicker_is_removed_by_the_presence_stage():
    def flicker(score):
        return lambda k: np.array([[250, 140, 270, 160, score, 0]]) if k in (6, 7) else None
    m = _run(_perfect(flicker(0.5)))          # 2 x -ln(0.5) = 1.39 < 1.6: never confirmed
    assert m["shape"]["fp"] == 2 and m["presence"]["fp"] == 0
    # a 0.9 one is taken at its word by the score rule; the count rule removes it
    assert _run(_perfect(flicker(0.9)))["presence"]["fp"] == 2
    assert _run(_perfect(flicker(0.9)), presence_rule="count")["presence"]["fp"] == 0


def test_low_scores_are_removed_by_the_score_stage():
    m = _run(_perfect(lambda k: np.array([[250, 140, 270, 160, 0.05, 0]])))
    assert m["raw"]["fp"] == N_FRAMES and m["score"]["fp"] == 0
    assert m["raw"]["fp_ratio"] == pytest.approx(1 / 15) and m["raw"]["fp_per_frame"] == 1.0


def test_matching_is_one_to_one_and_class_aware():
    gt = np.array([[0, 0, 10, 10]], float)
    dets = np.array([[0, 0, 10, 10, 0.9, 0], [0, 0, 10, 10, 0.8, 0], [0, 0, 10, 10, 0.95, 1]])
    np.testing.assert_array_equal(match_frame(dets, gt, np.array([0])), [True, False, False])


def test_each_false_positive_is_told_why_it_is_one():
    gt = np.array([[0, 0, 10, 10], [100, 0, 110, 10]], float)     # a peg, then a pole
    gt_cls = np.array([0, 1])
    dets = np.array([[0, 0, 10, 10, 0.9, 0],       # TP
                     [0, 0, 10, 10, 0.8, 0],       # a second box on the taken peg: duplicate
                     [0, 0, 10, 16, 0.7, 0],       # IoU 100/160 = 0.625 but the peg is taken: duplicate
                     [0, 0, 10, 25, 0.6, 0],       # IoU 0.4: loose
                     [5, 5, 25, 25, 0.5, 0],       # IoU 25/475: partial
                     [100, 0, 110, 10, 0.4, 0],    # a peg box on the pole: other class
                     [300, 300, 310, 310, 0.3, 1]])  # on nothing: stray
    tp = match_frame(dets, gt, gt_cls)
    kinds = fp_kinds(dets, tp, gt, gt_cls)
    assert [FP_KINDS[k] if k >= 0 else "tp" for k in kinds] == [
        "tp", "duplicate", "duplicate", "loose", "partial", "other_class", "stray"]
    # with no instance in the frame every box is stray
    assert (fp_kinds(dets, np.zeros(len(dets), bool), np.zeros((0, 4)), np.zeros(0, int))
            == FP_KINDS.index("stray")).all()


def test_the_flicker_counts_as_a_stray_false_positive_stage_by_stage():
    flicker = np.array([[300, 300, 320, 340, 0.9, 0]])
    m = _run(_perfect(lambda k: flicker if k % 5 == 0 else None))
    for s in ("raw", "score"):
        assert m[s]["fp_kinds"] == {**dict.fromkeys(FP_KINDS, 0), "stray": m[s]["fp"]} and m[s]["fp"] == 4
        assert m[s]["per_class"]["peg"]["fp_kinds"]["stray"] == 4


def test_every_false_positive_has_one_kind_per_class_and_stage():
    boxes, cls, _ = _scene()
    loose = np.column_stack([boxes[:3] + [0, 0, 0, 24], np.full(3, 0.95), cls[:3]])        # IoU 16/40 with their poles
    extra = np.vstack([loose, [[300, 300, 320, 340, 0.9, 0]], [[90, 90, 112, 112, 0.5, 0]]])  # a stray, a duplicate peg
    m = _run(_perfect(lambda k: extra))
    for s in STAGES:
        for name, x in m[s]["per_class"].items():
            assert sum(x["fp_kinds"].values()) == x["fp"], (s, name)
        assert sum(m[s]["fp_kinds"].values()) == m[s]["fp"]
    raw = m["raw"]
    assert raw["per_class"]["pole"]["fp_kinds"]["loose"] == 3 * N_FRAMES
    assert raw["per_class"]["peg"]["fp_kinds"] == {**dict.fromkeys(FP_KINDS, 0), "stray": N_FRAMES, "duplicate": N_FRAMES}


def test_recall_is_split_by_contact_with_another_class():
    gt = np.array([[0, 0, 10, 30], [-5, 10, 15, 20], [100, 0, 110, 30]], float)   # pole, peg on it, a pole alone
    gt_cls = np.array([1, 0, 1])
    touching = touching_other_class(gt, gt_cls)
    np.testing.assert_array_equal(touching, [True, True, False])
    dets = np.array([[-5, 10, 15, 20, 0.9, 0], [100, 0, 110, 30, 0.8, 1]])         # the peg and the lone pole
    tp, matched = match_frame_both(dets, gt, gt_cls)
    np.testing.assert_array_equal(tp, [True, True])
    np.testing.assert_array_equal(matched, [False, True, True])
    c = Counts()
    c.add(dets, tp, gt_cls, matched=matched, touching=touching)
    pole = c.summary()["per_class"]["pole"]["recall_by_contact"]
    assert pole["touching"] == {"gt": 1, "tp": 0, "recall": 0.0} and pole["clear"] == {"gt": 1, "tp": 1, "recall": 1.0}
    assert c.summary()["recall_by_contact"]["touching"]["recall"] == 0.5
    # two instances of one class side by side do not count as touching
    assert not touching_other_class(np.array([[0, 0, 10, 10], [5, 0, 15, 10]], float), np.array([1, 1])).any()


def test_outputs_and_json_schema(tmp_path):
    m = _run(_perfect())
    scores = {"HOTA": 0.9, "MOTA": 0.8, "IDF1": 0.85, "IDSW": 3}
    result = {"levels": ["0.50"], "stages": list(STAGES), "metrics": {"0.50": m}, "seed": 1,
              "tracking": {"0.50": {"on": scores, "off": scores}}, "tracking_scored": "together"}
    write_outputs(result, tmp_path)
    fp = json.loads((tmp_path / "fp.json").read_text())
    assert fp["levels"] == ["0.50"] and fp["stages"] == list(STAGES)
    for s in STAGES:
        assert {"fp_ratio", "fp_per_frame", "recall", "precision"} <= set(fp["metrics"]["0.50"][s])
        assert set(fp["metrics"]["0.50"][s]["per_class"]) == {"peg", "pole", "tool"}
        assert fp["metrics"]["0.50"][s]["fp_kinds"] == dict.fromkeys(FP_KINDS, 0)     # a perfect detector
        assert fp["metrics"]["0.50"][s]["recall_by_contact"]["touching"]["recall"] == 1.0
    assert (tmp_path / "fp.png").stat().st_size > 1000 and (tmp_path / "fp.csv").read_text().count("\n") == 1 + 5 * len(STAGES)   # a header, then all, 3 classes and the goal row per stage
    assert not (tmp_path / "fp_compare.png").exists()
    report = (tmp_path / "report.md").read_text()
    assert "FP ratio" in report and "Why the full stack's false positives" in report
    assert "| 0.50 | pole | 1.000 (" in report              # recall by contact: the poles touching pegs
    assert "| 0.50 | peg + pole | 0.000 (" in report       # the goal's classes together
    assert "sequences taken together" in report and "| 0.50 | on | 0.900 | 0.800 | 0.850 | 3 |" in report
    # an fp.json of before the thirty-eighth session averaged the sequences: its report says so
    del result["tracking_scored"]
    write_outputs(result, tmp_path)
    assert "the mean of the sequences' scores" in (tmp_path / "report.md").read_text()


def test_compared_detector_is_written_side_by_side(tmp_path):
    m = _run(_perfect())
    noisy = _run(_perfect(lambda k: np.array([[250, 140, 270, 160, 0.9, 0]]) if k in (6, 7) else None))
    result = {"levels": ["0.50"], "stages": list(STAGES), "metrics": {"0.50": m}, "tracking": {}, "seed": 1,
              "label": "trained on turbulence 0-1",
              "compare": {"weights": "calm.pt", "label": "trained on turbulence 0-0.2", "metrics": {"0.50": noisy}}}
    write_outputs(result, tmp_path)
    rows = (tmp_path / "fp.csv").read_text().splitlines()
    assert rows[0].startswith("detector,") and len(rows) == 1 + 2 * 5 * len(STAGES)
    raw_b = next(r for r in rows if r.startswith("compare,0.50,raw,all,")).split(",")
    assert int(raw_b[6]) == 2                                  # the planted flicker: 2 raw FPs for B only
    report = (tmp_path / "report.md").read_text()
    assert "Side by side" in report and "trained on turbulence 0-0.2" in report
    assert (tmp_path / "fp_compare.png").stat().st_size > 1000


def test_detector_label_reads_the_training_turbulence(tmp_path):
    from evaluation.fp_sweep import detector_label

    run = tmp_path / "run"
    (run / "weights").mkdir(parents=True)
    (run / "weights" / "best.pt").write_bytes(b"x")
    (run / "train.json").write_text(json.dumps({"dataset": {"turbulence": [0.0, 0.2]}}))
    assert detector_label(run / "weights" / "best.pt") == "trained on turbulence 0-0.2"
    (tmp_path / "other.pt").write_bytes(b"x")
    assert detector_label(tmp_path / "other.pt") == "other.pt"


def test_intervals_come_from_resampling_the_sequences():
    boxes, cls, _ = _scene()
    truths = [FrameTruth(seq, k, boxes, cls) for seq in range(4) for k in range(10)]
    dets = []
    for seq in range(4):
        for k in range(10):
            d = np.column_stack([boxes, np.full(len(boxes), 0.9), cls])
            if seq >= 2:        # half the sequences: a false pole and a missed peg per frame
                d = np.vstack([d[:-1], [300, 300, 308, 316, 0.9, 1]])
            dets.append(Detections.from_rows(d))
    m, _ = evaluate_level(truths, dets, FilterConfig(), lambda: Sort())
    raw = m["raw"]
    assert raw["sequences"] == 4
    lo, hi = raw["fp_ratio_ci95"]
    assert lo < raw["fp_ratio"] < hi and lo >= 0.0 and hi <= 1 / 14 + 1e-9   # 1 FP of 14 at worst
    assert raw["per_class"]["peg"]["recall_ci95"][0] < raw["per_class"]["peg"]["recall"] == 0.75
    assert raw["per_class"]["tool"]["recall_ci95"] is None                      # no tool in the truth
    assert raw["per_class"]["pole"]["recall_ci95"] == [1.0, 1.0]
    # pegs and poles together, the goal's figure: the classes' counts summed, its own interval
    goal, peg, pole = raw["goal_classes"], raw["per_class"]["peg"], raw["per_class"]["pole"]
    assert goal["classes"] == ["peg", "pole"]
    assert (goal["fp"], goal["tp"], goal["gt"]) == (peg["fp"] + pole["fp"], peg["tp"] + pole["tp"], peg["gt"] + pole["gt"])
    assert goal["fp_ratio_ci95"][0] < goal["fp_ratio"] < goal["fp_ratio_ci95"][1]
    assert goal["recall_ci95"][0] < goal["recall"] < goal["recall_ci95"][1] == 1.0
    again, _ = evaluate_level(truths, dets, FilterConfig(), lambda: Sort())
    assert again["raw"]["fp_ratio_ci95"] == raw["fp_ratio_ci95"]                  # seeded
    one = _run(_perfect())                                                        # one sequence: no interval
    assert one["raw"]["fp_ratio_ci95"] is None and one["raw"]["sequences"] == 1


def test_goal_classes_leave_the_tools_out_of_their_figures_and_intervals():
    # pegs and poles found perfectly in 4 sequences; tools: a false box every frame and half the
    # tips missed, in two of them. The goal's row must show none of the tools' errors.
    c = Counts()
    gt_cls = np.array([0, 1, 2, 2])
    for seq in range(4):
        for _ in range(5):
            dets = np.array([[0, 0, 10, 10, 0.9, 0], [20, 0, 30, 10, 0.9, 1], [40, 0, 50, 10, 0.9, 2]]
                            + ([[60, 0, 70, 10, 0.9, 2]] if seq < 2 else []), float)
            tp = np.array([True, True, seq >= 2] + ([False] if seq < 2 else []))
            c.add(dets, tp, gt_cls, unit=seq)
    out = c.summary(np.random.default_rng(0))
    goal, every = out["goal_classes"], out
    assert (goal["fp"], goal["tp"], goal["gt"]) == (0, 40, 40) and goal["recall"] == 1.0
    assert goal["fp_ratio_ci95"] == [0.0, 0.0] and goal["recall_ci95"] == [1.0, 1.0]
    assert every["fp"] == 20 and every["fp_ratio_ci95"][1] > 0.0 and every["recall_ci95"][0] < 1.0
    # results written before the row existed still make a report
    del out["goal_classes"]
    assert [n for n, _ in _rows(out)] == ["all", "peg", "pole", "tool"]


def test_a_dataset_recorded_before_a_config_key_existed_is_the_same_config():
    from common.config import to_dict
    from evaluation.fp_sweep import _same_config
    from synthetic.config import GeneratorConfig

    cfg = GeneratorConfig()
    recorded = to_dict(cfg)
    del recorded["tools"]["p_at_peg"]                  # as meta.json read before the key was added
    assert _same_config(recorded, cfg)
    recorded["tools"]["p_holds_peg"] = 0.5
    assert not _same_config(recorded, cfg)
    assert not _same_config(None, cfg) and not _same_config({"no_such_key": 1}, cfg)


def test_a_dataset_recorded_before_the_insulated_shafts_default_has_metal_shafts():
    """tools.p_insulated_shaft was 0 by default until its key's default turned 0.9: a meta.json
    without the key was made with metal shafts, so it is not today's default config."""
    import dataclasses

    from common.config import to_dict
    from evaluation.fp_sweep import _same_config
    from synthetic.config import GeneratorConfig

    cfg = GeneratorConfig()
    recorded = to_dict(cfg)
    del recorded["tools"]["p_insulated_shaft"]
    assert not _same_config(recorded, cfg)
    metal = dataclasses.replace(cfg, tools=dataclasses.replace(cfg.tools, p_insulated_shaft=0.0))
    assert _same_config(recorded, metal)
    assert "p_insulated_shaft" not in recorded["tools"]       # the caller's dict is not changed


def test_a_planted_second_box_on_a_pole_goes_at_the_overlap_stage_and_flickers_at_presence():
    from evaluation.fp_rates import presence_share, report_markdown

    second_box = np.array([[96, 93, 104, 109, 0.6, 1]])        # the first pole again, IoU 0.88
    flicker = np.array([[250, 140, 270, 160, 0.4, 0]])          # a ghost on the board every fifth frame
    m = _run(_perfect(lambda k: np.vstack([second_box, flicker]) if k % 5 == 0 else second_box))
    assert m["shape"]["per_class"]["pole"]["fp_kinds"]["duplicate"] == N_FRAMES
    assert m["overlap"]["per_class"]["pole"]["fp_kinds"]["duplicate"] == 0
    assert m["overlap"]["fp"] == N_FRAMES // 5 and m["overlap"]["recall"] == 1.0
    share = presence_share(m, list(STAGES))
    assert share["all"]["reach"] == N_FRAMES // 5 and share["all"]["left"] == m["presence"]["fp"]
    assert share["all"]["removed"] == 1 - m["presence"]["fp"] / (N_FRAMES // 5) and share["all"]["removed"] > 0.5
    assert share["goal_classes"]["reach"] == N_FRAMES // 5
    report = report_markdown({"levels": ["0.50"], "stages": list(STAGES), "metrics": {"0.50": m}, "seed": 1})
    assert f"| 0.50 | peg + pole | {N_FRAMES // 5} | {m['presence']['fp']} |" in report
    assert presence_share(m, ["raw", "score"]) == {}


def test_a_box_on_an_object_too_faint_to_annotate_is_a_faint_false_positive_not_a_stray_one():
    faint, faint_cls = np.array([[300, 300, 306, 304]], float), np.array([1])       # a pole, 4 x 6 px in sight
    gt, gt_cls = np.array([[0, 0, 10, 30]], float), np.array([1])
    dets = np.array([[299, 299, 307, 305, 0.6, 1],      # on the faint pole
                     [299, 299, 307, 305, 0.6, 0],      # a peg there: no same-class object, a ghost
                     [0, 0, 10, 14, 0.7, 1],            # IoU 14/30 with the annotated pole: loose
                     [500, 0, 510, 10, 0.5, 1]])        # on nothing
    kinds = fp_kinds(dets, np.zeros(4, bool), gt, gt_cls, faint_boxes=faint, faint_cls=faint_cls)
    assert [FP_KINDS[k] for k in kinds] == ["faint", "stray", "loose", "stray"]
    assert [FP_KINDS[k] for k in fp_kinds(dets, np.zeros(4, bool), gt, gt_cls)] == ["stray", "stray", "loose", "stray"]


def test_load_truth_reads_the_objects_too_faint_to_annotate_from_the_pose_records(tiny_sequence):
    import json

    from common.dataset_format import open_dataset
    from evaluation.fp_rates import load_truth

    ds = open_dataset(tiny_sequence, split="test")
    _, truths, _ = load_truth(ds)
    records = [json.loads(p.read_text()) for p in sorted((tiny_sequence / "poses" / "test").glob("*.json"))]
    expected = [[o for o in r["objects"] if not o["annotated"] and o["visible_pixels"] > 0] for r in records]
    assert sum(map(len, expected)) > 0          # at 128 x 96 many objects show under 25 px
    for truth, objs, record in zip(truths, expected, records):
        assert truth.faint.shape == (len(objs), 4) and len(truth.faint_cls) == len(objs)
        assert sorted(truth.faint_cls.tolist()) == sorted(["peg", "pole", "tool"].index(o["category"]) for o in objs)
        assert len(truth.boxes) == sum(o["annotated"] for o in record["objects"])
