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

:class:`vision.pose_store.PoseStore` is what the executor calls: latest pose per track id or
class, with its confidence and age.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.camera import PinholeCamera
from calibration.transforms import make_transform, rotation_about_z
from common.config import ConfigError, from_dict, load_yaml

DEFAULT_CONFIG_PATH = Path(__file__).with_name("pose.yaml")
CATEGORIES = ("peg", "pole", "tool")
# A second ring shape is refined only if its best yaw start costs less than this multiple of
# the first shape's: on our rendered pegs the wrong shape's start cost is 3-20x higher, so 1.5
# skips it almost always and never dropped the right one in the evaluation set.
_SHAPE_PRUNE = 1.5
_FIT_PAD = 24   # pixels of context around a mask for the prism fit's coverage term
PEG_SHAPES = {"hex": 6, "tri": 3}


class PoseInputError(ValueError):
    """Input the estimator cannot use at all (wrong shapes or dtypes, unknown category)."""


# ---------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class PrismModel:
    """A regular-polygon ring (or a cylinder when ``sides`` is 0), axis +z, centred."""

    sides: int = 6
    outer_circumradius: float = 0.011
    inner_circumradius: float = 0.005
    height: float = 0.012

    def __post_init__(self) -> None:
        if self.sides not in (0, 3, 4, 5, 6, 8):
            raise ConfigError(f"model sides must be 0 (circle) or 3-8, got {self.sides}")
        if not (self.outer_circumradius > 0 and 0 <= self.inner_circumradius < self.outer_circumradius):
            raise ConfigError("model radii must satisfy 0 <= inner < outer, got "
                              f"{self.inner_circumradius}, {self.outer_circumradius}")
        if not self.height > 0:
            raise ConfigError(f"model height must be > 0, got {self.height}")

    @property
    def symmetry(self) -> int:
        return self.sides


@dataclass(frozen=True)
class FillConfig:
    enabled: bool = True
    kernel: int = 7
    kernel_shape: str = "ellipse"
    method: str = "nearest"
    max_distance_px: float = 0.0


@dataclass(frozen=True)
class FitConfig:
    wall_samples: int = 3
    top_spacing: float = 0.001
    max_top_samples: int = 160
    max_boundary_pixels: int = 150
    yaw_starts: int = 8
    coverage_weight: float = 1.0
    top_weight: float = 0.5
    robust_scale: float = 0.0008
    max_evaluations: int = 120
    occluder_margin: float = 0.003

    def __post_init__(self) -> None:
        if self.wall_samples < 2 or self.yaw_starts < 1 or self.max_evaluations < 4:
            raise ConfigError("fit: wall_samples >= 2, yaw_starts >= 1, max_evaluations >= 4 required")
        if not (self.top_spacing > 0 and self.robust_scale > 0):
            raise ConfigError("fit: top_spacing and robust_scale must be > 0")


@dataclass(frozen=True)
class ToolConfig:
    jaw_length: float = 0.013
    shaft_radius: float = 0.0035
    min_points: int = 30
    submerged_below: float = 0.012
    outlier_neighbors: int = 16
    outlier_std: float = 2.0


@dataclass(frozen=True)
class ConfidenceConfig:
    pixels_scale: float = 150.0
    residual_scale: float = 0.0015
    prior_factor: float = 0.5
    submerged_factor: float = 0.5


@dataclass(frozen=True)
class ModelsConfig:
    peg_hex: PrismModel = field(default_factory=lambda: PrismModel(6, 0.011, 0.005, 0.012))
    peg_tri: PrismModel = field(default_factory=lambda: PrismModel(3, 0.01375, 0.008, 0.012))
    pole: PrismModel = field(default_factory=lambda: PrismModel(0, 0.0025, 0.0, 0.035))


