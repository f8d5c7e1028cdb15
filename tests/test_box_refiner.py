"""The box refiners (vision/box_refiner.py): crop geometry, the untrained network's identity,
training that must beat its input, verification, the tool refiner's new scores, the detector's
choice of refiners, bad weights."""

from __future__ import annotations

import numpy as np
import pytest

from vision.box_refiner import DEFAULT_REFINER, DEFAULT_TOOL_REFINER, POLE, TOOL, BoxRefiner, CropSpec, build_network, crop_windows, crops, \
    from_window, save_refiner, to_window
from vision.detections import Detections
from vision.detector import DEFAULT_WEIGHTS, WeightsError


def _saved(tmp_path, net=None, **meta):
    path = tmp_path / "refiner.pt"
    save_refiner(net if net is not None else build_network(48), {"crop": CropSpec().__dict__, **meta}, path)
    return path


def test_windows_are_square_around_the_box_with_a_floor_and_round_trip():
    spec = CropSpec(size=48, context=2.5, min_side=32)
    boxes = np.array([[100, 50, 120, 90], [10, 10, 14, 16]], float)     # 20 x 40, and tiny
    w = crop_windows(boxes, spec)
    assert np.allclose(w[0], [110 - 50, 70 - 50, 110 + 50, 70 + 50])    # 2.5 x 40 = 100 px side
    assert np.allclose(w[1, 2:] - w[1, :2], 32)                         # the floor
    assert np.allclose(from_window(to_window(boxes, w), w), boxes)
    assert np.allclose(to_window(boxes[:1], w[:1]), [[0.4, 0.3, 0.6, 0.7]])


def test_crops_mark_the_box_and_leave_outside_the_image_black():
    rgb = np.full((60, 80, 3), 200, np.uint8)
    x, w = crops(rgb, np.array([[0, 0, 10, 20]], float), CropSpec())
    assert x.shape == (1, 4, 48, 48) and x.dtype == np.uint8
    mark = x[0, 3] > 0
    ys, xs = np.nonzero(mark)
    norm = to_window(np.array([[0, 0, 10, 20]], float), w)[0] * 48
    assert abs(xs.min() - norm[0]) <= 1 and abs(xs.max() + 1 - norm[2]) <= 1 and abs(ys.max() + 1 - norm[3]) <= 1
    assert x[0, :3, 0, 0].max() == 0              # the window's corner lies off the image
    assert x[0, :3, 40, 40].min() == 200          # inside it the image


def test_an_untrained_refiner_returns_the_detector_boxes_and_passes_other_classes(tmp_path):
    ref = BoxRefiner(_saved(tmp_path))
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    dets = Detections(np.array([[20, 30, 40, 60], [50, 50, 60, 80], [5, 5, 30, 30]], np.float32),
                      np.array([0.9, 0.5, 0.8]), np.array([POLE, POLE, 0]))
    out = ref.refine(rgb, dets)
    assert np.allclose(out.boxes, dets.boxes, atol=1e-4)       # zero-initialised correction
    assert np.array_equal(out.classes, dets.classes) and np.array_equal(out.scores, dets.scores)
    assert ref.refine(rgb, Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0))).boxes.shape == (0, 4)


def _bars(n, rng, spec):
    """Crops of a bright vertical bar on noise, the input box the true one shifted and scaled."""
    import cv2

    xs, target, inputs = [], [], []
    for _ in range(n):
        rgb = rng.integers(0, 60, (96, 96, 3), dtype=np.uint8)
        cx, cy, w, h = rng.uniform(40, 56), rng.uniform(40, 56), rng.uniform(6, 12), rng.uniform(14, 26)
        true = np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
        cv2.rectangle(rgb, tuple(np.round(true[:2]).astype(int)), tuple(np.round(true[2:]).astype(int) - 1), (230, 230, 230), -1)
        shifted = true + np.r_[rng.normal(0, 0.25, 2) * [w, h], rng.normal(0, 0.25, 2) * [w, h]]
        shifted[2:] = np.maximum(shifted[2:], shifted[:2] + 2)
        x, win = crops(rgb, shifted[None], spec)
        xs.append(x), target.append(to_window(true[None], win)), inputs.append(to_window(shifted[None], win))
    return {"x": np.concatenate(xs), "target": np.concatenate(target).astype(np.float32),
            "input": np.concatenate(inputs).astype(np.float32), "frame": np.arange(n),
            "from_detector": np.ones(n, bool), "frames": n}


