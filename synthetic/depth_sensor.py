"""A RealSense-like active-stereo depth model applied to clean rendered depth.

What a D4xx camera gives over a liquid: the surface, never the submerged object (the clean depth
already sees the surface, because the liquid is drawn opaque in that pass); noise whose sigma
grows with z^2 (disparity noise); holes at specular glints (saturated IR), along depth edges,
in the stereo shadow beside near objects, and sparse drop-outs that grow over churning liquid;
1 mm quantisation; 0 = no reading, as the real driver reports it.
"""

from __future__ import annotations

import cv2
import numpy as np

from synthetic.config import SensorConfig


def stereo_shadow(depth: np.ndarray, focal_px: float, baseline: float, max_shift: int = 32) -> np.ndarray:
    """bool (H, W): background pixels the second imager cannot see (left of near objects).

    With the projector/second imager to the right, a pixel at column x is occluded if some pixel
    to its right, at x + s, is nearer by more than s pixels of disparity.
    """
    disp = np.zeros(depth.shape, np.float32)
    np.divide(np.float32(focal_px * baseline), depth, out=disp, where=depth > 0)
    shadow = np.zeros(depth.shape, dtype=bool)
    w = depth.shape[1]
    valid = disp > 0
    if not valid.any():
        return shadow
    # no shift can occlude beyond the disparity range of the image
    span = int(np.ceil(disp.max() - disp[valid].min()))
    for s in range(1, min(max_shift, span, w - 1) + 1):
        # OpenCV's SIMD kernels on strided views: ~4x faster than the numpy expression
        diff = cv2.subtract(disp[:, s:], disp[:, :-s])
        shadow[:, :-s] |= diff > s
    return shadow & (depth > 0)


def depth_edges(depth: np.ndarray, threshold: float) -> np.ndarray:
    """bool (H, W): pixels with a neighbour (4-connected) farther or nearer by > threshold (m)."""
    edge = np.zeros(depth.shape, dtype=bool)
    dy = np.abs(np.diff(depth, axis=0)) > threshold
    dx = np.abs(np.diff(depth, axis=1)) > threshold
    edge[1:] |= dy
    edge[:-1] |= dy
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    return edge


def simulate_depth(depth: np.ndarray, rgb: np.ndarray, liquid: np.ndarray, turbulence: float,
                   cfg: SensorConfig, rng: np.random.Generator, *, image_width: int) -> np.ndarray:
    """Sensor depth from clean depth.

    Args:
        depth: float32 (H, W) noise-free z-depth (m), 0 where nothing was hit.
        rgb: uint8 (H, W, 3) the colour image (glints saturate the IR imager too).
        liquid: bool (H, W) pixels whose first surface is the liquid (or a clot on it).
        turbulence: in [0, 1]; scales the extra loss over liquid.
        cfg: sensor parameters; ``focal_px`` is for a 640-pixel-wide image and is scaled.
        rng: the frame's generator (draws are made in a fixed order).
        image_width: width in pixels, to scale the focal length.
    Returns:
        float32 (H, W) metres, quantised to ``cfg.quantization``; 0 = invalid.
    """
    f = cfg.focal_px * image_width / 640.0
    z = depth.astype(np.float32)
    valid = (z >= cfg.min_range) & (z <= cfg.max_range)
    # disparity noise: sigma_z = z^2 * sigma_d / (f * b)
    noisy = rng.standard_normal(z.shape, dtype=np.float32)
    noisy *= z * z * np.float32(cfg.subpixel / (f * cfg.baseline))
    noisy += z
    drop = rng.random(z.shape, dtype=np.float32)
    edges = depth_edges(depth, cfg.edge_threshold)
    r, g, b = cv2.split(rgb)
    # saturated white (all channels high) or any clipped channel blinds the IR imager
    glint = (cv2.min(cv2.min(r, g), b) >= cfg.glint_threshold) | (cv2.max(cv2.max(r, g), b) >= 254)
    invalid = ~valid | glint
    invalid |= edges & (drop < cfg.edge_dropout)
    invalid |= drop > 1.0 - cfg.random_dropout
    # a second draw for the liquid, independent of the edge/random losses above
    invalid |= liquid & (rng.random(z.shape, dtype=np.float32) < np.float32(cfg.liquid_dropout * turbulence))
    if cfg.stereo_shadow:
        invalid |= stereo_shadow(depth, f, cfg.baseline)
    q = np.float32(cfg.quantization)
    out = np.round(noisy / q) * q
    out[invalid] = 0.0
    return out
