"""Depth-hole filling inside an object mask (the paper's "dilate the mask, fill the holes" step).

The liquid surface, glints on bright plastic and depth edges leave holes in an active-stereo
depth image exactly where the objects are. The object mask is dilated (so valid readings just
outside a too-tight mask can serve as sources), and every invalid pixel inside the dilated mask
is filled from the valid pixels inside it: nearest valid neighbour, OpenCV's Telea inpainting,
or normalised convolution. Pixels outside the dilated mask are never changed.

Everything works on the mask's bounding box (plus the kernel), so the cost scales with the
object, not with the image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Fill methods accepted by :func:`fill_depth_holes`.
FILL_METHODS = ("nearest", "inpaint", "normalized")


class DepthFillError(ValueError):
    """Bad input to the depth filler (shapes, dtypes, kernel)."""


@dataclass(frozen=True)
class FillResult:
    """What :func:`fill_depth_holes` did.

    Attributes:
        depth: float32 (H, W) metres; a copy of the input with holes inside ``region`` filled.
        region: bool (H, W), the dilated mask the filling was confined to.
        filled: bool (H, W), pixels that were invalid and now hold a value.
        valid_before: fraction of ``region`` pixels with a depth reading before (0 if empty).
        valid_after: the same fraction after filling.
        valid_before_mask, valid_after_mask: the same two fractions over the undilated mask.
    """

    depth: np.ndarray
    region: np.ndarray
    filled: np.ndarray
    valid_before: float
    valid_after: float
    valid_before_mask: float
    valid_after_mask: float

    @property
    def filled_pixels(self) -> int:
        return int(np.count_nonzero(self.filled))


def _check(depth: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    depth = np.asarray(depth)
    mask = np.asarray(mask)
    if depth.ndim != 2:
        raise DepthFillError(f"depth must be (H, W), got shape {depth.shape}")
    if mask.shape != depth.shape:
        raise DepthFillError(f"mask shape {mask.shape} does not match depth shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise DepthFillError(f"depth must be float metres, got {depth.dtype} (convert uint16 mm first)")
    return depth.astype(np.float32, copy=False), mask.astype(bool, copy=False)


def dilate_mask(mask: np.ndarray, kernel: int, *, shape: str = "ellipse") -> np.ndarray:
    """Morphological dilation of a bool (H, W) mask with a ``kernel`` x ``kernel`` element.

    Args:
        mask: bool (H, W).
        kernel: structuring element size in pixels; 0 or 1 returns a copy of the mask.
        shape: "ellipse", "rect" or "cross" (OpenCV structuring element shapes).
    Returns:
        bool (H, W).
    """
    if not isinstance(kernel, (int, np.integer)) or isinstance(kernel, bool) or kernel < 0:
        raise DepthFillError(f"kernel must be an integer >= 0, got {kernel!r}")
    shapes = {"ellipse": cv2.MORPH_ELLIPSE, "rect": cv2.MORPH_RECT, "cross": cv2.MORPH_CROSS}
    if shape not in shapes:
        raise DepthFillError(f"kernel shape must be one of {sorted(shapes)}, got {shape!r}")
    mask = np.asarray(mask, dtype=bool)
    if kernel <= 1:
        return mask.copy()
    element = cv2.getStructuringElement(shapes[shape], (int(kernel), int(kernel)))
    return cv2.dilate(mask.view(np.uint8), element).astype(bool)


def crop_around(mask: np.ndarray, pad: int) -> tuple[slice, slice] | None:
    """(rows, cols) slices of the bool (H, W) ``mask``'s bounding box grown by ``pad`` pixels
    (clipped to the image), or None for an empty mask."""
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    H, W = mask.shape
    return (slice(max(0, rows[0] - pad), min(H, rows[-1] + pad + 1)),
            slice(max(0, cols[0] - pad), min(W, cols[-1] + pad + 1)))


def _fill_nearest(d: np.ndarray, source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # distanceTransformWithLabels labels every pixel with the nearest zero pixel; zeros = sources
    dist, labels = cv2.distanceTransformWithLabels((~source).view(np.uint8), cv2.DIST_L2, 5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    src_vals = np.zeros(int(labels.max()) + 1, dtype=np.float32)
    src_vals[labels[source]] = d[source]
    return src_vals[labels[target]], dist[target]


def _fill_inpaint(d: np.ndarray, source: np.ndarray, target: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    # Telea inpainting reads every pixel outside its mask as known, so everything that is not
    # a source is handed to it as unknown; only the target pixels are kept afterwards.
    # cv2.inpaint returns garbage for float32 input here (OpenCV 5.1), so it runs on uint16 in
    # units of 0.1 mm (6.5 m range), far finer than any depth sensor's quantisation.
    unknown = (~source).view(np.uint8)
    scaled = np.clip(np.round(np.where(source, d, 0) * 1e4), 0, 65535).astype(np.uint16)
    out = cv2.inpaint(scaled, unknown, float(radius), cv2.INPAINT_TELEA).astype(np.float32) * np.float32(1e-4)
    dist = cv2.distanceTransform(unknown, cv2.DIST_L2, 5)
    return out[target], dist[target]


def _fill_normalized(d: np.ndarray, source: np.ndarray, target: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    # Normalised convolution, widened until every target pixel has support (at most 6 rounds).
    values = np.zeros(int(np.count_nonzero(target)), dtype=np.float32)
    done = np.zeros_like(values, dtype=bool)
    w0 = source.astype(np.float32)
    dw = np.where(source, d, 0).astype(np.float32)
    s = float(sigma)
    for _ in range(6):
        num = cv2.GaussianBlur(dw, (0, 0), s)[target]
        den = cv2.GaussianBlur(w0, (0, 0), s)[target]
        ok = (den > 1e-4) & ~done
        values[ok] = num[ok] / den[ok]
        done |= ok
        if done.all():
            break
        s *= 2.0
    dist = cv2.distanceTransform((~source).view(np.uint8), cv2.DIST_L2, 5)[target]
    return np.where(done, values, 0.0), np.where(done, dist, np.inf)


def fill_depth_holes(depth: np.ndarray, mask: np.ndarray, *, kernel: int = 5, kernel_shape: str = "ellipse",
                     method: str = "nearest", max_distance_px: float = 0.0, inpaint_radius: float = 3.0,
                     sigma_px: float = 1.5, exclude: np.ndarray | None = None) -> FillResult:
    """Dilate ``mask`` and fill the invalid depth pixels inside it from valid ones inside it.

    Args:
        depth: float (H, W) metres, 0 (or non-finite) = no reading.
        mask: bool (H, W) object mask.
        kernel: dilation kernel size in pixels (0 = no dilation: fill inside the mask only).
        kernel_shape: "ellipse", "rect" or "cross".
        method: "nearest" (value of the nearest valid pixel), "inpaint" (cv2.inpaint, Telea) or
            "normalized" (Gaussian normalised convolution).
        max_distance_px: leave holes farther than this from any valid source pixel unfilled;
            0 = no limit.
        inpaint_radius: neighbourhood radius of the Telea method (pixels).
        sigma_px: Gaussian sigma of the normalised convolution (pixels).
        exclude: optional bool (H, W) pixels that must not serve as sources even inside the
            dilated mask (other objects: a pole through a ring would otherwise lend its depth).
    Returns:
        :class:`FillResult`; ``depth`` is a new float32 array.
    Raises:
        DepthFillError: mismatched shapes, non-float depth, bad kernel or method.
    """
    if method not in FILL_METHODS:
        raise DepthFillError(f"method must be one of {FILL_METHODS}, got {method!r}")
    depth, mask = _check(depth, mask)
    if exclude is not None and np.shape(exclude) != mask.shape:
        raise DepthFillError(f"exclude shape {np.shape(exclude)} does not match depth shape {depth.shape}")
    out = np.array(depth, dtype=np.float32, copy=True)
    bad = ~np.isfinite(out)
    out[bad] = 0.0
    valid = out > 0
    region = dilate_mask(mask, kernel, shape=kernel_shape)
    filled = np.zeros_like(mask)
    n_region, n_mask = int(np.count_nonzero(region)), int(np.count_nonzero(mask))

    def fraction(v: np.ndarray, where: np.ndarray, n: int) -> float:
        return float(np.count_nonzero(v & where)) / n if n else 0.0

    before, before_mask = fraction(valid, region, n_region), fraction(valid, mask, n_mask)
    box = crop_around(region, 1)
    if box is not None:
        r, v = region[box], valid[box]
        source, target = r & v, r & ~v
        if exclude is not None:
            source &= ~np.asarray(exclude, dtype=bool)[box]
        if source.any() and target.any():
            d = out[box]
            if method == "nearest":
                vals, dist = _fill_nearest(d, source, target)
            elif method == "inpaint":
                vals, dist = _fill_inpaint(d, source, target, inpaint_radius)
            else:
                vals, dist = _fill_normalized(d, source, target, sigma_px)
            keep = (vals > 0) & np.isfinite(vals)
            if max_distance_px > 0:
                keep &= dist <= max_distance_px
            ys, xs = np.nonzero(target)
            d[ys[keep], xs[keep]] = vals[keep]
            f = np.zeros_like(target)
            f[ys[keep], xs[keep]] = True
            filled[box] = f
    valid_after = valid | filled
    return FillResult(depth=out, region=region, filled=filled, valid_before=before,
                      valid_after=fraction(valid_after, region, n_region),
                      valid_before_mask=before_mask, valid_after_mask=fraction(valid_after, mask, n_mask))
