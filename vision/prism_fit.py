"""Fitting a prism model (a peg's ring or a pole's cylinder) to a mask silhouette through the
camera rays, and the 2D geometry it needs.

:func:`fit_prism` is step 2 of :mod:`vision.pose`: containment (every mask-boundary ray passes
through the prism), coverage (every top-face sample of the model projects onto the mask or an
occluder) and top-face depth points on the ring, refined by a robust least-squares fit from the
best of several yaw starts. Distances are metres, angles radians, world frame z up.
"""

from __future__ import annotations

import math

from typing import Callable, NamedTuple

import numpy as np

from calibration.camera import PinholeCamera
from vision.pose_config import FitConfig, PrismModel


# ---------------------------------------------------------------------------- geometry
def _polygon_normals(sides: int, yaw) -> np.ndarray:
    """(sides, 2) outward edge normals of a regular polygon whose first vertex is at yaw + pi/2;
    (K, sides, 2) for K yaws.

    Matches ``synthetic.mjcf.ring_mesh``: vertices at yaw + pi/2 + 2 pi k / n, so edge normals
    sit halfway between them.
    """
    a = np.asarray(yaw, dtype=np.float64)[..., None] + np.pi / 2 + np.pi / sides + 2 * np.pi * np.arange(sides) / sides
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def _sd_shape(p: np.ndarray, centre: np.ndarray, yaw, sides: int, circumradius: float) -> np.ndarray:
    """Signed distance (m, > 0 outside) of points (N, 2) to a regular polygon or circle: (N,),
    or (K, N) for K polygon yaws at once (the fit's yaw starts).

    For polygons this is the max over edge planes: exact inside and along edges, a slight
    underestimate beyond the corners, which is all the fit needs.
    """
    d = p - centre
    if sides == 0:
        return np.linalg.norm(d, axis=-1) - circumradius
    inradius = circumradius * math.cos(math.pi / sides)
    return (d @ np.swapaxes(_polygon_normals(sides, yaw), -1, -2)).max(axis=-1) - inradius


def _rotate(xy: np.ndarray, yaw) -> np.ndarray:
    """Points (S, 2) rotated by ``yaw`` about the origin: (S, 2), or (K, S, 2) for K yaws."""
    cs, sn = np.cos(yaw), np.sin(yaw)
    R = np.moveaxis(np.array([[cs, sn], [-sn, cs]]), (0, 1), (-2, -1))   # (2, 2) or (K, 2, 2)
    return xy @ R


def _sd_ring(p, centre, yaw, model: PrismModel) -> np.ndarray:
    sd = _sd_shape(p, centre, yaw, model.sides, model.outer_circumradius)
    if model.inner_circumradius > 0:
        sd = np.maximum(sd, -_sd_shape(p, centre, yaw, model.sides, model.inner_circumradius))
    return sd


