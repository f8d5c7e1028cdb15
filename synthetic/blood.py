"""Artificial blood: a semi-transparent liquid whose surface churns with ``turbulence``.

:func:`sample_blood` draws the liquid's parameters once (per frame or per sequence) from the
RNG; :func:`blood_at` evaluates them at time ``t`` without further randomness, so a sequence
is a smooth function of time and any frame can be recomputed alone. At turbulence 0 the surface
is flat, the texture faint and there are no clots; at 1 waves of a few millimetres, drifting
dark streaks, moving specular glints and floating clots make the hard case of the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from synthetic.config import BloodConfig, BoardConfig
from synthetic.state import BloodState

N_WAVES = 6


@dataclass(frozen=True)
class BloodParams:
    level: float                # mean surface height (m)
    rgba: np.ndarray            # (4,)
    specular: float
    turbulence: float
    half_size: np.ndarray       # (2,) half extent of the surface (m)
    wave_amp: np.ndarray        # (K,) m
    wave_vec: np.ndarray        # (K, 2) rad/m
    wave_omega: np.ndarray      # (K,) rad/s
    wave_phase: np.ndarray      # (K,)
    noise: np.ndarray           # (n, n) float32 periodic noise, zero mean, unit std
    streaks: np.ndarray         # (n, n) float32 periodic noise of a finer scale
    contrast: float
    drift: np.ndarray           # (2,) texture drift (m/s)
    clot_xy: np.ndarray         # (C, 2) positions at t = 0
    clot_vel: np.ndarray        # (C, 2) m/s
    clot_radius: np.ndarray     # (C,)
    clot_yaw: np.ndarray        # (C,)
    clot_spin: np.ndarray       # (C,) rad/s


def periodic_noise(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    """Tileable smooth noise (n, n) float32 with zero mean and unit std.

    Built in the Fourier domain with a Gaussian low-pass of ``scale`` cycles per tile, so it
    wraps seamlessly when the texture drifts.
    """
    spec = rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))
    f = np.fft.fftfreq(n) * n
    radius = np.hypot(f[:, None], f[None, :])
    field = np.real(np.fft.ifft2(spec * np.exp(-(radius / scale) ** 2)))
    field -= field.mean()
    return (field / (field.std() + 1e-12)).astype(np.float32)


def sample_blood(rng: np.random.Generator, cfg: BloodConfig, board: BoardConfig,
                 turbulence: float) -> BloodParams:
    """Draw the liquid's parameters for one frame or one sequence."""
    T = float(turbulence)
    level = rng.uniform(*cfg.level) * board.peg_height
    red = rng.uniform(0.32, 0.62)
    rgba = np.array([red, rng.uniform(0.0, 0.05) * red, rng.uniform(0.0, 0.06) * red,
                     rng.uniform(*cfg.opacity)])
    # Waves: a few travelling sinusoids whose amplitudes sum to the turbulence's crest height.
    amp = rng.uniform(0.4, 1.0, N_WAVES)
    amp *= cfg.max_wave_amplitude * T / amp.sum()
    wavelength = rng.uniform(*cfg.wavelength, N_WAVES)
    heading = rng.uniform(0, 2 * np.pi, N_WAVES)
    k = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    omega = (2 * np.pi / wavelength) * rng.uniform(*cfg.wave_speed, N_WAVES) * max(T, 0.05)
    n_clots = int(round(cfg.max_clots * T * rng.uniform(0.6, 1.0)))
    half = np.array(board.size) / 2
    drift_dir = rng.uniform(0, 2 * np.pi)
    drift = cfg.drift_speed * T * np.array([np.cos(drift_dir), np.sin(drift_dir)])
    # Clot arrays are always drawn at full size and cut to n_clots afterwards, so the number of
    # draws (and everything drawn after the blood) does not depend on the turbulence: the same
    # seed gives the same scene at every level.
    K = cfg.max_clots
    clot_xy = rng.uniform(-0.9, 0.9, (K, 2))[:n_clots] * half
    clot_vel = drift + rng.normal(0, 0.004, (K, 2))[:n_clots] * T
    clot_radius = rng.uniform(*cfg.clot_radius, K)[:n_clots]
    clot_yaw = rng.uniform(0, 2 * np.pi, K)[:n_clots]
    clot_spin = rng.normal(0, 0.5, K)[:n_clots]
    return BloodParams(
        level=level, rgba=rgba, specular=float(rng.uniform(*cfg.specular)), turbulence=T,
        half_size=half, wave_amp=amp, wave_vec=k, wave_omega=omega,
        wave_phase=rng.uniform(0, 2 * np.pi, N_WAVES),
        noise=periodic_noise(rng, cfg.texture_size, 4.0),
        streaks=periodic_noise(rng, cfg.texture_size, 12.0),
        contrast=0.08 + 0.35 * T,
        drift=drift,
        clot_xy=clot_xy, clot_vel=clot_vel, clot_radius=clot_radius, clot_yaw=clot_yaw,
        clot_spin=clot_spin,
    )


