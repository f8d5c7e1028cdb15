"""Procedural textures of the burned-skin scene: the sheet (skin, inflamed rims, eschar, pale
partial-thickness spots, blood smears) and the tissue bed seen through a cut.

The sheet's texture is painted in the sheet's rest (u, v) coordinates, which the skin and every
burn piece share, so a burn's dark eschar stays on its own piece as the sheet deforms. Texture
row ``i`` holds v = (i + 0.5) / n (MuJoCo uploads row 0 first, at v = 0).

Colours follow the clinical picture of a full-thickness burn: leathery eschar from dark brown
to black, a red hyperaemic rim around it, paler (white-yellow to pink) partial-thickness areas.
"""

from __future__ import annotations

import colorsys

import numpy as np

from synthetic.blood import periodic_noise
from synthetic.skin_mesh import SheetMesh


def _rgb(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v), np.float32)


def _texel_xy(n: int, size: tuple[float, float]) -> np.ndarray:
    """(n, n, 2) rest-frame x, y (m) of each texel centre (row = v, column = u)."""
    u = (np.arange(n) + 0.5) / n
    U, V = np.meshgrid(u, u)
    return np.stack([(U - 0.5) * size[0], (V - 0.5) * size[1]], axis=-1)


def _window(n: int, size: tuple[float, float], lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice]:
    """The (rows, columns) texels covering the rest-frame box [lo, hi] (m)."""
    half = np.asarray(size) / 2
    c0, r0 = np.floor((np.asarray(lo) + half) / np.asarray(size) * n).astype(int)
    c1, r1 = np.ceil((np.asarray(hi) + half) / np.asarray(size) * n).astype(int)
    return slice(max(r0, 0), min(r1 + 1, n)), slice(max(c0, 0), min(c1 + 1, n))


def _noise(rng: np.random.Generator, n: int, cycles: float) -> np.ndarray:
    """Smooth noise (n, n) float32, unit std, ``cycles`` per tile, drawn at n/2 and upsampled
    (4x fewer FFT samples; the finest features asked for stay under the half-size Nyquist)."""
    import cv2

    m = max(16, n // 2)
    return cv2.resize(periodic_noise(rng, m, min(cycles, m / 3)), (n, n), interpolation=cv2.INTER_LINEAR)


def signed_distance_to_outline(burn, xy: np.ndarray) -> np.ndarray:
    """(...,) approximate signed distance (m) of points (..., 2) to a burn's outline, negative
    inside (radial: the point's distance from the centre minus the outline's radius there)."""
    d = xy - burn.centre
    return np.hypot(d[..., 0], d[..., 1]) - burn.radius_at(np.arctan2(d[..., 1], d[..., 0]))


def paint_sheet(rng: np.random.Generator, mesh: SheetMesh, n: int, rim_width: tuple[float, float],
                blood: float, max_smears: int) -> np.ndarray:
    """The sheet texture, uint8 (n, n, 3) RGB."""
    xy = _texel_xy(n, mesh.size)
    # skin tone: light pink to tan to brown, mottled at two scales
    tone = _rgb(rng.uniform(0.02, 0.08), rng.uniform(0.25, 0.55), rng.uniform(0.5, 0.85))
    mottle = _noise(rng, n, rng.uniform(4.0, 10.0))
    pores = _noise(rng, n, n / 6)
    img = tone[None, None] * (1.0 + 0.07 * mottle[..., None] + 0.04 * pores[..., None])
    leather = _noise(rng, n, n / 10)
    cracks = np.abs(_noise(rng, n, n / 14))
    for burn in mesh.burns:
        width = rng.uniform(*rim_width)
        win = _window(n, mesh.size, burn.outline.min(axis=0) - width, burn.outline.max(axis=0) + width)
        sd = signed_distance_to_outline(burn, xy[win])
        patch = img[win]
        # red inflamed rim outside the outline, fading out over its width
        rim = (np.clip(1.0 - sd / width, 0.0, 1.0) * (sd > 0))[..., None]
        rim_colour = _rgb(rng.uniform(-0.02, 0.02), rng.uniform(0.6, 0.85), rng.uniform(0.55, 0.8))
        patch = patch * (1 - 0.85 * rim) + rim_colour * 0.85 * rim
        # eschar inside: dark brown to black, leathery, with darker cracks
        inside = sd <= 0
        eschar = _rgb(rng.uniform(0.02, 0.09), rng.uniform(0.45, 0.8), rng.uniform(0.08, 0.3))
        shade = 1.0 + 0.25 * leather[win] - 0.35 * (cracks[win] < 0.12)
        patch[inside] = eschar * shade[inside][:, None]
        # paler partial-thickness areas (pink to yellow-white), blended in softly
        for x, y, r in burn.partial:
            dd = np.hypot(xy[win][..., 0] - x, xy[win][..., 1] - y)
            w = (np.clip(1.0 - dd / r, 0.0, 1.0) ** 0.7 * inside * rng.uniform(0.5, 0.85))[..., None]
            pale = _rgb(rng.uniform(0.0, 0.12), rng.uniform(0.2, 0.45), rng.uniform(0.55, 0.8))
            patch = patch * (1 - w) + pale * w
        img[win] = patch
    img = _smears(rng, img, xy, mesh.size, blood, max_smears)
    return (np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)


def _smears(rng: np.random.Generator, img: np.ndarray, xy: np.ndarray, size: tuple[float, float],
            blood: float, max_smears: int) -> np.ndarray:
    """Blood smears: stretched, noisy blotches of fresh (bright) to drying (dark) blood."""
    count = int(rng.binomial(max_smears, blood)) if max_smears else 0
    half = np.asarray(size) / 2
    n = img.shape[0]
    for _ in range(count):
        c = rng.uniform(-half, half)
        length, width = rng.uniform(0.006, 0.03), rng.uniform(0.002, 0.008)
        a = rng.uniform(0, np.pi)
        strength = rng.uniform(0.5, 0.9)
        colour = _rgb(0.0, rng.uniform(0.85, 1.0), rng.uniform(0.25, 0.6))
        reach = 1.1 * max(length, width)
        win = _window(n, size, c - reach, c + reach)
        d = xy[win] - c
        along = d @ np.array([np.cos(a), np.sin(a)])
        across = d @ np.array([-np.sin(a), np.cos(a)])
        w = (np.clip(1.2 - (along / length) ** 2 - (across / width) ** 2, 0.0, 1.0) * strength)[..., None]
        img[win] = img[win] * (1 - w) + colour * w
    return img


def paint_bed(rng: np.random.Generator, n: int, pool: bool) -> np.ndarray:
    """The tissue bed, uint8 (n, n, 3): red-brown muscle with fibres; ``pool`` adds pooled blood."""
    base = _rgb(rng.uniform(-0.02, 0.03), rng.uniform(0.55, 0.8), rng.uniform(0.45, 0.7))
    fibres = _noise(rng, n, n / 5)
    fibres = np.repeat(fibres[:, :1], n, axis=1) * 0.5 + fibres * 0.5   # streaks along x
    img = base[None, None] * (1.0 + 0.12 * fibres[..., None])
    if pool:
        blob = _noise(rng, n, 3.0)
        wet = np.clip((blob - 0.2) * 2.0, 0.0, 1.0)[..., None]
        img = img * (1 - 0.8 * wet) + _rgb(0.0, 0.95, 0.3)[None, None] * 0.8 * wet
    return (np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)
