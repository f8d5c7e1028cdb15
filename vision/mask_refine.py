"""Sharpen a predicted instance mask's edge along the colour edge it approximates.

Two refiners: :func:`refine_edge_by_colour` (a burn's outline: a band around the edge
reassigned by a two-class colour model) and :func:`refine_by_grabcut` (a ring on the board:
OpenCV's GrabCut, which may move a whole side of the mask; below).

Mask R-CNN's mask head predicts 28 x 28 cells per box and pastes them bilinearly: a burn 100 px
across gets its edge to about a cell (3-4 px, 1-2 mm at the skin scene's 0.2-0.3 m), which is
most of the boundary error of the burns' outlines with the segmenter's masks. A burn's edge is a
colour edge (dark eschar against the red inflamed rim and the skin), so the pixels of a band
around the predicted edge are reassigned by colour: a two-class Gaussian model (scikit-learn's
:class:`~sklearn.discriminant_analysis.QuadraticDiscriminantAnalysis`, equal priors) in CIELAB,
fitted to the ring just inside the band (the patch) and the ring just outside it (its
surroundings) of this mask in this image. The pixels deeper inside stay in, those farther out
stay out, so the edge moves by at most the band's width.

Where the two rings do not tell the patch from its surroundings (a tool fills the outer ring, the
patch is too small for an inner ring), the reassignment goes astray: a result whose IoU with the
input mask is below ``min_iou`` is not trusted, and the input is returned; so it is when a ring
is too small or of one colour exactly (no model of it).
"""

from __future__ import annotations

import warnings

import cv2
import numpy as np

from vision.depth_fill import crop_around


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def refine_edge_by_colour(rgb: np.ndarray, mask: np.ndarray, *, band_px: int = 4, min_iou: float = 0.7,
                          min_ring_px: int = 10) -> np.ndarray:
    """``mask`` (bool (H, W)) with the pixels within ``band_px`` of its edge reassigned by
    colour in ``rgb`` (uint8 (H, W, 3)); the largest connected part is kept.

    The colour models come from the rings ``band_px``-``2 band_px`` inside and outside the edge;
    with fewer than ``min_ring_px`` pixels in either ring, or a result of IoU < ``min_iou`` with
    ``mask``, ``mask`` is returned unchanged (a copy)."""
    from sklearn.discriminant_analysis import QuadraticDiscriminantAnalysis

    mask = np.asarray(mask, bool)
    if rgb.shape[:2] != mask.shape:
        raise ValueError(f"mask shape {mask.shape} does not match image shape {rgb.shape[:2]}")
    box = crop_around(mask, 3 * band_px)
    if box is None:
        return mask.copy()
    crop = mask[box].astype(np.uint8)
    inner = cv2.erode(crop, _disk(band_px)) > 0
    outer = cv2.dilate(crop, _disk(band_px)) > 0
    ring_in = inner & ~(cv2.erode(crop, _disk(2 * band_px)) > 0)
    ring_out = (cv2.dilate(crop, _disk(2 * band_px)) > 0) & ~outer
    if ring_in.sum() < min_ring_px or ring_out.sum() < min_ring_px:
        return mask.copy()
    lab = cv2.cvtColor(np.ascontiguousarray(rgb[box]), cv2.COLOR_RGB2LAB).astype(np.float64)
    band = outer & ~inner
    refined = inner.copy()
    with warnings.catch_warnings():      # near-constant rings (saturated black) warn of collinearity
        warnings.simplefilter("ignore")
        model = QuadraticDiscriminantAnalysis(priors=[0.5, 0.5])
        try:
            model.fit(np.r_[lab[ring_out], lab[ring_in]], np.r_[np.zeros(ring_out.sum()), np.ones(ring_in.sum())])
        except np.linalg.LinAlgError:    # a ring of one colour exactly: no model of it, keep the mask
            return mask.copy()
        refined[band] = model.predict(lab[band]) > 0.5
    refined = cv2.morphologyEx(refined.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(refined, connectivity=8)
    if n < 2:
        return mask.copy()
    out = np.zeros_like(mask)
    out[box] = labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    iou = np.count_nonzero(out & mask) / np.count_nonzero(out | mask)
    return out if iou >= min_iou else mask.copy()


def refine_by_grabcut(rgb: np.ndarray, mask: np.ndarray, *, exclude: np.ndarray | None = None, margin_px: int = 6,
                      iterations: int = 1, area_ratio: tuple[float, float] = (0.5, 2.0)) -> np.ndarray:
    """``mask`` (bool (H, W)) redrawn by GrabCut (``cv2.grabCut``, colour GMMs and a graph cut)
    in its bounding box grown by ``margin_px``, on ``rgb`` (uint8 (H, W, 3)).

    Why: the segmenter's mask head gives a ring on the board ~28 x 28 cells over its ~25 px
    box, and in some worlds' light it leaves out a band of the ring's top face along one side
    (world 40086: every ring's mask 25 % short on the same side, IoU 0.64 with the truth; the
    prism fit then put every ring 2 mm off one way, the operator's replica with it). The ring's
    pink against the blood, the board and the dark poles and tools is a colour edge, which a
    graph cut finds where the mask head did not.

    Seeds: the mask eroded by one pixel is certain object, the rest of the mask probable
    object, the rest of the crop probable background; the crop's 2-pixel rim and ``exclude``
    (bool (H, W): other objects' masks, e.g. the pole through the ring and the tools over it)
    outside the eroded mask are certain background, so that the cut cannot take a pole's top
    whose depth would lift the ring's height. The OpenCV generator is seeded before the cut
    (its GMMs start from k-means): the same inputs give the same mask whatever ran before.
    A result whose area is outside ``area_ratio`` times the input's, or a mask too thin to
    erode, returns the input unchanged (a copy)."""
    mask = np.asarray(mask, bool)
    if rgb.shape[:2] != mask.shape:
        raise ValueError(f"mask shape {mask.shape} does not match image shape {rgb.shape[:2]}")
    box = crop_around(mask, margin_px)
    if box is None:
        return mask.copy()
    m = mask[box]
    inner = cv2.erode(m.view(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    if not inner.any() or min(m.shape) <= 4:
        return mask.copy()
    seeds = np.full(m.shape, cv2.GC_PR_BGD, np.uint8)
    seeds[m] = cv2.GC_PR_FGD
    seeds[inner] = cv2.GC_FGD
    if exclude is not None:
        seeds[np.asarray(exclude, bool)[box] & ~inner] = cv2.GC_BGD
    seeds[:2], seeds[-2:], seeds[:, :2], seeds[:, -2:] = cv2.GC_BGD, cv2.GC_BGD, cv2.GC_BGD, cv2.GC_BGD
    cv2.setRNGSeed(0)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    crop = np.ascontiguousarray(rgb[box])       # the colour models do not care whether it is RGB or BGR
    cv2.grabCut(crop, seeds, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    cut = (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)
    ratio = np.count_nonzero(cut) / np.count_nonzero(m)
    if not area_ratio[0] <= ratio <= area_ratio[1]:
        return mask.copy()
    out = np.zeros_like(mask)
    out[box] = cut
    return out