@dataclass(frozen=True)
class PoseConfig:
    """Estimator settings; defaults equal ``vision/pose.yaml`` (see its comments)."""

    board_z: float = 0.0
    snap_to_board: float = 0.003
    axis: str = "world_z"
    min_mask_pixels: int = 12
    min_depth_points: int = 6
    use_board_prior: bool = True
    top_band: float = 0.0025
    shape: str = "auto"
    fill: FillConfig = field(default_factory=FillConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    tool: ToolConfig = field(default_factory=ToolConfig)
    confidence: ConfidenceConfig = field(default_factory=ConfidenceConfig)
    models: ModelsConfig = field(default_factory=ModelsConfig)

    def __post_init__(self) -> None:
        if self.axis not in ("world_z", "fit"):
            raise ConfigError(f"axis must be 'world_z' or 'fit', got {self.axis!r}")
        if self.shape not in ("auto", *PEG_SHAPES):
            raise ConfigError(f"shape must be 'auto', 'hex' or 'tri', got {self.shape!r}")
        from vision.depth_fill import FILL_METHODS

        if self.fill.method not in FILL_METHODS:
            raise ConfigError(f"fill.method must be one of {FILL_METHODS}, got {self.fill.method!r}")
        if self.fill.kernel < 0:
            raise ConfigError(f"fill.kernel must be >= 0, got {self.fill.kernel}")


def load_config(path: str | Path | None = None, **overrides: Any) -> PoseConfig:
    """Read a pose YAML (default ``vision/pose.yaml``); keyword overrides replace top-level keys.

    Raises:
        ConfigError: unreadable file, unknown key (naming the nearest valid one), bad value.
    """
    config = load_yaml(PoseConfig, path or DEFAULT_CONFIG_PATH)
    if overrides:
        config = from_dict(PoseConfig, {**_shallow(config), **overrides})
    return config


def _shallow(config: PoseConfig) -> dict:
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}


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


# ---------------------------------------------------------------------------- geometry helpers
def _polygon_normals(sides: int, yaw: float) -> np.ndarray:
    """(sides, 2) outward edge normals of a regular polygon whose first vertex is at yaw + pi/2.

    Matches ``synthetic.mjcf.ring_mesh``: vertices at yaw + pi/2 + 2 pi k / n, so edge normals
    sit halfway between them.
    """
    a = yaw + np.pi / 2 + np.pi / sides + 2 * np.pi * np.arange(sides) / sides
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def _sd_shape(p: np.ndarray, centre: np.ndarray, yaw: float, sides: int, circumradius: float) -> np.ndarray:
    """Signed distance (m, > 0 outside) of points (..., 2) to a regular polygon or circle.

    For polygons this is the max over edge planes: exact inside and along edges, a slight
    underestimate beyond the corners, which is all the fit needs.
    """
    d = p - centre
    if sides == 0:
        return np.linalg.norm(d, axis=-1) - circumradius
    inradius = circumradius * math.cos(math.pi / sides)
    return (d @ _polygon_normals(sides, yaw).T).max(axis=-1) - inradius


def _sd_shape_yaws(p: np.ndarray, centre: np.ndarray, yaws: np.ndarray, sides: int,
                   circumradius: float) -> np.ndarray:
    """:func:`_sd_shape` of points (N, 2) for K yaws at once (polygons): (K, N) metres."""
    a = (yaws[:, None] + np.pi / 2 + np.pi / sides + 2 * np.pi * np.arange(sides) / sides)     # (K, sides)
    normals = np.stack([np.cos(a), np.sin(a)], axis=-1)                                        # (K, sides, 2)
    return np.einsum("nd,ksd->kns", p - centre, normals).max(axis=-1) - circumradius * math.cos(math.pi / sides)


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


