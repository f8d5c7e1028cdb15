"""The RealSense-like depth model on planes with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from synthetic.config import SensorConfig
from synthetic.depth_sensor import depth_edges, simulate_depth, stereo_shadow

H, W = 120, 160


def _run(depth, rgb=None, liquid=None, turbulence=0.0, seed=0, **cfg):
    rgb = np.full((H, W, 3), 100, np.uint8) if rgb is None else rgb
    liquid = np.zeros((H, W), bool) if liquid is None else liquid
    config = SensorConfig(**{"edge_dropout": 0.0, "random_dropout": 0.0, **cfg})
    return simulate_depth(depth.astype(np.float32), rgb, liquid, turbulence, config,
                          np.random.default_rng(seed), image_width=640)


def test_noise_grows_with_z_squared_and_matches_the_stereo_formula():
    cfg = SensorConfig()
    stds = []
    for z in (0.4, 0.8):
        out = _run(np.full((H, W), z), quantization=1e-6)
        stds.append(out.std())
        expected = z * z * cfg.subpixel / (cfg.focal_px * cfg.baseline)
        assert out.std() == pytest.approx(expected, rel=0.05)
    assert stds[1] / stds[0] == pytest.approx(4.0, rel=0.1)


def test_output_is_quantised_to_a_millimetre_and_float32():
    out = _run(np.full((H, W), 0.45))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out * 1000, np.round(out * 1000), atol=1e-3)


def test_glints_and_out_of_range_give_no_reading():
    depth = np.full((H, W), 0.45)
    depth[:, :10] = 0.05      # closer than the minimum range
    depth[:, 10:20] = 0.0     # nothing hit
    rgb = np.full((H, W, 3), 100, np.uint8)
    rgb[50:60, 50:60] = 255   # specular glint saturates the IR imager
    out = _run(depth, rgb=rgb)
    assert np.all(out[:, :20] == 0)
    assert np.all(out[50:60, 50:60] == 0)
    assert np.all(out[:, 30:40] > 0)


def test_liquid_loses_more_pixels_when_turbulent():
    depth = np.full((H, W), 0.45)
    liquid = np.zeros((H, W), bool)
    liquid[:, W // 2:] = True
    calm = _run(depth, liquid=liquid, turbulence=0.0)
    rough = _run(depth, liquid=liquid, turbulence=1.0)
    assert (calm == 0).sum() == 0
    lost = (rough[:, W // 2:] == 0).mean()
    assert lost == pytest.approx(SensorConfig().liquid_dropout, abs=0.03)
    assert (rough[:, : W // 2] == 0).sum() == 0


def test_stereo_shadow_lies_left_of_a_near_object():
    depth = np.full((H, W), 0.50, np.float32)
    depth[40:80, 80:100] = 0.30                     # a near box
    shadow = stereo_shadow(depth, 385.0, 0.05)
    # width = f b (1/z_near - 1/z_far) = 385 * 0.05 * (1/0.3 - 1/0.5) = 25.7 px, left of the box
    cols = np.flatnonzero(shadow[60])
    assert cols.min() >= 80 - 27 and cols.max() < 80
    assert len(cols) == pytest.approx(25, abs=2)
    assert not shadow[:40].any()


def test_edges_mark_both_sides_of_a_step():
    depth = np.full((10, 10), 0.5, np.float32)
    depth[:, 5:] = 0.4
    e = depth_edges(depth, 0.004)
    assert e[:, 4].all() and e[:, 5].all() and not e[:, :4].any() and not e[:, 6:].any()


def test_liquid_loss_matches_the_config_with_default_edge_dropout():
    depth = np.full((H, W), 0.45)
    liquid = np.ones((H, W), bool)
    out = simulate_depth(depth.astype(np.float32), np.full((H, W, 3), 100, np.uint8), liquid, 1.0,
                         SensorConfig(random_dropout=0.0), np.random.default_rng(3), image_width=640)
    assert (out == 0).mean() == pytest.approx(SensorConfig().liquid_dropout, abs=0.02)
