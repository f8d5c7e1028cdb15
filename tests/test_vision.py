"""vision/: detector and segmenter plumbing on tiny training runs, and their output contracts."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision.detections import Detections
from vision.detector import DEFAULT_WEIGHTS, Detector, WeightsError
from common.images import ImageError, read_rgb


def _first_image(ds: Path) -> np.ndarray:
    return read_rgb(sorted((ds / "images").rglob("*.png"))[0])


def test_training_writes_weights_and_provenance(tiny_detector, tiny_dataset):
    assert (tiny_detector / "weights" / "best.pt").is_file()
    rec = json.loads((tiny_detector / "train.json").read_text())
    assert rec["seed"] == 0 and rec["dataset"]["seed"] == 3 and rec["classes"] == ["peg", "pole", "tool"]
    assert rec["model_yaml"] == "yolov3-tiny-asap.yaml"


class _Interrupted(Exception):
    pass


def test_an_interrupted_training_resumes_and_only_then_looks_complete(labelled_tiny_dataset, tmp_path, monkeypatch):
    """A 2-epoch run (FCOS's smallest-box assignment) stopped after its first epoch leaves no
    train.json; ``resume`` with another request (size, assigner) is refused naming what differs,
    the same request trains the second epoch (not the first again), with the run's assigner in
    both runs' losses, and writes train.json with both commands."""

    from ultralytics.utils.callbacks import base

    from vision.training import assignment
    from vision.training.detector import TrainRequest, train_detector

    contests = []
    smallest = assignment.smallest_box_assigner()

    class Counted(smallest):
        def select_highest_overlaps(self, *args):
            contests.append(1)
            return super().select_highest_overlaps(*args)

    monkeypatch.setattr(assignment, "smallest_box_assigner", lambda: Counted)

    def stop_after_first_epoch(trainer):
        raise _Interrupted

    trained_with = []                   # the assigner of the loss each training batch used
    threads = []                        # and torch's threads then

    def record_assigner(trainer):
        import torch
        from ultralytics.utils.torch_utils import unwrap_model

        trained_with.append(type(unwrap_model(trainer.model).criterion.assigner))
        threads.append(torch.get_num_threads())

    def record_val_threads(validator):
        import torch

        val_threads.append(torch.get_num_threads())

    val_threads = []                    # torch's threads in each validation batch (the final one's too)
    monkeypatch.setitem(base.default_callbacks, "on_train_batch_end",
                        [*base.default_callbacks["on_train_batch_end"], record_assigner])
    monkeypatch.setitem(base.default_callbacks, "on_val_batch_end",
                        [*base.default_callbacks["on_val_batch_end"], record_val_threads])
    run = tmp_path / "run"
    req = TrainRequest(data=labelled_tiny_dataset, out=run, epochs=2, imgsz=96, batch=2, workers=0,
                       command="asap train A", assign="smallest")
    with monkeypatch.context() as m:
        m.setitem(base.default_callbacks, "on_fit_epoch_end", [stop_after_first_epoch])
        with pytest.raises(_Interrupted):
            train_detector(req)
    first, batches = len(contests), len(trained_with)
    assert first > 0 and batches > 0 and set(trained_with) == {Counted}    # every training batch's was ours
    assert (run / "weights" / "last.pt").is_file() and not (run / "train.json").exists()
    with pytest.raises(ValueError, match=r"imgsz 96 \(asked 128\)"):
        train_detector(dataclasses.replace(req, imgsz=128, resume=True))
    with pytest.raises(ValueError, match=r"assign 'smallest' \(asked 'tal'\)"):
        train_detector(dataclasses.replace(req, assign="tal", resume=True))
    with pytest.raises(ValueError, match="holds an interrupted run .* --resume, or replace it with --overwrite"):
        train_detector(req)                                   # --resume forgotten: the epoch is kept
    # the run and its dataset moved (another machine, another path): the resume goes on there
    moved, data = tmp_path / "elsewhere" / "run", tmp_path / "elsewhere" / "data"
    shutil.move(run, moved)
    shutil.copytree(labelled_tiny_dataset, data)
    rec = train_detector(dataclasses.replace(req, data=data, out=moved, resume=True, command="asap train A --resume"))
    assert not run.exists()                                   # nothing written where it was
    assert len(contests) > first and len(trained_with) > batches and set(trained_with) == {Counted}  # resumed too
    assert set(threads) == {os.cpu_count()} and rec["threads"] == os.cpu_count()   # not ultralytics' cores - 1
    assert val_threads and set(val_threads) == {os.cpu_count()}     # best.pt's final validation included
    assert rec["resumed_threads"] == [os.cpu_count()]                # each resume's own, apart from the first run's
    epochs = [line.split(",")[0].strip() for line in (moved / "results.csv").read_text().splitlines()[1:]]
    assert epochs == ["1", "2"]
    assert json.loads((moved / "train.json").read_text()) == json.loads(json.dumps(rec))
    assert rec["command"] == "asap train A" and rec["resumed_by"] == ["asap train A --resume"]
    assert rec["assign"] == "smallest" and rec["best_metrics"]["fitness"] is not None
    with pytest.raises(ValueError, match="complete"):
        train_detector(dataclasses.replace(req, data=data, out=moved, resume=True))
    # stopped in its wrap-up (every epoch trained, train.json not yet written): the resume writes it
    (moved / "train.json").unlink()
    again = train_detector(dataclasses.replace(req, data=data, out=moved, resume=True, command="asap train A --resume"))
    assert again["final_metrics"] == rec["final_metrics"] and len(again["resumed_by"]) == 2


def test_a_run_stopped_in_its_wrap_up_or_torn_while_saving_is_still_an_interrupted_run(labelled_tiny_dataset,
                                                                                        tmp_path):
    """ultralytics strips last.pt before it validates best.pt, and saves it in place: a kill then
    leaves a last.pt without its optimizer, or a torn one, and no train.json. A fresh run must not
    silently replace either (only --overwrite does); a resume of a torn one says what it is."""
    import torch

    from vision.training.detector import TrainRequest, train_detector

    run = tmp_path / "run"
    (run / "weights").mkdir(parents=True)
    req = TrainRequest(data=labelled_tiny_dataset, out=run, epochs=1, imgsz=96, batch=2, workers=0, command="asap train")
    torch.save({"epoch": -1, "optimizer": None, "train_args": {}}, run / "weights" / "last.pt")   # stripped
    with pytest.raises(ValueError, match=r"interrupted run \(every epoch trained, stopped in its wrap-up"):
        train_detector(req)
    (run / "weights" / "last.pt").write_bytes(b"PK\x03\x04 torn")
    with pytest.raises(ValueError, match=r"interrupted run \(its last.pt does not load: torn"):
        train_detector(req)
    with pytest.raises(ValueError, match=r"--resume: .*last.pt does not load .* with --overwrite"):
        train_detector(dataclasses.replace(req, resume=True))
    assert (run / "weights" / "last.pt").read_bytes() == b"PK\x03\x04 torn"     # refused: nothing touched


def test_smallest_box_assigner_gives_a_point_two_boxes_claim_to_the_smaller():
    """A tool-tip-like box inside a peg-like box, and every predicted box the big one: ultralytics'
    task-aligned assigner gives the points both claim to the big box (it overlaps the prediction
    most), so the small box keeps none; FCOS's rule gives them to the small box, and the big one
    keeps its other points."""
    import torch
    from ultralytics.utils.tal import TaskAlignedAssigner

    from vision.training.assignment import smallest_box_assigner

    c = torch.arange(4.0, 64.0, 8.0)                                 # stride-8 anchor points of a 64x64 image
    anchors = torch.stack(torch.meshgrid(c, c, indexing="xy"), -1).reshape(-1, 2)
    big, small = [0.0, 0.0, 64.0, 64.0], [16.0, 16.0, 32.0, 32.0]
    inside_small = ((anchors > 16) & (anchors < 32)).all(1)         # the 4 points both boxes contain
    # the prediction is the big box itself at the shared points, a little off elsewhere: the big
    # box's top 10 include the shared points
    pred = torch.tensor([big]).repeat(len(anchors), 1)
    pred[~inside_small] += torch.tensor([2.0, 2.0, 2.0, 2.0])
    args = (torch.full((1, len(anchors), 2), 0.5), pred[None], anchors, torch.tensor([[[0.0], [1.0]]]),
            torch.tensor([[big, small]]), torch.ones(1, 2, 1))
    kwargs = dict(topk=10, num_classes=2, alpha=0.5, beta=6.0)
    _, _, _, fg, gt_idx = TaskAlignedAssigner(**kwargs)(*args)
    assert fg[0, inside_small].all() and (gt_idx[0, inside_small] == 0).all()      # all to the big box
    _, _, _, fg, gt_idx = smallest_box_assigner()(**kwargs)(*args)
    assert fg[0, inside_small].all() and (gt_idx[0, inside_small] == 1).all()      # all to the small one
    assert int((fg[0] & (gt_idx[0] == 0)).sum()) == 10 - 4                          # the big box's others


def test_predict_contract(tiny_detector, tiny_dataset):
    det = Detector(tiny_detector / "weights" / "best.pt", imgsz=96, conf=0.0)
    rgb = _first_image(tiny_dataset)
    out = det.predict(rgb)
    assert out.boxes.dtype == np.float32 and out.scores.dtype == np.float32 and out.classes.dtype == np.int64
    assert out.masks is None and out.rows().shape == (len(out), 6) and out.rows().dtype == np.float32
    assert len(out) > 0          # at conf 0 even a barely trained detector returns boxes: the checks below must run
    assert set(np.unique(out.classes)) <= {0, 1, 2}
    b = out.boxes
    assert np.all(b[:, 2] >= b[:, 0]) and np.all(b[:, 3] >= b[:, 1])
    assert np.all((out.scores >= 0) & (out.scores <= 1))
    batch = det.predict_batch([rgb, rgb])
    assert len(batch) == 2 and np.array_equal(batch[0].rows(), out.rows())


def test_installed_weights_predict_at_their_recorded_size(tiny_detector, tmp_path):
    from vision.training.detector import install_weights

    target = tmp_path / "weights" / "detector.pt"
    install_weights(tiny_detector, target)
    assert Detector(target).imgsz == 96                        # the training size
    install_weights(tiny_detector, target, inference_imgsz=64)
    rec = json.loads(target.with_suffix(".json").read_text())
    assert rec["inference_imgsz"] == 64 and rec["seed"] == 0     # the run's provenance is kept
    assert Detector(target).imgsz == 64 and Detector(target, imgsz=128).imgsz == 128
    with pytest.raises(ValueError, match="multiple of 32"):
        install_weights(tiny_detector, target, inference_imgsz=100)


def test_prediction_leaves_torch_threads_as_they_were(tiny_detector, tiny_dataset):
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)       # ultralytics would set cpu_count - 1 (at most 8): never 2 on 2 cores
    try:
        Detector(tiny_detector / "weights" / "best.pt", imgsz=96).predict(_first_image(tiny_dataset))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("bad, match", [
    (np.zeros((10, 10, 3), np.float32), "uint8"),
    (np.zeros((10, 10), np.uint8), r"\(H, W, 3\)"),
    (np.zeros((10, 10, 4), np.uint8), r"\(H, W, 3\)"),
    (np.zeros((0, 10, 3), np.uint8), "empty"),
    ([[1, 2, 3]], "numpy array"),
])
def test_bad_images_are_rejected(tiny_detector, bad, match):
    det = Detector(tiny_detector / "weights" / "best.pt", imgsz=96)
    with pytest.raises(ImageError, match=match):
        det.predict(bad)