def _sd_shape_grad(p: np.ndarray, centre: np.ndarray, yaw: float, sides: int,
                   circumradius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_sd_shape` of points (N, 2) with its gradients: d/d centre (N, 2), d/d yaw (N,)."""
    d = p - centre
    if sides == 0:
        r = np.linalg.norm(d, axis=-1)
        g = -d / np.maximum(r, 1e-12)[:, None]
        return r - circumradius, g, np.zeros(len(p))
    normals = _polygon_normals(sides, yaw)
    proj = d @ normals.T
    k = proj.argmax(axis=1)
    n = normals[k]
    sd = proj[np.arange(len(p)), k] - circumradius * math.cos(math.pi / sides)
    dn = np.stack([-n[:, 1], n[:, 0]], axis=1)          # d normal / d yaw
    return sd, -n, np.einsum("ij,ij->i", dn, d)


def _sd_ring_grad(p, centre, yaw, model: PrismModel):
    sd, gc, gy = _sd_shape_grad(p, centre, yaw, model.sides, model.outer_circumradius)
    if model.inner_circumradius > 0:
        si, gci, gyi = _sd_shape_grad(p, centre, yaw, model.sides, model.inner_circumradius)
        inner = -si > sd
        sd = np.where(inner, -si, sd)
        gc = np.where(inner[:, None], -gci, gc)
        gy = np.where(inner, -gyi, gy)
    return sd, gc, gy


def top_face_samples(model: PrismModel, spacing: float, max_samples: int) -> np.ndarray:
    """(N, 2) points on the top face of ``model`` (object frame, yaw 0), a regular grid."""
    R = model.outer_circumradius
    g = np.arange(-R, R + 1e-12, spacing)
    xy = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    keep = _sd_ring(xy, np.zeros(2), 0.0, model) <= -0.25 * spacing
    xy = xy[keep]
    if len(xy) > max_samples:
        xy = xy[np.linspace(0, len(xy) - 1, max_samples).astype(int)]
    return xy


def rays_world(camera: PinholeCamera, R_wc: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Unnormalised world ray directions (N, 3) of pixel centres (N, 2); camera z component 1."""
    n = camera.normalized_rays(pixels.astype(np.float64))
    d_cam = np.concatenate([n, np.ones((len(n), 1))], axis=1)
    return d_cam @ R_wc.T


def _plane_hits(origin: np.ndarray, dirs: np.ndarray, heights: np.ndarray) -> np.ndarray:
    """xy (N, K, 2) where rays (N, 3) from ``origin`` cross the planes z = heights (K,)."""
    dz = dirs[:, 2:3]
    dz = np.where(np.abs(dz) < 1e-9, -1e-9, dz)
    lam = (heights[None, :] - origin[2]) / dz                       # (N, K)
    return origin[None, None, :2] + lam[..., None] * dirs[:, None, :2]


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear samples of ``img`` at (x, y) (clamped to the image) and the gradients d/dx, d/dy."""
    h, w = img.shape
    inside_x = (x >= 0) & (x <= w - 1.0001)
    inside_y = (y >= 0) & (y <= h - 1.0001)
    x = np.clip(x, 0, w - 1.0001)
    y = np.clip(y, 0, h - 1.0001)
    x0 = x.astype(np.int64)
    y0 = y.astype(np.int64)
    fx, fy = x - x0, y - y0
    i00, i01 = img[y0, x0], img[y0, x0 + 1]
    i10, i11 = img[y0 + 1, x0], img[y0 + 1, x0 + 1]
    a = i00 * (1 - fx) + i01 * fx
    b = i10 * (1 - fx) + i11 * fx
    gx = np.where(inside_x, (i01 - i00) * (1 - fy) + (i11 - i10) * fy, 0.0)
    gy = np.where(inside_y, b - a, 0.0)
    return a * (1 - fy) + b * fy, gx, gy


def wrap_yaw(yaw: float, symmetry: int) -> float:
    """``yaw`` modulo ``2 pi / symmetry`` in [0, period); symmetry 0 gives NaN (undefined)."""
    if symmetry <= 0 or not math.isfinite(yaw):
        return math.nan
    period = 2 * math.pi / symmetry
    return float(yaw % period)


def yaw_error(a: float, b: float, symmetry: int) -> float:
    """Smallest angle (rad, >= 0) between yaws ``a`` and ``b`` under ``symmetry``-fold symmetry."""
    if symmetry <= 0:
        return math.nan
    period = 2 * math.pi / symmetry
    d = (a - b) % period
    return float(min(d, period - d))


# ---------------------------------------------------------------------------- the fit
class PrismFit(NamedTuple):
    """A refined fit."""

    x: np.ndarray        # (3,) centre x, y (m, world) and yaw (rad; 0 for a circle)
    score: float         # mean soft-L1 cost, comparable across shapes
    rms: float           # residual RMS (m)
    coarse: float        # the best cost of the yaw starts


class StagedFit(NamedTuple):
    """The coarse stage of :func:`fit_prism`, with the refinement still to run."""

    coarse: float                       # the best cost of the yaw starts, same scale as ``score``
    refine: Callable[[], PrismFit]      # runs the least-squares refinement


def fit_prism(model: PrismModel, samples: np.ndarray, fc: FitConfig, *, top_band: float, h: float, origin, R_wc,
              camera: PinholeCamera, b_dirs, all_dirs, pts_world, m, raw_crop, occluders, offset) -> StagedFit | None:
    """Fit centre (x, y) and yaw of ``model`` with its top face at height ``h`` (world, metres).

    ``samples`` (S, 2) are the model's top-face samples (:func:`top_face_samples`); ``b_dirs``
    (Nb, 3) and ``all_dirs`` (Na, 3) world rays of the mask's boundary and of its pixels;
    ``pts_world`` (N, 3) its depth points; ``m`` and ``raw_crop`` the mask and raw depth in the
    window whose top-left pixel is ``offset``; ``occluders`` full-window bool or None.

    Two stages, so that a caller comparing shapes refines only the plausible ones: returns a
    :class:`StagedFit` (the coarse cost, and the refinement to run for a :class:`PrismFit`), or
    None when the geometry does not apply.
    """
    import cv2
    from scipy.optimize import least_squares

    x0, y0 = offset
    if origin[2] <= h:
        return None  # camera below the top face: the model does not apply
    heights = h - model.height * np.linspace(0.0, 1.0, fc.wall_samples)
    hits = _plane_hits(origin, b_dirs, heights)                       # (Nb, K, 2)
    nb, nk = hits.shape[:2]
    hits_flat = hits.reshape(-1, 2)
    mid = _plane_hits(origin, all_dirs, np.array([h - model.height / 2]))[:, 0]
    centre0 = np.median(mid, axis=0)
    # top-face depth points must lie on the ring (not in its hole): use their ray hits on
    # the plane z = h, which are more precise than the noisy depth itself
    top_pts = pts_world[np.abs(pts_world[:, 2] - h) <= top_band] if len(pts_world) else pts_world
    if len(top_pts):
        dirs = top_pts - origin
        top_xy = _plane_hits(origin, dirs[:: max(1, len(dirs) // 150)], np.array([h]))[:, 0]
    else:
        top_xy = np.zeros((0, 2))
    # coverage: distance (px) to the nearest pixel that is this mask or an occluder
    seen = m.copy()
    if occluders is not None:
        seen |= occluders[y0:y0 + m.shape[0], x0:x0 + m.shape[1]]
    ch, cw = m.shape
    vv, uu = np.mgrid[0:ch, 0:cw]
    dirs_crop = rays_world(camera, R_wc, np.stack([uu.ravel() + x0, vv.ravel() + y0], axis=1))
    dz = dirs_crop[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z_plane = np.where(dz < -1e-9, (h - origin[2]) / dz, np.inf).reshape(ch, cw)  # camera z of the plane
    seen |= (raw_crop > 0) & (raw_crop < z_plane - fc.occluder_margin)
    dt = cv2.distanceTransform((~seen).view(np.uint8), cv2.DIST_L2, 5).astype(np.float64)
    R_cw = R_wc.T
    t_cw = -R_cw @ origin
    zm = z_plane[m]
    px_size = float(np.median(zm[np.isfinite(zm)])) / camera.fx if np.isfinite(zm).any() else 0.001
    w_cov = math.sqrt(fc.coverage_weight) * px_size
    w_top = math.sqrt(fc.top_weight)
    circle = model.sides == 0
    n_par = 2 if circle else 3
    fx, fy = camera.fx, camera.fy
    cache: dict = {}

    def evaluate(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = p.tobytes()
        if key in cache:
            return cache[key]
        c = p[:2]
        yaw = 0.0 if circle else float(p[2])
        # containment: each boundary ray must cross the prism at one of the sampled heights
        sd, gc, gy = _sd_shape_grad(hits_flat, c, yaw, model.sides, model.outer_circumradius)
        sd = sd.reshape(nb, nk)
        j = sd.argmin(axis=1)
        pick = np.arange(nb) * nk + j
        sdm = sd[np.arange(nb), j]
        out = sdm > 0
        J1 = np.zeros((nb, n_par))
        J1[:, :2] = gc[pick] * out[:, None]
        if not circle:
            J1[:, 2] = gy[pick] * out
        r1 = np.where(out, sdm, 0.0)
        # coverage: every top-face sample of the model lands on the mask or an occluder
        rot = _rotate(samples, yaw)
        pw = np.concatenate([rot + c, np.full((len(rot), 1), h)], axis=1)
        pc = pw @ R_cw.T + t_cw
        Z = pc[:, 2]
        if camera.has_distortion:
            uv = camera.project(pc)
        else:
            uv = np.stack([fx * pc[:, 0] / Z + camera.cx, fy * pc[:, 1] / Z + camera.cy], axis=1)
        val, gu, gv = _bilinear(dt, uv[:, 0] - x0, uv[:, 1] - y0)
        # d pixel / d world xy (pinhole part; distortion only bends it slightly)
        du = fx * (R_cw[0, :2][None, :] / Z[:, None] - pc[:, :1] * R_cw[2, :2][None, :] / (Z * Z)[:, None])
        dv = fy * (R_cw[1, :2][None, :] / Z[:, None] - pc[:, 1:2] * R_cw[2, :2][None, :] / (Z * Z)[:, None])
        g_xy = gu[:, None] * du + gv[:, None] * dv                          # d dt / d world xy
        J2 = np.zeros((len(rot), n_par))
        J2[:, :2] = g_xy * w_cov
        if not circle:
            drot = np.stack([-rot[:, 1], rot[:, 0]], axis=1)                 # d rotated sample / d yaw
            J2[:, 2] = np.einsum("ij,ij->i", g_xy, drot) * w_cov
        r2 = val * w_cov
        rs, Js = [r1, r2], [J1, J2]
        if len(top_xy):
            st, gct, gyt = _sd_ring_grad(top_xy, c, yaw, model)
            o3 = st > 0
            J3 = np.zeros((len(top_xy), n_par))
            J3[:, :2] = gct * (o3 * w_top)[:, None]
            if not circle:
                J3[:, 2] = gyt * o3 * w_top
            rs.append(np.where(o3, st, 0.0) * w_top)
            Js.append(J3)
        res = (np.concatenate(rs), np.concatenate(Js))
        cache.clear()
        cache[key] = res
        return res

    def score(r: np.ndarray) -> np.ndarray | float:
        # mean soft-L1 cost per residual: comparable across shapes with different sample counts
        z = (r / fc.robust_scale) ** 2
        cost = np.mean(2 * (np.sqrt(1 + z) - 1), axis=-1)
        return float(cost) if np.ndim(cost) == 0 else cost

    def coarse_costs(yaws: np.ndarray) -> np.ndarray:
        # the residuals of evaluate() at centre0 for every yaw start in one batch: (K,) costs
        sd = _sd_shape(hits_flat, centre0, yaws, model.sides, model.outer_circumradius)
        contain = np.maximum(sd.reshape(len(yaws), nb, nk).min(axis=2), 0.0)
        rot = _rotate(samples, yaws)                                                 # (K, S, 2)
        pw = np.concatenate([(rot + centre0).reshape(-1, 2), np.full((rot.shape[0] * rot.shape[1], 1), h)], 1)
        uv = camera.project(pw @ R_cw.T + t_cw)
        cover = _bilinear(dt, uv[:, 0] - x0, uv[:, 1] - y0)[0].reshape(len(yaws), -1) * w_cov
        parts = [contain, cover]
        if len(top_xy):
            parts.append(np.maximum(_sd_ring(top_xy, centre0, yaws, model), 0.0) * w_top)
        return score(np.concatenate(parts, axis=1))

    if circle:
        start = np.array(centre0)
        coarse = score(evaluate(start)[0])
    else:
        period = 2 * math.pi / model.sides
        yaws = np.arange(fc.yaw_starts) * period / fc.yaw_starts
        costs = coarse_costs(yaws)
        start = np.array([*centre0, yaws[int(np.argmin(costs))]])   # refine from the best yaw start only
        coarse = float(costs.min())

    def refine() -> PrismFit:
        # tolerances: 1e-4 relative on x is ~10 um at board scale, far below the 0.3 mm pixel
        # (measured against 1e-5: positions moved <= 0.04 mm, median 0; 1.2x faster)
        sol = least_squares(lambda q: evaluate(q)[0], start, jac=lambda q: evaluate(q)[1], loss="soft_l1",
                            f_scale=fc.robust_scale, x_scale=np.array([0.001, 0.001, 0.05])[:n_par],
                            max_nfev=fc.max_evaluations, ftol=1e-4, xtol=1e-4, gtol=1e-6)
        r = evaluate(sol.x)[0]
        return PrismFit(x=sol.x if not circle else np.array([*sol.x, 0.0]), score=score(r),
                        rms=float(np.sqrt(np.mean(r ** 2))), coarse=coarse)

    return StagedFit(coarse=coarse, refine=refine)
