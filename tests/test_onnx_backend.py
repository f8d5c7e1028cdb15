"""vision/onnx_backend: the detector's ONNX Runtime twin sees what torch sees and finds the same objects."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from vision import onnx_backend
from vision.detector import DEFAULT_WEIGHTS, Detector

pytestmark = pytest.mark.skipif(not onnx_backend.available(), reason="onnx / onnxruntime not installed")


@pytest.mark.parametrize("hw", [(480, 640), (720, 1280), (96, 128), (600, 400), (300, 300)])
@pytest.mark.parametrize("imgsz", [96, 608, 640])
def test_letterbox_shape_is_the_torch_paths_rectangular_letterbox(hw, imgsz):
    from vision.ultralytics_env import import_ultralytics

    import_ultralytics()
    from ultralytics.data.augment import LetterBox

    boxed = LetterBox((imgsz, imgsz), auto=True, stride=onnx_backend.STRIDE)(image=np.zeros((*hw, 3), np.uint8))
    assert onnx_backend.letterbox_shape(*hw, imgsz) == boxed.shape[:2]


def test_twin_is_named_by_the_weights_content(tmp_path, monkeypatch):
    monkeypatch.setenv("ASAP_CACHE", str(tmp_path / "cache"))
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    a.write_bytes(b"one")
    b.write_bytes(b"two")
    assert onnx_backend.twin_path(a, (480, 608)) != onnx_backend.twin_path(b, (480, 608))
    assert onnx_backend.twin_path(a, (480, 608)) != onnx_backend.twin_path(a, (352, 608))
    assert onnx_backend.twin_path(a, (480, 608)).parent == tmp_path / "cache" / "onnx"


def test_twin_is_named_by_the_exporting_stack_too(tmp_path, monkeypatch):
    monkeypatch.setenv("ASAP_CACHE", str(tmp_path / "cache"))
    a = tmp_path / "a.pt"
    a.write_bytes(b"one")
    before = onnx_backend.twin_path(a, (480, 608))
    monkeypatch.setattr(onnx_backend, "_exporter_versions", lambda: "ultralytics=9.9,torch=9.9,onnx=9.9")
    assert onnx_backend.twin_path(a, (480, 608)) != before


def test_concurrent_exports_make_one_twin_and_clear_what_a_killed_one_left(tmp_path, monkeypatch):
    import os
    import threading
    import time

    monkeypatch.setenv("ASAP_CACHE", str(tmp_path / "cache"))
    weights = tmp_path / "w.pt"
    weights.write_bytes(b"weights")
    folder = onnx_backend.cache_dir()
    folder.mkdir(parents=True)
    (folder / ".export-killed").mkdir()
    old = time.time() - 2 * onnx_backend.STALE_EXPORT_S
    os.utime(folder / ".export-killed", (old, old))
    (folder / ".export-running").mkdir()             # a live export elsewhere: left alone
    calls = []

    def slow_export(w, shape, target):
        calls.append(shape)
        time.sleep(0.3)
        target.write_bytes(b"onnx")
    monkeypatch.setattr(onnx_backend, "_export", slow_export)
    got = []
    threads = [threading.Thread(target=lambda: got.append(onnx_backend.export_twin(weights, (96, 128)))) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and len(set(got)) == 1 and got[0].read_bytes() == b"onnx"
    assert not (folder / ".export-killed").exists() and (folder / ".export-running").exists()


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no default detector weights shipped")
def test_onnxruntime_finds_what_torch_finds_on_a_real_frame(tmp_path, monkeypatch):
    from synthetic.generate import GenerateRequest, generate
    from common.images import read_rgb

    monkeypatch.setenv("ASAP_CACHE", str(tmp_path / "cache"))
    generate(GenerateRequest(out=tmp_path / "ds", frames=1, seed=424243, turbulence=(1.0, 1.0), split="test",
                             progress=False))
    rgb = read_rgb(sorted((tmp_path / "ds" / "images").rglob("*.png"))[0])
    torch_dets = Detector(conf=0.05, backend="torch").predict(rgb)
    onnx = Detector(conf=0.05, backend="onnxruntime")
    assert onnx.backend == "onnxruntime"
    onnx_dets = onnx.predict(rgb)
    assert len(torch_dets) >= 10 and len(onnx_dets) == len(torch_dets)
    # the same detections, in the same order, to float rounding
    np.testing.assert_allclose(onnx_dets.boxes, torch_dets.boxes, atol=0.05)
    np.testing.assert_allclose(onnx_dets.scores, torch_dets.scores, atol=1e-3)
    np.testing.assert_array_equal(onnx_dets.classes, torch_dets.classes)
    # the twin also returns the maps its Detect head reads: the detector's layers on the
    # letterboxed frame (the segmenter's mask head runs on them), with the letterbox geometry
    import torch
    from ultralytics.utils import ops

    from vision.detector_backbone import DetectorBackbone, detector_layers

    same, feats = onnx.predict_with_features(rgb)
    np.testing.assert_array_equal(same.rows(), onnx_dets.rows())
    body = DetectorBackbone(*detector_layers(DEFAULT_WEIGHTS))
    boxed = onnx_backend.letterbox(rgb, onnx.imgsz)
    with torch.inference_mode():
        want = body._detector_features(torch.from_numpy(np.ascontiguousarray(boxed.transpose(2, 0, 1)))[None].float() / 255)
    assert feats.input_hw == boxed.shape[:2] and len(feats.maps) == len(want) == 3
    for got, ref in zip(feats.maps, want):
        np.testing.assert_allclose(got, ref.numpy(), atol=2e-3)
    back = ops.scale_boxes(feats.input_hw, torch.from_numpy(feats.to_input(onnx_dets.boxes)), rgb.shape).numpy()
    np.testing.assert_allclose(back, onnx_dets.boxes, atol=1e-3)
    # exported once, renamed into place whole: one .onnx (and its lock file), no temporary folder left behind
    cached = sorted(p.name for p in (tmp_path / "cache" / "onnx").iterdir())
    assert len(cached) == 2 and "-480x608-" in cached[1] and cached[1].endswith(".onnx") and cached[0].endswith(".lock")
    # a second detector reuses the twin
    mtime = (tmp_path / "cache" / "onnx" / cached[0]).stat().st_mtime_ns
    Detector(conf=0.05, backend="onnxruntime").predict(rgb)
    assert (tmp_path / "cache" / "onnx" / cached[0]).stat().st_mtime_ns == mtime


def test_bad_backend_and_missing_runtime_are_named(monkeypatch):
    with pytest.raises(ValueError, match="backend must be one of auto, torch, onnxruntime"):
        Detector(backend="tensorrt")
    monkeypatch.setattr(onnx_backend, "available", lambda: False)
    with pytest.raises(ValueError, match="pip install onnx onnxruntime"):
        Detector(backend="onnxruntime")
    assert Detector(backend="auto").backend == "torch"       # the fallback when the runtime is missing


def test_tiny_detector_predicts_on_both_backends(tiny_detector, tiny_dataset, tmp_path, monkeypatch):
    from common.images import read_rgb

    monkeypatch.setenv("ASAP_CACHE", str(tmp_path / "cache"))
    weights = tiny_detector / "weights" / "best.pt"
    rgb = read_rgb(sorted((Path(tiny_dataset) / "images").rglob("*.png"))[0])
    a = Detector(weights, imgsz=96, conf=0.0, backend="torch").predict(rgb)
    b = Detector(weights, imgsz=96, conf=0.0, backend="onnxruntime").predict(rgb)
    # a barely trained model scores everything near 0, where near-ties in NMS make the tail
    # differ (a box kept by one backend, suppressed by the other at 1e-6 of overlap): the head
    # agrees, box for box, both ways
    assert len(a) >= 10 and len(b) >= 10
    assert np.isclose(a.scores[0], b.scores[0], atol=1e-4)

    def twins(x, y):
        head = x.scores >= x.scores[0] / 2
        assert head.sum() >= 1
        for box, score, cls in zip(x.boxes[head], x.scores[head], x.classes[head]):
            same = (y.classes == cls) & (np.abs(y.scores - score) <= 1e-4) & (np.abs(y.boxes - box).max(axis=1) <= 0.05)
            assert same.any(), (box, score, cls)
    twins(a, b)
    twins(b, a)
    # a replaced weights file gets its own twin, never the stale one
    other = tmp_path / "other.pt"
    shutil.copyfile(weights, other)
    with open(other, "ab") as f:
        f.write(b"\0")
    assert onnx_backend.twin_path(other, (96, 128)) != onnx_backend.twin_path(weights, (96, 128))


def test_a_twin_that_cannot_be_made_falls_back_to_torch_under_auto(tiny_detector, tiny_dataset, monkeypatch):
    from common.images import read_rgb
    from vision.detector import WeightsError

    def broken(weights, shape):
        raise WeightsError(f"cannot export {weights} to ONNX: simulated")
    monkeypatch.setattr(onnx_backend, "export_twin", broken)
    weights = tiny_detector / "weights" / "best.pt"
    rgb = read_rgb(sorted((Path(tiny_dataset) / "images").rglob("*.png"))[0])
    auto = Detector(weights, imgsz=96, conf=0.0)
    assert auto.backend == "onnxruntime"
    with pytest.warns(RuntimeWarning, match="falls back to torch"):
        got = auto.predict(rgb)
    assert auto.backend == "torch"
    np.testing.assert_array_equal(got.rows(), Detector(weights, imgsz=96, conf=0.0, backend="torch").predict(rgb).rows())
    with pytest.raises(WeightsError, match="simulated"):
        Detector(weights, imgsz=96, conf=0.0, backend="onnxruntime").predict(rgb)
    with pytest.raises(ValueError, match="multiple of 32"):
        Detector(weights, imgsz=100, backend="onnxruntime")
    assert Detector(weights, imgsz=100).backend == "torch"
