"""vision/quantize: the detector's int8 twin finds what its float32 twin finds, and is never run stale."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vision import onnx_backend
from vision.detector import DEFAULT_WEIGHTS, Detector, WeightsError
from vision.quantize import find_twin, int8_is_exact, twin_paths

pytestmark = pytest.mark.skipif(not onnx_backend.available(), reason="onnx / onnxruntime not installed")


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU (N, M) of xyxy boxes."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(x[:, 2:] - x[:, :2], axis=1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


@pytest.fixture(scope="module")
def fresh_frame(tmp_path_factory) -> np.ndarray:
    from common.images import read_rgb
    from synthetic.generate import GenerateRequest, generate

    out = tmp_path_factory.mktemp("q") / "ds"
    generate(GenerateRequest(out=out, frames=1, seed=424247, turbulence=(1.0, 1.0), split="test", progress=False))
    return read_rgb(sorted((out / "images").rglob("*.png"))[0])


def test_the_shipped_int8_twin_finds_what_the_float32_twin_finds(fresh_frame):
    if find_twin(DEFAULT_WEIGHTS, (480, 608))[0] is None:
        pytest.skip("no int8 twin shipped beside the default detector")
    f32, auto = Detector(backend="onnxruntime"), Detector()
    a, b = f32.predict(fresh_frame), auto.predict(fresh_frame)
    exact, why = int8_is_exact()
    if not exact:           # auto keeps float32's detections; the twin's are not comparable here
        assert auto.backend_in_use == "onnxruntime (float32)"
        np.testing.assert_array_equal(a.rows(), b.rows())
        with pytest.warns(RuntimeWarning, match="saturate"):
            Detector(backend="int8").predict(fresh_frame)
        pytest.skip(f"int8 accuracy not checked: {why}")
    assert f32.backend_in_use == "onnxruntime (float32)" and auto.backend_in_use == "onnxruntime (int8)"
    confident = a.scores >= 0.5
    assert confident.sum() >= 8
    # every confident float32 detection is found by the int8 twin: same class, the same box
    # to a pixel or so, the score within 0.1; and nothing confident that float32 has not
    iou = _iou(a.boxes[confident], b.boxes)
    same_class = a.classes[confident][:, None] == b.classes[None, :]
    close = (iou >= 0.85) & same_class & (np.abs(a.scores[confident][:, None] - b.scores[None, :]) <= 0.1)
    assert close.any(axis=1).all(), a.rows()[confident][~close.any(axis=1)]
    assert abs(int((b.scores >= 0.5).sum()) - int(confident.sum())) <= max(1, confident.sum() // 10)
    # the feature maps the robot's segmenter reads come from the int8 graph too, close to float32's
    _, ft32 = f32.predict_with_features(fresh_frame)
    _, ft8 = auto.predict_with_features(fresh_frame)
    for m32, m8 in zip(ft32.maps, ft8.maps):
        assert m32.shape == m8.shape
        assert np.corrcoef(m32.ravel(), m8.ravel())[0, 1] > 0.98


def test_the_cpu_check_reads_the_int8_dot_product_flags(monkeypatch):
    import platform

    monkeypatch.setattr(platform, "machine", lambda: "x86_64")
    avx2 = "processor\t: 0\nflags\t\t: fpu sse sse2 avx avx2 fma f16c\n"
    assert int8_is_exact(avx2) == (False, int8_is_exact(avx2)[1]) and "VNNI" in int8_is_exact(avx2)[1]
    assert int8_is_exact(avx2.replace("avx2", "avx2 avx512f avx512_vnni"))[0]
    assert int8_is_exact(avx2.replace("avx2", "avx2 avx_vnni"))[0]
    monkeypatch.setattr(platform, "machine", lambda: "aarch64")
    assert int8_is_exact(avx2)[0]                  # ARM's dot products do not saturate


def test_an_int8_twin_of_other_weights_or_another_shape_is_never_run(fresh_frame, tmp_path):
    twin, meta = twin_paths(DEFAULT_WEIGHTS)
    if not twin.is_file():
        pytest.skip("no int8 twin shipped beside the default detector")
    weights = tmp_path / "det.pt"
    for src, dst in ((DEFAULT_WEIGHTS, weights), (DEFAULT_WEIGHTS.with_suffix(".json"), weights.with_suffix(".json")),
                     (twin, twin_paths(weights)[0]), (meta, twin_paths(weights)[1])):
        shutil.copyfile(src, dst)
    assert find_twin(weights, (480, 608))[0] == twin_paths(weights)[0]
    small = np.ascontiguousarray(fresh_frame[60:420])              # 640x360 -> 352x608: the twin takes 480x608 only
    auto = Detector(weights)
    auto.predict(small)
    assert auto.backend_in_use == "onnxruntime (float32)"
    with pytest.raises(WeightsError, match="takes 480x608 inputs"):
        Detector(weights, backend="int8").predict(small)
    # a twin whose JSON names other weights (the .pt retrained in place) is stale
    record = json.loads(twin_paths(weights)[1].read_text())
    record["source_sha256"] = "0" * 64
    twin_paths(weights)[1].write_text(json.dumps(record))
    assert "made from other weights" in find_twin(weights, (480, 608))[1]
    auto = Detector(weights)
    np.testing.assert_array_equal(auto.predict(fresh_frame).rows(),
                                  Detector(weights, backend="onnxruntime").predict(fresh_frame).rows())
    assert auto.backend_in_use == "onnxruntime (float32)"
    with pytest.raises(WeightsError, match="made from other weights"):
        Detector(weights, backend="int8").predict(fresh_frame)
    twin_paths(weights)[0].unlink()
    with pytest.raises(ValueError, match="asap quantize detector"):
        Detector(weights, backend="int8")


def test_quantize_command_makes_a_twin_beside_the_weights_and_refuses_bad_input(tiny_detector, tiny_dataset,
                                                                                 tmp_path, monkeypatch, capsys):
    from common.images import read_rgb
    from pipeline.cli.main import main

    monkeypatch.setenv("ASAP_CACHE", str(tmp_path / "cache"))
    weights = tmp_path / "tiny.pt"               # a copy: the session's tiny run stays without a twin
    shutil.copyfile(tiny_detector / "weights" / "best.pt", weights)
    assert main(["quantize", "detector", "--data", str(tmp_path / "nothing"), "--weights", str(weights)]) == 2
    assert "nothing" in capsys.readouterr().err and not twin_paths(weights)[0].exists()
    assert main(["quantize", "detector", "--data", str(tiny_dataset), "--weights", str(weights), "--frames", "0"]) == 2
    assert "--frames must be in" in capsys.readouterr().err
    assert main(["quantize", "detector", "--data", str(tiny_dataset), "--weights", str(weights), "--imgsz", "96",
                 "--method", "minmax", "--frames", "3"]) == 0
    model, meta_path = twin_paths(weights)
    meta = json.loads(meta_path.read_text())
    assert model.is_file() and meta["source_sha256"] == onnx_backend.sha256(weights) and meta["method"] == "minmax"
    assert meta["calibration_data"]["frames"] == 3 and meta["calibration_data"]["seed"] == 3
    assert not list(tmp_path.glob(".tiny_int8*"))                  # no temporary folder left behind
    rgb = read_rgb(sorted((Path(tiny_dataset) / "images").rglob("*.png"))[0])
    det = Detector(weights, imgsz=96, conf=0.0, backend="int8")
    got = det.predict(rgb)
    assert det.backend_in_use == "onnxruntime (int8)" and len(got) >= 1 and np.isfinite(got.boxes).all()
