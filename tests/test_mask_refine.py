"""Sharpening a coarse mask's edge along the colour edge, and redrawing a ring's mask by GrabCut
(vision.mask_refine)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vision.mask_refine import refine_by_grabcut, refine_edge_by_colour


def _burn_image(rng: np.random.Generator, h: int = 200, w: int = 240):
    """A lobed dark eschar (the truth) with a red rim on noisy skin: (rgb uint8, truth bool)."""
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    cy, cx = h / 2, w / 2
    ang = np.arctan2(yy - cy, xx - cx)
    r = np.hypot(yy - cy, xx - cx)
    radius = 45 * (1 + 0.15 * np.cos(3 * ang + 0.4) + 0.08 * np.sin(2 * ang))
    truth = r <= radius
    rim = (r <= radius + 8) & ~truth
    rgb = np.empty((h, w, 3), np.float64)
    rgb[:] = (214, 160, 140)                       # skin
    rgb[rim] = (170, 50, 45)                       # inflamed rim
    rgb[truth] = (60, 35, 25)                      # eschar
    rgb += rng.normal(0, 10, rgb.shape)
    return np.clip(rgb, 0, 255).astype(np.uint8), truth


def _coarse(truth: np.ndarray, cells: int = 28, shift: int = 2) -> np.ndarray:
    """The mask as a 28 x 28 mask head would give it: the box resampled to cells and back, shifted."""
    ys, xs = np.nonzero(truth)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    box = truth[y0:y1, x0:x1].astype(np.float32)
    small = cv2.resize(box, (cells, cells), interpolation=cv2.INTER_AREA)
    back = cv2.resize(small, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR) >= 0.5
    out = np.zeros_like(truth)
    out[y0 + shift:y1 + shift, x0 - shift:x1 - shift] = back
    return out


def _iou(a, b):
    return np.count_nonzero(a & b) / np.count_nonzero(a | b)


def _edge_error_px(mask, truth):
    """Mean distance (px) from the mask's edge pixels to the truth's edge."""
    edge = lambda m: m & ~(cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)  # noqa: E731
    dist = cv2.distanceTransform((~edge(truth)).astype(np.uint8), cv2.DIST_L2, 5)
    return float(dist[edge(mask)].mean())


def test_a_coarse_shifted_mask_moves_onto_the_colour_edge():
    rgb, truth = _burn_image(np.random.default_rng(5))
    coarse = _coarse(truth)
    refined = refine_edge_by_colour(rgb, coarse)
    assert _edge_error_px(coarse, truth) > 1.5
    assert _edge_error_px(refined, truth) < 0.6 * _edge_error_px(coarse, truth)
    assert _iou(refined, truth) > max(0.97, _iou(coarse, truth))


def test_a_result_far_from_the_input_is_not_trusted():
    # a small mask inside a larger dark region: the colour edge lies a band's width away, and
    # moving there would change the mask too much (IoU < min_iou): the input comes back
    rng = np.random.default_rng(6)
    yy, xx = np.mgrid[:120, :120]
    rgb = np.where((np.hypot(yy - 60, xx - 60) <= 20)[..., None], 40.0, 200.0) + rng.normal(0, 8, (120, 120, 3))
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    mask = np.hypot(yy - 60, xx - 60) <= 12
    out = refine_edge_by_colour(rgb, mask, band_px=6)
    assert np.array_equal(out, mask) and out is not mask
    # with the guard off the same call does move the edge outwards
    grown = refine_edge_by_colour(rgb, mask, band_px=6, min_iou=0.0)
    assert grown.sum() > 1.5 * mask.sum()


def test_empty_mismatched_and_flat_coloured_masks():
    rgb = np.zeros((40, 50, 3), np.uint8)
    empty = np.zeros((40, 50), bool)
    assert not refine_edge_by_colour(rgb, empty).any()
    square = np.zeros((40, 50), bool)
    square[10:30, 15:35] = True
    assert np.array_equal(refine_edge_by_colour(rgb, square), square)     # one colour: no model, kept
    with pytest.raises(ValueError, match="does not match image shape"):
        refine_edge_by_colour(rgb, np.zeros((40, 49), bool))


def _ring_on_blood(rng: np.random.Generator, h: int = 80, w: int = 80):
    """A pink hexagonal ring (~30 px across) on mottled blood, a grey pole with a pale cap through
    its hole: (rgb uint8, the ring's visible truth, the pole's mask), all (H, W)."""
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    cy, cx = h / 2, w / 2
    ang, r = np.arctan2(yy - cy, xx - cx), np.hypot(yy - cy, xx - cx)
    hexagon = r * np.cos((ang % (np.pi / 3)) - np.pi / 6) <= 15
    pole = r <= 5
    ring = hexagon & ~(r <= 7)
    rgb = np.empty((h, w, 3), np.float64)
    rgb[:] = (150, 15, 20)
    rgb += 25 * np.sin(xx / 5.0)[..., None] * np.cos(yy / 7.0)[..., None]       # the blood's mottling
    rgb[hexagon] = (125, 20, 25)                                               # the hole's blood
    rgb[ring] = (215, 120, 170)
    rgb[pole] = (70, 70, 70)
    rgb[r <= 3.5] = (215, 125, 170)                                            # the pole's cap, the ring's pink in this light
    rgb += rng.normal(0, 6, rgb.shape)
    return np.clip(rgb, 0, 255).astype(np.uint8), ring, pole


def test_grabcut_gives_a_ring_back_the_band_the_mask_head_left_out():
    rgb, truth, pole = _ring_on_blood(np.random.default_rng(7))
    short = truth.copy()
    short[:, 49:] = False                   # one side's band left out (world 40086: 25 % short)
    short[52:, :] = False
    refined = refine_by_grabcut(rgb, short, exclude=pole)
    assert _iou(short, truth) < 0.75
    assert _iou(refined, truth) > 0.93
    centroid = lambda m: np.argwhere(m).mean(axis=0)  # noqa: E731 (a one-line helper)
    assert np.linalg.norm(centroid(refined) - centroid(truth)) < 0.3 * np.linalg.norm(centroid(short) - centroid(truth))
    assert not (refined & pole).any()       # the excluded pole, its pale cap too, stays out
    assert np.array_equal(refine_by_grabcut(rgb, short, exclude=pole), refined)    # seeded: the same again


def test_grabcut_keeps_the_input_where_it_cannot_help():
    rgb, truth, pole = _ring_on_blood(np.random.default_rng(8))
    assert not refine_by_grabcut(rgb, np.zeros_like(truth)).any()
    speck = np.zeros_like(truth)
    speck[40, 40:43] = True                 # too thin to erode: no certain object to start from
    assert np.array_equal(refine_by_grabcut(rgb, speck), speck)
    # a cut that would change the area past area_ratio is not trusted
    short = truth.copy()
    short[:, 49:] = False
    assert refine_by_grabcut(rgb, short, exclude=pole).sum() > 1.1 * short.sum()
    out = refine_by_grabcut(rgb, short, exclude=pole, area_ratio=(0.5, 1.02))
    assert np.array_equal(out, short) and out is not short
    with pytest.raises(ValueError, match="does not match image shape"):
        refine_by_grabcut(rgb, truth[:, :-1])