def wave_heights(p: BloodParams, xy: np.ndarray, t: float) -> np.ndarray:
    """Surface height above the mean level (m) at world points ``xy`` (..., 2) and time t (s)."""
    phase = xy @ p.wave_vec.T - p.wave_omega * t + p.wave_phase
    return np.sin(phase) @ p.wave_amp


def surface_grid(p: BloodParams, resolution: int) -> np.ndarray:
    """(R, R, 2) world xy of the height-field samples; row index runs along +y."""
    xs = np.linspace(-p.half_size[0], p.half_size[0], resolution)
    ys = np.linspace(-p.half_size[1], p.half_size[1], resolution)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy], axis=-1)


def surface_normals(heights: np.ndarray, half_size: np.ndarray) -> np.ndarray:
    """(R, R, 3) float64 unit normals of the surface ``heights`` (R, R) m, sampled on
    :func:`surface_grid` over +-``half_size`` (m): central differences inside, one-sided at the
    edges. These are the per-vertex normals the renderer shades with (smooth, not per facet)."""
    r = heights.shape[0]
    step = 2 * np.asarray(half_size, dtype=np.float64) / (r - 1)
    dh_dy, dh_dx = np.gradient(heights, step[1], step[0])
    n = np.stack([-dh_dx, -dh_dy, np.ones_like(heights)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def blood_at(p: BloodParams, t: float, resolution: int) -> BloodState:
    """The liquid at time ``t`` (s): surface heights, drifted texture, clot poses."""
    heights = wave_heights(p, surface_grid(p, resolution), t)
    n = p.noise.shape[0]
    # drift the texture with sub-pixel shifts; BORDER_WRAP keeps the periodic noise seamless
    shift = p.drift * t / (2 * p.half_size) * n
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    noise = cv2.warpAffine(p.noise, M, (n, n), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    M2 = np.float32([[1, 0, 1.7 * shift[0]], [0, 1, 1.7 * shift[1]]])
    streaks = cv2.warpAffine(p.streaks, M2, (n, n), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    # The material colour is the blood's; the texture modulates it: dark clotted patches and
    # lighter streaks. A mean below 1 leaves head-room for the light streaks.
    shade = 0.72 + p.contrast * (0.6 * noise + 0.4 * np.abs(streaks) - 0.3)
    shade = np.clip(shade, 0.0, 1.0)
    tex = np.stack([shade, shade * 0.92, shade * 0.92], axis=-1)
    texture = (tex * 255.0 + 0.5).astype(np.uint8)
    rgba = p.rgba.copy()
    rgba[:3] = np.clip(rgba[:3] / 0.72, 0.0, 1.0)
    # clots drift with the flow and wrap around inside the tray
    xy = p.clot_xy + p.clot_vel * t
    lo, span = -0.92 * p.half_size, 1.84 * p.half_size
    xy = lo + np.mod(xy - lo, span)
    z = p.level + (wave_heights(p, xy, t) if len(xy) else np.zeros(0)) + 0.2 * p.clot_radius
    clots = np.column_stack([xy, z, p.clot_radius, p.clot_yaw + p.clot_spin * t]) if len(xy) else np.zeros((0, 5))
    return BloodState(level=p.level, rgba=rgba, specular=p.specular, heights=heights,
                      texture=texture, clots=clots)


def surface_height_at(blood: BloodState, half_size: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Rendered surface height (m, world z) at points ``xy`` (N, 2): bilinear in the height field.

    The renderer draws the field as a piecewise-linear surface over its grid, so this (not the
    analytic waves) is what the camera sees.
    """
    h = blood.heights
    r = h.shape[0]
    xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    f = np.clip((xy + half_size) / (2 * half_size) * (r - 1), 0, r - 1)
    i0 = np.minimum(f.astype(int), r - 2)
    a = f - i0
    x0, y0 = i0[:, 0], i0[:, 1]
    ax, ay = a[:, 0], a[:, 1]
    top = (1 - ax) * h[y0, x0] + ax * h[y0, x0 + 1]
    bottom = (1 - ax) * h[y0 + 1, x0] + ax * h[y0 + 1, x0 + 1]
    return blood.level + (1 - ay) * top + ay * bottom
