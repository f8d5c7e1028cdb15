"""3D object pose from a mask, a depth map and a calibrated camera: the surgemes' parameters.

Pegs and poles are prisms standing upright on the board (z = ``board_z``). Their depth is
unreliable where it matters (glints on bright plastic, holes along edges, the liquid hides the
lower part), so the estimator uses each cue for what it is good at:

1. Height of the top face: a robust upper mode of the world heights of the raw depth readings
   inside the mask (the dilated-and-filled depth of :mod:`vision.depth_fill` only when there are
   fewer than ``min_depth_points`` readings). A top within
   ``snap_to_board`` of the seated height snaps to it; with too few depth points the seated
   height is used as a prior and the confidence is lowered (``height_source`` says which).
2. Position and yaw in the top plane: the prism model is fitted to the mask silhouette through
   the camera rays: every mask-boundary pixel's ray must pass through the prism (containment),
   every sample of the model's top face must project onto the mask or onto an occluder
   (coverage; occluders are other objects' masks and pixels whose depth is nearer than the top
   plane, e.g. the pole through the ring or the grasper's jaws), and top-face depth points must
   fall on the ring, not in its hole. A robust least-squares fit (scipy) refines the best of
   several yaw starts; with ``shape: auto`` both ring shapes are fitted and the better kept.
3. The centre is the top-face centre moved down half the known height, so the submerged part
   needs no depth at all. Yaw is reported modulo ``2 pi / symmetry``.

Tools: open3d point cloud of the mask's depth, statistical outlier removal, PCA axis (the
shaft), the line moved from the visible surface onto the axis, jaw tip at the lower extreme,
pivot one jaw length up the shaft. Roll about the shaft is not observable and is not reported.

The prism fit and its geometry live in :mod:`vision.prism_fit`, the settings in
:mod:`vision.pose_config` (``vision/pose.yaml``).

:class:`vision.pose_store.PoseStore` is what the executor calls: latest pose per track id or
class, with its confidence and age.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.classes import CATEGORIES  # noqa: F401  (re-exported: vision.pose.CATEGORIES)
from calibration.camera import PinholeCamera
from calibration.transforms import make_transform, rotation_about_z
from vision.pose_config import DEFAULT_CONFIG_PATH, PEG_SHAPES, PoseConfig, PrismModel, load_config  # noqa: F401
from vision.prism_fit import fit_prism, rays_world, top_face_samples, wrap_yaw, yaw_error  # noqa: F401

_FIT_PAD = 24   # pixels of context around a mask for the prism fit's coverage term


class PoseInputError(ValueError):
    """Input the estimator cannot use at all (wrong shapes or dtypes, unknown category)."""


# ---------------------------------------------------------------------------- result types
@dataclass(frozen=True, eq=False)
class ObjectPose:
    """One object's pose in the world frame.

    Attributes:
        category: "peg", "pole" or "tool".
        valid: False when no trustworthy pose could be made; ``reason`` says why and the
            numbers are NaN.
        reason: "" when valid, else a short explanation.
        position: float64 (3,) metres, world frame: prism centre, or the tool's jaw pivot.
        rotation: float64 (3, 3) world-from-object; z is the axis (the shaft for tools).
        yaw: radians about the world z, in [0, 2 pi / symmetry) (NaN for circles and tools).
        symmetry: rotational order about z (6 hex, 3 tri, 0 continuous / not applicable).
        shape: "hex" / "tri" for pegs, "" otherwise.
        confidence: in [0, 1], from mask support, fit residual and the height source.
        point_count: valid depth points used (after filling).
        mask_pixels: pixels in the object mask.
        residual: RMS fit residual in metres.
        height_source: "depth", "board" (depth snapped to the seated height), "prior" (no
            usable depth; seated height assumed) or "" for tools.
        tip: float64 (3,) jaw tip of a tool (world, metres), else None.
        valid_before, valid_after: fraction of mask pixels with depth before / after filling.
        track_id: the tracker's id, when the caller gave one.
        timestamp: seconds (the frame's time).
    """

    category: str
    valid: bool
    reason: str = ""
    position: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    rotation: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    yaw: float = math.nan
    symmetry: int = 0
    shape: str = ""
    confidence: float = 0.0
    point_count: int = 0
    mask_pixels: int = 0
    residual: float = math.nan
    height_source: str = ""
    tip: np.ndarray | None = None
    valid_before: float = 0.0
    valid_after: float = 0.0
    track_id: int | None = None
    timestamp: float = 0.0

    @property
    def T_world_obj(self) -> np.ndarray:
        """(4, 4) float64 world-from-object transform (NaN when invalid)."""
        return make_transform(self.rotation, self.position)

    def to_dict(self) -> dict:
        """JSON-ready dict (lists for arrays, None for NaN)."""
        def num(v):
            return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v

        return {"category": self.category, "valid": self.valid, "reason": self.reason,
                "position": [num(float(v)) for v in self.position],
                "rotation": [[num(float(v)) for v in row] for row in self.rotation],
                "yaw": num(float(self.yaw)), "symmetry": self.symmetry, "shape": self.shape,
                "confidence": float(self.confidence), "point_count": self.point_count,
                "mask_pixels": self.mask_pixels, "residual": num(float(self.residual)),
                "height_source": self.height_source,
                "tip": None if self.tip is None else [float(v) for v in self.tip],
                "valid_before": self.valid_before, "valid_after": self.valid_after,
                "track_id": self.track_id, "timestamp": self.timestamp}


def _invalid(category: str, reason: str, **kw: Any) -> ObjectPose:
    return ObjectPose(category=category, valid=False, reason=reason, **kw)


# ---------------------------------------------------------------------------- the estimator
class PoseEstimator:
    """Mask + depth + camera -> :class:`ObjectPose` in the world frame.

    Args:
        config: settings (default: ``vision/pose.yaml``).

    Example:
        >>> est = PoseEstimator()                                              # doctest: +SKIP
        >>> pose = est.estimate(mask, depth, camera, T_world_cam, category="peg")  # doctest: +SKIP
        >>> pose.position, pose.yaw, pose.confidence                           # doctest: +SKIP
    """

    def __init__(self, config: PoseConfig | None = None) -> None:
        self.config = config if config is not None else load_config()
        f = self.config.fit
        self._samples = {name: top_face_samples(getattr(self.config.models, name), f.top_spacing, f.max_top_samples)
                         for name in ("peg_hex", "peg_tri", "pole")}

    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: Any) -> "PoseEstimator":
        return cls(load_config(path, **overrides))

    # ------------------------------------------------------------------ input checks
    @staticmethod
    def _check_inputs(mask, depth, camera, T_world_cam, category) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if category not in CATEGORIES:
            raise PoseInputError(f"category must be one of {CATEGORIES}, got {category!r}")
        if not isinstance(camera, PinholeCamera):
            raise PoseInputError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
        mask = np.asarray(mask)
        depth = np.asarray(depth)
        hw = (camera.height, camera.width)
        if mask.shape != hw:
            raise PoseInputError(f"mask is {mask.shape} but the camera is {hw} (H, W)")
        if depth.shape != hw:
            raise PoseInputError(f"depth is {depth.shape} but the camera is {hw} (H, W)")
        if mask.dtype != bool:
            raise PoseInputError(f"mask must be bool, got {mask.dtype}")
        if not np.issubdtype(depth.dtype, np.floating):
            raise PoseInputError(f"depth must be float metres, got {depth.dtype} (uint16 mm? divide by 1000)")
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise PoseInputError(f"T_world_cam must be a finite (4, 4) matrix, got shape {T.shape}")
        return mask, depth, T

    # ------------------------------------------------------------------ public API
    def estimate(self, mask: np.ndarray, depth: np.ndarray, camera: PinholeCamera, T_world_cam: np.ndarray, *,
                 category: str, shape: str | None = None, occluders: np.ndarray | None = None,
                 track_id: int | None = None, timestamp: float = 0.0, fill: bool | None = None,
                 tip_beyond_mask: bool = False) -> ObjectPose:
        """Pose of one object.

        Args:
            mask: bool (H, W) visible mask of the object.
            depth: float32 (H, W) metres along the optical axis, 0 = no reading.
            camera: intrinsics of the depth-aligned image (same H, W).
            T_world_cam: (4, 4) OpenCV camera to world.
            category: "peg", "pole" or "tool".
            shape: "hex" or "tri" for a peg if known; None uses the config (``auto`` fits both).
            occluders: optional bool (H, W) pixels of other objects that may hide this one.
            track_id, timestamp: copied into the result.
            fill: override ``config.fill.enabled`` for this call.
            tip_beyond_mask: tools only: follow the shaft's axis in the depth past the mask's
                end to find the jaw tip (:meth:`_shaft_past_mask`). For a tool that holds
                nothing (the hand-eye sweep): a held ring touching the jaws would carry the
                tip into the ring.
        Returns:
            :class:`ObjectPose`; ``valid`` is False (with a reason) when the input cannot give a
            pose: empty or tiny mask, no depth and no prior, a fit that does not converge.
        Raises:
            PoseInputError: mismatched sizes, wrong dtypes, unknown category or shape.
        """
        mask, depth, T = self._check_inputs(mask, depth, camera, T_world_cam, category)
        if shape is not None and shape not in PEG_SHAPES:
            raise PoseInputError(f"shape must be 'hex' or 'tri', got {shape!r}")
        if occluders is not None:
            occluders = np.asarray(occluders, dtype=bool)
            if occluders.shape != mask.shape:
                raise PoseInputError(f"occluders is {occluders.shape} but the mask is {mask.shape}")
        meta = {"track_id": track_id, "timestamp": float(timestamp)}
        n_mask = int(np.count_nonzero(mask))
        if n_mask == 0:
            return _invalid(category, "empty mask", **meta)
        if n_mask < self.config.min_mask_pixels:
            return _invalid(category, f"mask has {n_mask} pixels (< min_mask_pixels "
                            f"{self.config.min_mask_pixels})", mask_pixels=n_mask, **meta)
        # Everything below works in a window around the object: at 640x480 the full-frame
        # copies and scans cost more than the fit itself. The margin covers the fill's dilation
        # and the fit's own padding, so the result equals a full-frame run.
        mask, depth, occluders, camera = self._object_window(mask, depth, occluders, camera)
        raw = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
        before = float(np.count_nonzero(raw[mask] > 0)) / n_mask
        do_fill = self.config.fill.enabled if fill is None else bool(fill)
        filled = raw
        after = before
        if do_fill and before > 0:
            from vision.depth_fill import fill_depth_holes

            fc = self.config.fill
            res = fill_depth_holes(raw, mask, kernel=fc.kernel, kernel_shape=fc.kernel_shape, method=fc.method,
                                   max_distance_px=fc.max_distance_px, exclude=occluders)
            filled, after = res.depth, res.valid_after_mask
        meta.update(mask_pixels=n_mask, valid_before=before, valid_after=after)
        if category == "tool":
            # Raw readings only: the shaft is a few pixels wide, so filled holes copy the
            # background behind it and bend the PCA axis (measured: p95 pivot error 11 mm with
            # filling, 5 mm without).
            return self._estimate_tool(mask, raw, camera, T, meta, tip_beyond_mask=tip_beyond_mask)
        if category == "pole":
            return self._estimate_prism(mask, filled, raw, camera, T, occluders, names=["pole"], meta=meta)
        choice = shape or self.config.shape
        names = ["peg_hex", "peg_tri"] if choice == "auto" else [f"peg_{choice}"]
        return self._estimate_prism(mask, filled, raw, camera, T, occluders, names=names, meta=meta)

    def estimate_frame(self, frame, masks: np.ndarray, categories, *, track_ids=None,
                       shapes=None) -> list[ObjectPose]:
        """Poses of every mask of one :class:`calibration.frame.RGBDFrame`.

        Args:
            frame: the RGB-D frame (depth, camera, T_world_cam, timestamp).
            masks: bool (N, H, W) instance masks; each is an occluder of the others.
            categories: N category names or class indices (0 peg, 1 pole, 2 tool).
            track_ids: optional N ids copied into the poses.
            shapes: optional N peg shapes ("hex", "tri" or None).
        Returns:
            N poses, in the order of ``masks``.
        """
        masks = np.asarray(masks, dtype=bool)
        if masks.ndim != 3:
            raise PoseInputError(f"masks must be (N, H, W), got shape {masks.shape}")
        cats = [CATEGORIES[int(c)] if not isinstance(c, str) else c for c in categories]
        if len(cats) != len(masks):
            raise PoseInputError(f"{len(masks)} masks but {len(cats)} categories")
        union = masks.any(axis=0) if len(masks) else None
        out = []
        for i, m in enumerate(masks):
            out.append(self.estimate(m, frame.depth, frame.camera, frame.T_world_cam, category=cats[i],
                                     shape=None if shapes is None else shapes[i], occluders=union & ~m,
                                     track_id=None if track_ids is None else int(track_ids[i]),
                                     timestamp=frame.timestamp))
        return out

    def _object_window(self, mask, depth, occluders, camera):
        import cv2

        x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
        pad = _FIT_PAD + self.config.fill.kernel + 2
        x0, y0 = max(0, x - pad), max(0, y - pad)
        x1, y1 = min(mask.shape[1], x + w + pad), min(mask.shape[0], y + h + pad)
        win = np.s_[y0:y1, x0:x1]
        return (mask[win], depth[win], None if occluders is None else occluders[win],
                camera.crop(x0, y0, x1 - x0, y1 - y0))

    # ------------------------------------------------------------------ prisms (pegs, poles)
    def _top_height(self, pts_world: np.ndarray, model: PrismModel) -> tuple[float, str]:
        cfg = self.config
        seated = cfg.board_z + model.height
        if len(pts_world) < cfg.min_depth_points:
            return (seated, "prior") if cfg.use_board_prior else (math.nan, "")
        z = pts_world[:, 2]
        hi = np.percentile(z, 90)
        top = z[z >= hi - cfg.top_band]
        h = float(np.median(top))
        if cfg.snap_to_board > 0 and abs(h - seated) <= cfg.snap_to_board:
            return seated, "board"
        if h < seated - cfg.snap_to_board:
            # A top below its seated height is impossible: the depth saw the liquid or holes
            # were filled from it. Trust the seated height instead, flagged as a prior.
            return (seated, "prior") if cfg.use_board_prior else (math.nan, "")
        return h, "depth"

    def _estimate_prism(self, mask, depth, raw, camera, T, occluders, *, names, meta) -> ObjectPose:
        cfg, fc = self.config, self.config.fit
        category = "pole" if names == ["pole"] else "peg"
        R_wc, origin = T[:3, :3], T[:3, 3]
        H, W = mask.shape
        ys, xs = np.nonzero(mask)
        pad = _FIT_PAD
        y0, y1 = max(0, ys.min() - pad), min(H, ys.max() + pad + 1)
        x0, x1 = max(0, xs.min() - pad), min(W, xs.max() + pad + 1)
        m = mask[y0:y1, x0:x1]
        # Raw readings inside the mask measure the object; filled values only copy neighbours,
        # so they are used for the height only when the raw readings are too few.
        d = raw[y0:y1, x0:x1]
        if np.count_nonzero(m & (d > 0)) < cfg.min_depth_points:
            d = depth[y0:y1, x0:x1]
        vy, vx = np.nonzero(m & (d > 0))
        pix = np.stack([vx + x0, vy + y0], axis=1)
        pts_cam = camera.backproject(pix, d[vy, vx])
        pts_world = pts_cam @ R_wc.T + origin
        pts_world = self._clean_points(pts_world)
        n_points = len(pts_world)

        # boundary pixels of the mask (containment) and all mask pixels (initial centre)
        import cv2

        inner = cv2.erode(m.view(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        by, bx = np.nonzero(m & ~inner.astype(bool))
        if len(by) > fc.max_boundary_pixels:
            keep = np.linspace(0, len(by) - 1, fc.max_boundary_pixels).astype(int)
            by, bx = by[keep], bx[keep]
        b_dirs = rays_world(camera, R_wc, np.stack([bx + x0, by + y0], axis=1))
        all_dirs = rays_world(camera, R_wc, np.stack([xs, ys], axis=1)[:: max(1, len(xs) // 400)])

        # coarse stage of every shape, then refine every one and keep the best refined cost. A
        # shape whose best yaw start cost 1.5x more was once skipped: under the robot world's
        # blood a triangle's coarse cost ran 2-30x the hexagon's while its refined cost was half
        # (seed 38672: two triangles read as hexagons in every view, every grasp beside the wall)
        staged = []
        for name in names:
            model = getattr(cfg.models, name)
            h, source = self._top_height(pts_world, model)
            if not math.isfinite(h):
                return _invalid(category, f"no usable depth inside the mask ({n_points} points) and the "
                                "board prior is off", point_count=n_points, **meta)
            fit = fit_prism(model, self._samples[name], fc, top_band=cfg.top_band, h=h, origin=origin, R_wc=R_wc,
                            camera=camera, b_dirs=b_dirs, all_dirs=all_dirs, pts_world=pts_world, m=m,
                            raw_crop=raw[y0:y1, x0:x1], occluders=occluders, offset=(x0, y0))
            if fit is not None:
                staged.append((fit.coarse, name, h, source, model, fit.refine))
        staged.sort(key=lambda t: t[0])
        best = None
        for coarse, name, h, source, model, refine in staged:
            fit = refine()
            if best is None or fit.score < best[0].score:
                best = (fit, h, source, model, name)
        if best is None:
            return _invalid(category, "model fit failed (rays do not reach the top plane)", point_count=n_points,
                            **meta)
        fit, h, source, model, name = best
        centre = np.array([fit.x[0], fit.x[1], h - model.height / 2])
        yaw = float(fit.x[2]) if model.sides else 0.0
        rotation = rotation_about_z(yaw) if model.sides else np.eye(3)
        if cfg.axis == "fit" and n_points >= 3 * cfg.min_depth_points:
            rotation = self._fit_axis(pts_world, h) @ rotation
        c = cfg.confidence
        conf = (1 - math.exp(-meta["mask_pixels"] / c.pixels_scale)) * math.exp(-(fit.rms / c.residual_scale) ** 2)
        if source == "prior":
            conf *= c.prior_factor
        shape = name.split("_")[1] if category == "peg" else ""
        return ObjectPose(category=category, valid=True, position=centre, rotation=rotation,
                          yaw=wrap_yaw(yaw, model.sides), symmetry=model.sides, shape=shape,
                          confidence=float(np.clip(conf, 0, 1)), point_count=n_points, residual=float(fit.rms),
                          height_source=source, **meta)

    def _clean_points(self, pts: np.ndarray) -> np.ndarray:
        # Mixed pixels along the silhouette read the background far below: drop points more than
        # 4 robust sigmas (at least 1.5 cm) below the median height before the height estimate.
        if len(pts) < 4:
            return pts
        z = pts[:, 2]
        med = np.median(z)
        mad = 1.4826 * np.median(np.abs(z - med))
        return pts[np.abs(z - med) <= max(4 * mad, 0.015)]

    def _fit_axis(self, pts_world: np.ndarray, h: float) -> np.ndarray:
        """Rotation taking world z onto the normal of the top-face points' plane: RANSAC (100
        draws of 3 points, 1 mm), then a least-squares plane through the best draw's inliers.
        Its own generator, seeded per call: open3d's ``segment_plane``, used before, draws from
        one process-wide generator across its threads, so even seeded the same points gave
        another plane from call to call (the axis then depended on the calls before it)."""
        top = pts_world[np.abs(pts_world[:, 2] - h) <= self.config.top_band]
        if len(top) < 10:
            return np.eye(3)
        draws = np.random.default_rng(0).integers(0, len(top), (100, 3))
        p0, p1, p2 = top[draws[:, 0]], top[draws[:, 1]], top[draws[:, 2]]
        normals = np.cross(p1 - p0, p2 - p0)
        norm = np.linalg.norm(normals, axis=1)
        good = norm > 1e-12                     # three distinct, not collinear points
        if not good.any():
            return np.eye(3)
        normals, p0 = normals[good] / norm[good, None], p0[good]
        inliers = np.abs((top[None] - p0[:, None]) @ normals[..., None])[..., 0] <= 0.001    # (D, N)
        best = inliers[int(np.argmax(inliers.sum(axis=1)))]
        pts = top[best]
        n = np.linalg.svd(pts - pts.mean(axis=0), full_matrices=False)[2][2] if len(pts) >= 3 else normals[0]
        n = np.asarray(n, dtype=np.float64)
        n /= np.linalg.norm(n)
        if n[2] < 0:
            n = -n
        v = np.cross([0.0, 0.0, 1.0], n)
        s, cth = np.linalg.norm(v), n[2]
        if s < 1e-9:
            return np.eye(3)
        k = v / s
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + s * Kx + (1 - cth) * Kx @ Kx

    # ------------------------------------------------------------------ tools
    def _shaft_past_mask(self, s_end: float, line: np.ndarray, axis: np.ndarray, mask: np.ndarray,
                         depth: np.ndarray, camera: PinholeCamera, T: np.ndarray) -> np.ndarray:
        """The tool's depth readings past the mask's end along its shaft: (K,) float64, their
        distances (m) along ``axis`` from ``line`` (a point on the axis, world frame; the tip is
        on the low side).

        ``s_end``: where the mask's cloud ends (its 1st percentile). Every depth reading of the
        window outside ``mask`` within ``tool.tip_search_radius`` of the axis and at most
        ``tool.tip_search_length`` below ``s_end`` is a candidate; walking down the shaft from
        ``s_end``, the run ends at the first gap over ``tool.tip_search_gap``. The tool hangs
        centimetres above anything else in the hand-eye sweep, so a reading that near its axis
        is the tool: the jaws the mask left out."""
        tc = self.config.tool
        ys, xs = np.nonzero((depth > 0) & ~mask)
        pts = camera.backproject(np.stack([xs, ys], axis=1), depth[ys, xs]) @ T[:3, :3].T + T[:3, 3]
        rel = pts - line
        along = rel @ axis
        across = np.linalg.norm(rel - np.outer(along, axis), axis=1)
        run = np.sort(along[(across <= tc.tip_search_radius) & (along < s_end)
                            & (along >= s_end - tc.tip_search_length)])[::-1]
        gaps = np.diff(np.concatenate([[s_end], run])) < -tc.tip_search_gap
        return run[:int(np.argmax(gaps))] if gaps.any() else run

    def _estimate_tool(self, mask, depth, camera, T, meta, *, tip_beyond_mask: bool = False) -> ObjectPose:
        tc, c = self.config.tool, self.config.confidence
        ys, xs = np.nonzero(mask & (depth > 0))
        if len(ys) < tc.min_points:
            return _invalid("tool", f"{len(ys)} valid depth points in the tool mask (< tool.min_points "
                            f"{tc.min_points})", point_count=len(ys), **meta)
        import open3d as o3d

        pts = camera.backproject(np.stack([xs, ys], axis=1), depth[ys, xs]) @ T[:3, :3].T + T[:3, 3]
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pc, _ = pc.remove_statistical_outlier(nb_neighbors=tc.outlier_neighbors, std_ratio=tc.outlier_std)
        pts = np.asarray(pc.points)
        if len(pts) < tc.min_points:
            return _invalid("tool", f"{len(pts)} depth points left after outlier removal", point_count=len(pts),
                            **meta)
        mean, cov = pc.compute_mean_and_covariance()
        evals, evecs = np.linalg.eigh(cov)
        axis = evecs[:, -1]
        if axis[2] < 0:
            axis = -axis
        elong = math.sqrt(max(evals[-1], 0) / max(evals[-2], 1e-12))
        if elong < tc.min_elongation:
            return _invalid("tool", f"tool points are not elongated (axis ratio {elong:.1f} < "
                            f"tool.min_elongation {tc.min_elongation:g}): no shaft axis",
                            point_count=len(pts), **meta)
        # Visible surface points sit on the camera side of the shaft: their mean is 2r/pi off
        # the axis (mean of a half circle), so move the line away from the camera by that much.
        view = mean - T[:3, 3]
        view -= axis * (view @ axis)
        view /= max(np.linalg.norm(view), 1e-12)
        line = mean + view * (2 * tc.shaft_radius / math.pi)
        s = (pts - line) @ axis
        if tip_beyond_mask:
            past = self._shaft_past_mask(float(np.percentile(s, 1)), line, axis, mask, depth, camera, T)
            s_min = float(np.percentile(np.concatenate([s, past]), 1)) - tc.followed_tip_offset
        else:
            s_min = float(np.percentile(s, 1)) - tc.tip_offset
        tip = line + s_min * axis
        pivot = tip + tc.jaw_length * axis
        perp = pts - line - np.outer(s, axis)
        resid = float(np.sqrt(np.mean(np.maximum(np.linalg.norm(perp, axis=1) - tc.shaft_radius, 0) ** 2)))
        x = np.cross([0.0, 0.0, 1.0], axis)
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
        R = np.stack([x, np.cross(axis, x), axis], axis=1)
        conf = (1 - math.exp(-len(pts) / c.pixels_scale)) * math.exp(-(resid / c.residual_scale) ** 2)
        # a short cloud (little shaft in view) gives a less certain axis: full trust from an
        # elongation of 3 on, half at 2 (axis error p95 ~10 deg at >= 3, ~11 deg from 2)
        conf *= min(1.0, (elong - 1.0) / 2.0)
        reason = ""
        if tip[2] < self.config.board_z + tc.submerged_below:
            conf *= c.submerged_factor
        return ObjectPose(category="tool", valid=True, reason=reason, position=pivot, rotation=R,
                          symmetry=0, confidence=float(np.clip(conf, 0, 1)), point_count=len(pts),
                          residual=resid, tip=tip, **meta)


# ---------------------------------------------------------------------------- the store