def test_training_learns_to_move_a_box_onto_the_bar():
    from vision.training.refiner import evaluate, train

    spec = CropSpec()
    samples = _bars(600, np.random.default_rng(1), spec)
    net, report = train(samples, epochs=6, batch=64, lr=3e-3, seed=0, val_fraction=0.2, progress=False)
    held = samples["frame"] >= 480
    r = evaluate(net, samples, held)
    assert r["det_samples"] == 120
    assert r["det_iou_after"] > r["det_iou_before"] + 0.1, r      # the shifted boxes' IoU ~0.5 -> clearly better
    assert report["history"][-1]["det_iou_after"] == pytest.approx(r["det_iou_after"])


def _bars_and_blanks(n, rng, spec):
    """``_bars``' samples (on a pole) and as many crops of noise alone (off a pole, no box target)."""
    on = _bars(n, rng, spec)
    blank = rng.integers(0, 60, (n, 4, spec.size, spec.size), dtype=np.uint8)
    blank[:, 3] = on["x"][:, 3]                         # the same box marks: only the pixels differ
    order = rng.permutation(2 * n)
    both = {"x": np.concatenate([on["x"], blank]), "target": np.concatenate([on["target"], on["input"]]),
            "input": np.concatenate([on["input"], on["input"]]), "frame": np.r_[on["frame"], on["frame"]],
            "from_detector": np.ones(2 * n, bool), "has_target": np.r_[np.ones(n, bool), np.zeros(n, bool)],
            "positive": np.r_[np.ones(n), np.zeros(n)].astype(np.float32),
            "score": np.full(2 * n, 0.6, np.float32)}
    return {k: v[order] for k, v in both.items()} | {"frames": n}


def test_verification_learns_to_tell_a_bar_from_noise_and_rescores_the_poles(tmp_path):
    from vision.training.refiner import evaluate, train

    spec = CropSpec()
    samples = _bars_and_blanks(400, np.random.default_rng(2), spec)
    net, _ = train(samples, epochs=6, batch=64, lr=3e-3, seed=0, val_fraction=0.2, verify=True, progress=False)
    r = evaluate(net, samples, samples["frame"] >= 320)
    assert r["on_pole_samples"] == r["off_pole_samples"] == 80
    assert r["on_pole_kept_before"] == r["off_pole_kept_before"] == 1.0      # every score 0.6 passes 0.25
    assert r["on_pole_kept_after"] >= 0.9 and r["off_pole_kept_after"] <= 0.1, r
    assert r["det_iou_after"] > r["det_iou_before"], r                       # the boxes still learn

    ref = BoxRefiner(_saved(tmp_path, net, verify=True))
    assert ref.verifies
    rgb = np.random.default_rng(3).integers(0, 60, (96, 96, 3), dtype=np.uint8)
    rgb[30:52, 44:52] = 230                                                  # one bar, and a box on noise
    dets = Detections(np.array([[43, 29, 53, 53], [5, 60, 13, 82], [60, 5, 80, 25]], np.float32),
                      np.array([0.8, 0.8, 0.7]), np.array([POLE, POLE, 0]))
    out = ref.refine(rgb, dets)
    assert out.scores[0] > 0.6 and out.scores[1] < 0.2, out.scores          # the box on noise loses its score
    assert out.scores[2] == pytest.approx(0.7) and np.array_equal(out.boxes[2], dets.boxes[2])   # a peg passes
    assert BoxRefiner(_saved(tmp_path)).refine(rgb, dets).scores.tolist() == pytest.approx(dets.scores.tolist())
    from vision.detector import Detector

    det = Detector.__new__(Detector)                  # the detector's last step, without its network
    det.refiners, det.iou = (ref,), 0.6
    kept = det._refined(rgb, dets, 0.25)               # its threshold applies to the rescored poles
    assert kept.classes.tolist() == [POLE, 0] and kept.scores[0] == pytest.approx(out.scores[0])