def test_missing_and_mismatched_weights_name_the_training_command(tmp_path, tiny_detector):
    import torch

    with pytest.raises(WeightsError, match="asap train detector"):
        Detector(tmp_path / "nope.pt")
    ckpt = torch.load(tiny_detector / "weights" / "best.pt", weights_only=False)
    ckpt["model"].names = {0: "cat", 1: "dog", 2: "bird"}
    torch.save(ckpt, tmp_path / "other.pt")
    with pytest.raises(WeightsError, match="predict classes"):
        Detector(tmp_path / "other.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(WeightsError, match="not a PyTorch checkpoint") as err:
        Detector(tmp_path / "junk.pt")
    assert "download" not in str(err.value)          # ultralytics' advice; we never download


def test_corrupt_file_is_reported(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(ImageError, match="cannot decode"):
        read_rgb(tmp_path / "bad.png")
    with pytest.raises(ImageError, match="no image file"):
        read_rgb(tmp_path / "missing.png")


def test_detect_writes_coco_results_with_dataset_ids(tiny_detector, tiny_dataset, tmp_path):
    from vision.detect_run import detect_source

    summary = detect_source(tiny_dataset, out=tmp_path / "det", weights=tiny_detector / "weights" / "best.pt",
                            split="train", conf=0.0, imgsz=96, progress=False)
    coco = json.loads((tiny_dataset / "annotations" / "train.json").read_text())
    ids = {im["id"] for im in coco["images"]}
    results = json.loads((tmp_path / "det" / "detections.json").read_text())
    assert summary["images"] == len(ids) and summary["skipped"] == []
    assert all(r["image_id"] in ids and r["category_id"] in (1, 2, 3) and len(r["bbox"]) == 4 for r in results)
    assert len(list((tmp_path / "det" / "overlays").glob("*.png"))) == len(ids)


def test_detect_on_a_folder_skips_a_corrupt_image(tiny_detector, tiny_dataset, tmp_path):
    from vision.detect_run import detect_source

    src = tmp_path / "imgs"
    src.mkdir()
    cv2.imwrite(str(src / "a.png"), _first_image(tiny_dataset)[..., ::-1])
    (src / "b.png").write_bytes(b"broken")
    summary = detect_source(src, out=tmp_path / "out", weights=tiny_detector / "weights" / "best.pt",
                            imgsz=96, progress=False)
    assert summary["images"] == 1 and len(summary["skipped"]) == 1 and "b.png" in summary["skipped"][0]["file"]


@pytest.mark.parametrize("backbone", ["detector", "mobilenet_v3"])
def test_segmenter_trains_and_predicts_masks(tiny_dataset, tiny_detector, tmp_path, backbone):
    import shutil

    from vision.segmenter import Segmenter
    from vision.training.segmenter import SegmenterTrainRequest, train_segmenter

    det_weights = None
    if backbone == "detector":     # a copy, removed before loading: the checkpoint must hold its layers
        det_weights = tmp_path / "det.pt"
        shutil.copy(tiny_detector / "weights" / "best.pt", det_weights)
    meta = train_segmenter(SegmenterTrainRequest(data=tiny_dataset, out=tmp_path / "seg", epochs=1, backbone=backbone,
                                                 detector_weights=det_weights, max_images=2, progress=False))
    assert meta["train_images"] == 2 and meta["classes"] == ["peg", "pole", "tool"] and meta["backbone"] == backbone
    assert meta["complete"] and meta["epochs_done"] == 1 and meta["steps"] == 1
    if det_weights is not None:
        assert meta["detector"]["weights"] == str(det_weights) and meta["detector_config"]["nc"] == 3
        det_weights.unlink()
    seg = Segmenter(tmp_path / "seg" / "segmenter.pt", score_threshold=0.0)
    rgb = _first_image(tiny_dataset)
    r = seg.predict(rgb)
    assert r.masks.dtype == bool and r.masks.shape[1:] == rgb.shape[:2]
    assert r.boxes.shape == (len(r), 4) and r.classes.dtype == np.int64
    dets = Detections.from_rows([[10, 10, 30, 30, 0.9, 0]])
    for source in ("boxes", "instances"):
        rles = seg.masks_for_boxes(rgb, dets, source=source)
        assert len(rles) == 1 and set(rles[0]) == {"size", "counts"} and rles[0]["size"] == list(rgb.shape[:2])
    with pytest.raises(ValueError, match="mask source"):
        seg.masks_for_boxes(rgb, dets, source="box")


@pytest.fixture(scope="module")
def tiny_segmenter(tiny_dataset, tiny_detector, tmp_path_factory) -> Path:
    """A detector-backbone segmenter, 2 steps at a high rate (a backbone that were not frozen would move)."""
    from vision.training.segmenter import SegmenterTrainRequest, train_segmenter

    run = tmp_path_factory.mktemp("seg") / "run"
    train_segmenter(SegmenterTrainRequest(data=tiny_dataset, out=run, epochs=1, max_images=4, lr=0.05,
                                          detector_weights=tiny_detector / "weights" / "best.pt", progress=False))
    return run / "segmenter.pt"


def test_detector_backbone_stays_frozen_and_matches_the_detector(tiny_detector, tiny_segmenter):
    import torch

    from vision.detector_backbone import detector_layers
    from vision.segmenter import Segmenter

    seg = Segmenter(tiny_segmenter)
    layers, taps, _ = detector_layers(tiny_detector / "weights" / "best.pt")
    trained = seg.model.backbone.layers.state_dict()
    assert trained.keys() == layers.state_dict().keys()
    for k, v in layers.state_dict().items():   # fp16 in the checkpoint: equal to fp16 precision
        assert torch.allclose(trained[k], v, rtol=1e-3, atol=1e-3), k
    # the detector's own neck outputs, and the FPN's maps at strides 8..64
    x = torch.rand(1, 3, 96, 128)
    maps = seg.model.backbone(x)
    assert list(maps) == ["0", "1", "2", "pool"]
    assert [tuple(m.shape[-2:]) for m in maps.values()] == [(12, 16), (6, 8), (3, 4), (2, 2)]
    assert all(m.shape[1] == seg.model.backbone.out_channels for m in maps.values())
    assert not any(p.requires_grad for p in seg.model.backbone.layers.parameters())


def test_detect_with_masks_writes_rle_segmentations(tiny_dataset, tiny_detector, tiny_segmenter, tmp_path):
    from vision.detect_run import detect_source

    detect_source(tiny_dataset, out=tmp_path / "det", weights=tiny_detector / "weights" / "best.pt", split="train",
                  masks=True, segmenter_weights=tiny_segmenter, conf=0.0, imgsz=96,
                  max_overlays=0, progress=False)
    results = json.loads((tmp_path / "det" / "detections.json").read_text())
    assert results and all(r["segmentation"]["size"] == [72, 96] for r in results)
    from vision.detect_run import DetectError

    with pytest.raises(DetectError, match="--masks needs the segmenter"):
        detect_source(tiny_dataset, out=tmp_path / "det2", weights=tiny_detector / "weights" / "best.pt",
                      masks=True, segmenter_weights=tmp_path / "none.pt", imgsz=96, progress=False)


def test_segmenter_rejects_detector_weights_for_other_backbones(tiny_dataset, tiny_detector, tmp_path):
    from vision.training.segmenter import SegmenterTrainRequest, train_segmenter

    with pytest.raises(ValueError, match="only used with the 'detector' backbone"):
        train_segmenter(SegmenterTrainRequest(data=tiny_dataset, out=tmp_path / "seg", backbone="mobilenet_v3",
                                              detector_weights=tiny_detector / "weights" / "best.pt"))
    with pytest.raises(WeightsError, match="asap train detector"):
        train_segmenter(SegmenterTrainRequest(data=tiny_dataset, out=tmp_path / "seg",
                                              detector_weights=tmp_path / "missing.pt"))


@pytest.fixture(scope="module")
def calm_frame(tmp_path_factory) -> Path:
    """One 640x480 test frame at turbulence 0, seed 424242 (never used in training)."""
    from synthetic.generate import GenerateRequest, generate

    out = tmp_path_factory.mktemp("calm") / "ds"
    generate(GenerateRequest(out=out, frames=1, seed=424242, turbulence=(0.0, 0.0), split="test", progress=False))
    return out


def _visible_pegs(ds: Path) -> list[dict]:
    coco = json.loads((ds / "annotations" / "test.json").read_text())
    return [a for a in coco["annotations"] if a["category_id"] == 1 and a["visible_fraction"] > 0.5]


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no default detector weights shipped yet")
def test_default_weights_find_the_pegs_on_a_calm_frame(calm_frame):
    pegs = _visible_pegs(calm_frame)
    dets = Detector().predict(_first_image(calm_frame))
    found = 0
    for a in pegs:
        x, y, w, h = a["bbox"]
        for d in dets.select(dets.classes == 0).rows():
            ix = max(0, min(x + w, d[2]) - max(x, d[0]))
            iy = max(0, min(y + h, d[3]) - max(y, d[1]))
            inter = ix * iy
            if inter / (w * h + (d[2] - d[0]) * (d[3] - d[1]) - inter) >= 0.5:
                found += 1
                break
    assert len(pegs) >= 3 and found >= 0.8 * len(pegs)


def test_default_segmenter_masks_the_pegs_on_a_calm_frame(calm_frame):
    from pycocotools import mask as mask_utils

    from vision.segmenter import DEFAULT_WEIGHTS as SEG_WEIGHTS, Segmenter

    if not SEG_WEIGHTS.is_file():
        pytest.skip("no default segmenter weights shipped")
    pegs = _visible_pegs(calm_frame)
    pred = Segmenter().predict(_first_image(calm_frame))
    pm = pred.masks[pred.classes == 0]
    assert len(pegs) >= 3 and len(pm)
    rles = mask_utils.encode(np.asfortranarray(pm.transpose(1, 2, 0).astype(np.uint8)))
    iou = mask_utils.iou([a["segmentation"] for a in pegs], rles, [0] * len(rles))
    assert np.mean(np.max(iou, axis=1) >= 0.5) >= 0.8


def test_default_segmenter_masks_from_the_detectors_features(calm_frame):
    # the shipped segmenter's backbone is the shipped detector's layers: the detector's feature
    # maps stand in for its pass (the robot's vision, one pass per frame). Fed the very maps its
    # own backbone makes (no letterbox), the masks are those of its own path, pixel for pixel;
    # fed the detector's letterboxed 608 maps, they mask the same pegs
    import torch

    from vision import onnx_backend
    from vision.segmenter import DEFAULT_WEIGHTS as SEG_WEIGHTS, Segmenter

    if not SEG_WEIGHTS.is_file() or not onnx_backend.available():
        pytest.skip("no default segmenter weights shipped, or no ONNX Runtime")
    seg, det = Segmenter(), Detector()
    assert seg.shares_layers_with(det.weights)
    rgb = _first_image(calm_frame)
    dets = det.predict(rgb)
    x = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)[None]
    with torch.inference_mode():
        own_maps = [m.numpy() for m in seg.model.backbone._detector_features(x)]
    same = onnx_backend.Features(maps=tuple(own_maps), input_hw=rgb.shape[:2], ratio=1.0, pad=(0, 0))
    for a, b in zip(seg.masks_in_boxes(rgb, dets), seg.masks_in_boxes(rgb, dets, features=same)):
        assert np.array_equal(a, b)
    shared_dets, feats = det.predict_with_features(rgb)
    np.testing.assert_array_equal(shared_dets.rows(), dets.rows())
    assert feats.input_hw == (480, 608) and feats.ratio == 0.95 and feats.pad == (0, 12)
    own, shared = seg.masks_in_boxes(rgb, dets), seg.masks_in_boxes(rgb, dets, features=feats)
    pegs = [k for k in range(len(dets)) if dets.classes[k] == 0 and own[k].sum() > 50]
    assert len(pegs) >= 3
    ious = [(own[k] & shared[k]).sum() / (own[k] | shared[k]).sum() for k in pegs]
    assert np.median(ious) > 0.8, ious


def test_an_fpn_level_convolved_around_the_boxes_equals_the_whole_maps_there():
    # the mask head reads the FPN only inside its boxes: the 3x3 output convolution run on crops
    # around them (one cell further, or the map's edge) gives the same cells, and zero elsewhere
    import torch

    from vision.segmenter import _REGION_MARGIN_CELLS, _conv_in_regions, _merged

    torch.manual_seed(0)
    block = torch.nn.Sequential(torch.nn.Conv2d(8, 6, 3, padding=1))
    inner = torch.randn(1, 8, 60, 76)
    boxes = np.array([[0, 0, 30, 20], [300, 200, 340, 236], [590, 440, 608, 480], [310, 210, 330, 230]], float)
    with torch.inference_mode():
        whole = block(inner)
        part = _conv_in_regions(block, inner, boxes, (480, 608))
    s, m = 60 / 480, _REGION_MARGIN_CELLS
    inside = np.zeros((60, 76), bool)
    for x1, y1, x2, y2 in boxes:
        inside[max(int(np.floor(y1 * s)) - m, 0):int(np.ceil(y2 * s)) + m, max(int(np.floor(x1 * s)) - m, 0):int(np.ceil(x2 * s)) + m] = True
    np.testing.assert_allclose(part[0][:, inside].numpy(), whole[0][:, inside].numpy(), atol=1e-5)
    assert not part[0][:, ~inside].any()
    # many boxes, a small level, or a box list that covers most of the map: the whole map
    with torch.inference_mode():
        many = np.array([[150 * (k % 4), 150 * (k // 4), 150 * (k % 4) + 8, 150 * (k // 4) + 8] for k in range(12)], float)
        assert torch.equal(_conv_in_regions(block, inner, many, (480, 608)), whole)
        assert torch.equal(_conv_in_regions(block, inner, np.array([[0, 0, 600, 470]], float), (480, 608)), whole)
        small = inner[:, :, :30, :38]
        assert torch.equal(_conv_in_regions(block, small, boxes, (240, 304)), block(small))
    # overlapping rectangles merge; apart ones stay apart
    np.testing.assert_array_equal(_merged(np.array([[0, 10, 0, 10], [2, 9, 2, 9], [20, 30, 20, 30]])),
                                  [[0, 10, 0, 10], [20, 30, 20, 30]])


def test_the_shipped_segmenters_masks_on_the_cropped_fpn_are_the_whole_fpns(calm_frame):
    from vision import onnx_backend
    from vision.segmenter import DEFAULT_WEIGHTS as SEG_WEIGHTS, Segmenter

    if not SEG_WEIGHTS.is_file() or not onnx_backend.available():
        pytest.skip("no default segmenter weights shipped, or no ONNX Runtime")
    seg, det = Segmenter(precision="float32"), Detector()
    rgb = _first_image(calm_frame)
    dets, feats = det.predict_with_features(rgb)
    assert feats is not None and len(dets.boxes) >= 6
    cropped = seg._pyramid
    for n in (1, 3, len(dets.boxes)):
        some = dets.select(np.arange(n))
        a = seg.masks_in_boxes(rgb, some, features=feats)
        seg._pyramid = lambda maps, dtype, **_: cropped(maps, dtype)      # the whole FPN
        try:
            b = seg.masks_in_boxes(rgb, some, features=feats)
        finally:
            seg._pyramid = cropped
        # the same cells, summed in other tiles: equal to float rounding (a pixel at the threshold may flip)
        assert all((x & y).sum() >= 0.999 * (x | y).sum() for x, y in zip(a, b))


def test_eval_detection_command_scores_per_class_at_the_given_size(tiny_detector, tiny_dataset, tmp_path):
    from pipeline.cli.main import main

    out = tmp_path / "eval"
    rc = main(["eval", "detection", "--data", str(tiny_dataset), "--split", "train", "--weights",
               str(tiny_detector / "weights" / "best.pt"), "--imgsz", "64", "--out", str(out), "--quiet"])
    assert rc == 0
    result = json.loads((out / "detection.json").read_text())
    assert result["imgsz"] == 64 and result["split"] == "train"
    assert (out / "tiny" / "detections.json").is_file()
    assert main(["eval", "detection", "--data", str(tmp_path / "missing"), "--out", str(out), "--quiet"]) == 2


def test_default_segmenter_masks_the_ground_truth_boxes_of_the_pegs(calm_frame):
    """The mask head run on given boxes (the robot's path): each peg's true box gets a mask that
    lies inside it and matches the true mask."""
    from pycocotools import mask as mask_utils

    from vision.segmenter import DEFAULT_WEIGHTS as SEG_WEIGHTS, Segmenter

    if not SEG_WEIGHTS.is_file():
        pytest.skip("no default segmenter weights shipped")
    pegs = _visible_pegs(calm_frame)
    boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in (a["bbox"] for a in pegs)], np.float32)
    dets = Detections(boxes=boxes, scores=np.ones(len(pegs), np.float32), classes=np.zeros(len(pegs), np.int64))
    masks = Segmenter().masks_in_boxes(_first_image(calm_frame), dets)
    assert len(masks) == len(pegs) >= 3
    ious = []
    for a, m, (x1, y1, x2, y2) in zip(pegs, masks, boxes):
        ys, xs = np.nonzero(m)
        assert len(xs) and xs.min() >= x1 - 1 and xs.max() <= x2 + 1 and ys.min() >= y1 - 1 and ys.max() <= y2 + 1
        ious.append(mask_utils.iou([a["segmentation"]], [mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))], [0])[0, 0])
    assert np.mean(np.array(ious) >= 0.5) >= 0.8, ious
    assert Segmenter().masks_in_boxes(_first_image(calm_frame), dets.select([])) == []


def test_segmenter_masks_in_bfloat16_agree_with_float32_on_both_feature_paths(calm_frame, monkeypatch):
    """``precision="bfloat16"`` runs the FPN and mask head in bfloat16 (the default where the CPU
    has it natively): on the detector's own boxes its masks are float32's to within a few edge
    pixels, on the detector's feature maps and on the segmenter's own pass alike; "auto" falls
    back to float32 without native bfloat16, and an unknown precision is refused."""
    import torch

    from vision import segmenter as seg_mod
    from vision.detector import Detector
    from vision.segmenter import DEFAULT_WEIGHTS as SEG_WEIGHTS, Segmenter

    if not SEG_WEIGHTS.is_file():
        pytest.skip("no default segmenter weights shipped")
    rgb = _first_image(calm_frame)
    detector = Detector()
    dets, features = detector.predict_with_features(rgb)
    full, half = Segmenter(precision="float32"), Segmenter(precision="bfloat16")
    assert len(dets.boxes) >= 5 and (full.precision, half.precision) == ("float32", "bfloat16")
    shared = features is not None and half.shares_layers_with(detector.weights)
    ious = []
    for extra in ({"features": features} if shared else {}, {}):
        for a, b in zip(full.masks_in_boxes(rgb, dets, **extra), half.masks_in_boxes(rgb, dets, **extra)):
            union = (a | b).sum()
            ious.append((a & b).sum() / union if union else 1.0)
    if features is not None:      # the shipped pair: both paths ran, the detector's maps and the segmenter's own
        assert shared and len(ious) == 2 * len(dets.boxes)
    assert next(half._mask_layers["head"].parameters()).dtype == torch.bfloat16
    assert next(full._mask_layers["head"].parameters()).dtype == torch.float32
    assert np.median(ious) >= 0.98 and np.min(ious) >= 0.85, sorted(ious)[:5]
    assert full.model.roi_heads.mask_head[0][0].weight.dtype == half.model.roi_heads.mask_head[0][0].weight.dtype
    monkeypatch.setattr(seg_mod, "native_bfloat16", lambda: False)
    assert Segmenter().precision == "float32"
    with pytest.raises(ValueError, match="precision"):
        Segmenter(precision="float16")