def _rays_world(camera: PinholeCamera, R_wc: np.ndarray, pixels: np.ndarray) -> np.ndarray:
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
                 track_id: int | None = None, timestamp: float = 0.0, fill: bool | None = None) -> ObjectPose:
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
            return self._estimate_tool(mask, raw, camera, T, meta)
        if category == "pole":
            return self._estimate_prism(mask, filled, raw, camera, T, occluders, ["pole"], meta)
        choice = shape or self.config.shape
        names = ["peg_hex", "peg_tri"] if choice == "auto" else [f"peg_{choice}"]
        return self._estimate_prism(mask, filled, raw, camera, T, occluders, names, meta)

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

    def _estimate_prism(self, mask, depth, raw, camera, T, occluders, names, meta) -> ObjectPose:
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
        b_dirs = _rays_world(camera, R_wc, np.stack([bx + x0, by + y0], axis=1))
        all_dirs = _rays_world(camera, R_wc, np.stack([xs, ys], axis=1)[:: max(1, len(xs) // 400)])

        best = None
        coarse_best = None
        for name in names:
            model = getattr(cfg.models, name)
            h, source = self._top_height(pts_world, model)
            if not math.isfinite(h):
                return _invalid(category, f"no usable depth inside the mask ({n_points} points) and the "
                                "board prior is off", point_count=n_points, **meta)
            limit = None if coarse_best is None else _SHAPE_PRUNE * coarse_best
            fit = self._fit_prism(name, model, h, origin, R_wc, camera, b_dirs, all_dirs, pts_world,
                                  m, d, raw[y0:y1, x0:x1], occluders, (x0, y0), coarse_limit=limit)
            if fit is None or fit["x"] is None:
                continue
            coarse_best = fit["coarse"] if coarse_best is None else min(coarse_best, fit["coarse"])
            fit.update(height=h, source=source, model=model, name=name)
            if best is None or fit["score"] < best["score"]:
                best = fit
        if best is None:
            return _invalid(category, "model fit failed (rays do not reach the top plane)", point_count=n_points,
                            **meta)
        model = best["model"]
        centre = np.array([best["x"][0], best["x"][1], best["height"] - model.height / 2])
        yaw = float(best["x"][2]) if model.sides else 0.0
        rotation = rotation_about_z(yaw) if model.sides else np.eye(3)
        if cfg.axis == "fit" and n_points >= 3 * cfg.min_depth_points:
            rotation = self._fit_axis(pts_world, best["height"]) @ rotation
        c = cfg.confidence
        conf = (1 - math.exp(-meta["mask_pixels"] / c.pixels_scale)) * math.exp(-(best["rms"] / c.residual_scale) ** 2)
        if best["source"] == "prior":
            conf *= c.prior_factor
        shape = best["name"].split("_")[1] if category == "peg" else ""
        return ObjectPose(category=category, valid=True, position=centre, rotation=rotation,
                          yaw=wrap_yaw(yaw, model.sides), symmetry=model.sides, shape=shape,
                          confidence=float(np.clip(conf, 0, 1)), point_count=n_points, residual=float(best["rms"]),
                          height_source=best["source"], **meta)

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
        """Rotation taking world z onto the RANSAC normal of the top-face points (open3d)."""
        import open3d as o3d

        top = pts_world[np.abs(pts_world[:, 2] - h) <= self.config.top_band]
        if len(top) < 10:
            return np.eye(3)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(top))
        plane, _ = pc.segment_plane(distance_threshold=0.001, ransac_n=3, num_iterations=100,
                                    probability=0.9999)
        n = np.asarray(plane[:3], dtype=np.float64)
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

    def _fit_prism(self, name, model, h, origin, R_wc, camera, b_dirs, all_dirs, pts_world, m, d, raw_crop,
                   occluders, offset, coarse_limit: float | None = None) -> dict | None:
        """Fit centre (x, y) and yaw of ``model`` with its top face at height ``h``.

        Returns a dict with ``x`` (x, y, yaw), ``score`` (mean soft-L1 cost, comparable across
        shapes), ``rms`` (m) and ``coarse`` (best cost of the yaw starts), or None when the
        geometry does not apply. With ``coarse_limit``, a model whose best start already costs
        more is not refined (``x`` is None): the other ring shape explains the mask far better.
        """
        from scipy.optimize import least_squares
        import cv2

        cfg, fc = self.config, self.config.fit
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
        top_pts = pts_world[np.abs(pts_world[:, 2] - h) <= cfg.top_band] if len(pts_world) else pts_world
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
        dirs_crop = _rays_world(camera, R_wc, np.stack([uu.ravel() + x0, vv.ravel() + y0], axis=1))
        dz = dirs_crop[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z_plane = np.where(dz < -1e-9, (h - origin[2]) / dz, np.inf).reshape(ch, cw)  # camera z of the plane
        seen |= (raw_crop > 0) & (raw_crop < z_plane - fc.occluder_margin)
        dt = cv2.distanceTransform((~seen).view(np.uint8), cv2.DIST_L2, 5).astype(np.float64)
        samples = self._samples[name]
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
            cs, sn = math.cos(yaw), math.sin(yaw)
            rot = samples @ np.array([[cs, sn], [-sn, cs]])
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
            sd = _sd_shape_yaws(hits_flat, centre0, yaws, model.sides, model.outer_circumradius)
            contain = np.maximum(sd.reshape(len(yaws), nb, nk).min(axis=2), 0.0)
            cs, sn = np.cos(yaws), np.sin(yaws)
            rot = np.stack([samples[:, 0] * cs[:, None] - samples[:, 1] * sn[:, None],
                            samples[:, 0] * sn[:, None] + samples[:, 1] * cs[:, None]], axis=-1)  # (K, S, 2)
            pw = np.concatenate([(rot + centre0).reshape(-1, 2), np.full((rot.shape[0] * rot.shape[1], 1), h)], 1)
            uv = camera.project(pw @ R_cw.T + t_cw)
            cover = _bilinear(dt, uv[:, 0] - x0, uv[:, 1] - y0)[0].reshape(len(yaws), -1) * w_cov
            parts = [contain, cover]
            if len(top_xy):
                st = _sd_shape_yaws(top_xy, centre0, yaws, model.sides, model.outer_circumradius)
                if model.inner_circumradius > 0:
                    st = np.maximum(st, -_sd_shape_yaws(top_xy, centre0, yaws, model.sides,
                                                        model.inner_circumradius))
                parts.append(np.maximum(st, 0.0) * w_top)
            return score(np.concatenate(parts, axis=1))

        if circle:
            starts = [np.array(centre0)]
            coarse = score(evaluate(starts[0])[0])
        else:
            period = 2 * math.pi / model.sides
            yaws = np.arange(fc.yaw_starts) * period / fc.yaw_starts
            costs = coarse_costs(yaws)
            starts = [np.array([*centre0, yaws[int(np.argmin(costs))]])]
            coarse = float(costs.min())
        if coarse_limit is not None and coarse > coarse_limit:
            return {"coarse": coarse, "x": None}
        best = None
        for p0 in starts:
            scale = np.array([0.001, 0.001, 0.05])[:n_par]
            # tolerances: 1e-4 relative on x is ~10 um at board scale, far below the 0.3 mm pixel
            # (measured against 1e-5: positions moved <= 0.04 mm, median 0; 1.2x faster)
            sol = least_squares(lambda q: evaluate(q)[0], p0, jac=lambda q: evaluate(q)[1], loss="soft_l1",
                                f_scale=fc.robust_scale, x_scale=scale, max_nfev=fc.max_evaluations,
                                ftol=1e-4, xtol=1e-4, gtol=1e-6)
            r = evaluate(sol.x)[0]
            sc = score(r)
            if best is None or sc < best["score"]:
                best = {"x": sol.x if not circle else np.array([*sol.x, 0.0]), "score": sc,
                        "rms": float(np.sqrt(np.mean(r ** 2))), "coarse": coarse}
        return best

    # ------------------------------------------------------------------ tools
    def _estimate_tool(self, mask, depth, camera, T, meta) -> ObjectPose:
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
        if elong < 3.0:
            return _invalid("tool", f"tool points are not elongated (axis ratio {elong:.1f} < 3): no shaft axis",
                            point_count=len(pts), **meta)
        # Visible surface points sit on the camera side of the shaft: their mean is 2r/pi off
        # the axis (mean of a half circle), so move the line away from the camera by that much.
        view = mean - T[:3, 3]
        view -= axis * (view @ axis)
        view /= max(np.linalg.norm(view), 1e-12)
        line = mean + view * (2 * tc.shaft_radius / math.pi)
        s = (pts - line) @ axis
        s_min = float(np.percentile(s, 1))
        tip = line + s_min * axis
        pivot = tip + tc.jaw_length * axis
        perp = pts - line - np.outer(s, axis)
        resid = float(np.sqrt(np.mean(np.maximum(np.linalg.norm(perp, axis=1) - tc.shaft_radius, 0) ** 2)))
        x = np.cross([0.0, 0.0, 1.0], axis)
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
        R = np.stack([x, np.cross(axis, x), axis], axis=1)
        conf = (1 - math.exp(-len(pts) / c.pixels_scale)) * math.exp(-(resid / c.residual_scale) ** 2)
        reason = ""
        if tip[2] < self.config.board_z + tc.submerged_below:
            conf *= c.submerged_factor
        return ObjectPose(category="tool", valid=True, reason=reason, position=pivot, rotation=R,
                          symmetry=0, confidence=float(np.clip(conf, 0, 1)), point_count=len(pts),
                          residual=resid, tip=tip, **meta)


# ---------------------------------------------------------------------------- the store