def test_the_tool_refiner_scores_its_candidates_afresh_and_keeps_one_box_a_tip(tmp_path):
    """A refiner that reads the detector's scores ("replace"): trained where the score says
    nothing (drawn at random for bars and noise alike), its probability must follow the image, lift
    a tip the detector scored 0.005 over the threshold and sink a 0.9 box on noise; two boxes on
    one bar become one; the detector runs its network down to the candidates' floor for tools only."""
    from vision.training.refiner import evaluate, train

    spec, rng = CropSpec(), np.random.default_rng(4)
    samples = _bars_and_blanks(400, rng, spec)
    samples["score"] = (10.0 ** rng.uniform(-3, 0, len(samples["score"]))).astype(np.float32)
    net, _ = train(samples, epochs=6, batch=64, lr=3e-3, seed=0, val_fraction=0.2, verify=True, score_input=True,
                   cls=TOOL, progress=False)
    r = evaluate(net, samples, samples["frame"] >= 320, cls=TOOL)
    assert r["on_tool_kept_after"] >= 0.9 and r["off_tool_kept_after"] <= 0.1, r
    assert r["on_tool_kept_before"] < 0.9 and r["off_tool_kept_before"] > 0.1      # the random scores alone cannot
    path = _saved(tmp_path, net, verify=True, **{"class": TOOL, "rescore": "replace", "candidate_conf": 0.001,
                                                  "max_candidates": 3})
    ref = BoxRefiner(path)
    assert ref.cls == TOOL and ref.reads_scores
    rgb = np.random.default_rng(5).integers(0, 60, (96, 96, 3), dtype=np.uint8)
    rgb[30:52, 44:52] = 230
    boxes = np.array([[43, 29, 53, 53], [44, 31, 52, 52], [5, 60, 13, 82], [60, 5, 80, 25], [70, 70, 78, 90]], np.float32)
    dets = Detections(boxes, np.array([0.005, 0.004, 0.9, 0.7, 0.001], np.float32), np.array([TOOL, TOOL, TOOL, 0, TOOL]))
    out = ref.refine(rgb, dets, nms_iou=0.5)
    tools = out.classes == TOOL
    assert tools.sum() == 2, out              # the 0.001 box is the 4th candidate (max 3); two boxes on the bar: one
    assert out.scores[tools].max() > 0.5 and out.scores[tools].min() < 0.2, out.scores
    assert out.scores[~tools].tolist() == pytest.approx([0.7])           # a peg passes
    with pytest.raises(ValueError, match="reads the detector's scores"):
        ref.assess(rgb, boxes[:2])
    from vision.detector import Detector

    det = Detector.__new__(Detector)                  # the detector's last step, without its network
    det.refiners, det.iou = (ref,), 0.5
    assert det._raw_conf(0.25) == pytest.approx(0.001)
    low_peg = Detections(np.vstack([boxes, [[1, 1, 9, 9]]]), np.r_[dets.scores, 0.01], np.r_[dets.classes, 0])
    kept = det._refined(rgb, low_peg, 0.25)           # the 0.01 peg is under conf; the tips are judged first
    assert sorted(kept.classes.tolist()) == [0, TOOL] and kept.scores[kept.classes == TOOL][0] > 0.5


def test_bad_refiner_weights_are_a_clear_error(tmp_path):
    with pytest.raises(WeightsError, match="no box refiner weights"):
        BoxRefiner(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="is not box refiner weights.*asap train refiner"):
        BoxRefiner(junk)


def test_the_detector_takes_the_shipped_refiner_only_for_the_weights_it_was_trained_on(tmp_path, monkeypatch):
    import vision.box_refiner as box_refiner
    from vision.detector import _load_refiners
    from vision.onnx_backend import sha256

    weights = tmp_path / "det.pt"
    weights.write_bytes(b"some detector")
    fitting = _saved(tmp_path, detector_sha256=sha256(weights))
    monkeypatch.setattr(box_refiner, "DEFAULT_REFINER", fitting)
    monkeypatch.setattr(box_refiner, "DEFAULT_TOOL_REFINER", tmp_path / "no_tool.pt")
    assert [r.weights for r in _load_refiners("auto", weights)] == [fitting]
    other = tmp_path / "other.pt"
    other.write_bytes(b"another detector")
    assert _load_refiners("auto", other) == ()
    assert _load_refiners("off", weights) == () and _load_refiners(None, weights) == ()
    assert [r.weights for r in _load_refiners(str(fitting), other)] == [fitting]     # named: whatever the detector
    with pytest.raises(ValueError, match="two refiners for one class"):
        _load_refiners([fitting, fitting], weights)
    monkeypatch.setattr(box_refiner, "DEFAULT_REFINER", tmp_path / "none.pt")
    assert _load_refiners("auto", weights) == ()


@pytest.mark.skipif(not DEFAULT_REFINER.is_file(), reason="no shipped pole refiner")
def test_the_shipped_refiner_fits_the_shipped_detector_and_records_its_training():
    from vision.onnx_backend import sha256

    ref = BoxRefiner()
    assert ref.meta["detector_sha256"] == sha256(DEFAULT_WEIGHTS)
    assert ref.meta["command"].startswith("asap train refiner") and "seed" in ref.meta
    last = ref.meta["history"][-1]
    assert last["det_hit_after"] >= last["det_hit_before"] and last["det_iou_after"] > last["det_iou_before"]
    if ref.verifies:         # the boxes off every pole lose far more to the score filter than those on one
        assert last["off_pole_kept_before"] - last["off_pole_kept_after"] > \
            5 * (last["on_pole_kept_before"] - last["on_pole_kept_after"])
    from vision.detector import Detector

    assert [r.cls for r in Detector().refiners][:1] == [POLE] and Detector(refiner="off").refiners == ()


@pytest.mark.skipif(not DEFAULT_TOOL_REFINER.is_file(), reason="no shipped tool refiner")
def test_the_shipped_tool_refiner_fits_the_shipped_detector_and_lifts_the_tips():
    from vision.onnx_backend import sha256

    ref = BoxRefiner(DEFAULT_TOOL_REFINER)
    assert ref.cls == TOOL and ref.reads_scores and ref.candidate_conf <= 0.01 and ref.max_candidates > 0
    assert ref.nms_iou is not None and ref.nms_iou < 0.6          # its own NMS, stricter than the detector's
    assert ref.meta["detector_sha256"] == sha256(DEFAULT_WEIGHTS)
    assert ref.meta["command"].startswith("asap train refiner --class tool") and "seed" in ref.meta
    last = ref.meta["history"][-1]
    assert last["det_hit_after"] > last["det_hit_before"] + 0.3          # held out: 0.44 -> 0.92 at IoU 0.5
    assert last["on_tool_kept_after"] > 3 * last["on_tool_kept_before"] and last["off_tool_kept_after"] < 0.15
    from vision.detector import Detector

    assert sorted(r.cls for r in Detector().refiners) == [POLE, TOOL]


def test_train_refiner_cli_names_a_missing_dataset(tmp_path, capsys):
    from pipeline.cli.main import main

    assert main(["train", "refiner", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "run"), "--quiet"]) == 2
    assert "asap train refiner: error:" in capsys.readouterr().err
    assert main(["train", "refiner", "--class", "tool", "--no-verify", "--data", str(tmp_path), "--out",
                 str(tmp_path / "run"), "--quiet"]) == 2
    assert "needs verification" in capsys.readouterr().err
