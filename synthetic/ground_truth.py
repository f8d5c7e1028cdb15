"""Exact per-frame ground truth from the scene state and its rendered layers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.transforms import invert
from synthetic.blood import surface_height_at
from synthetic.config import CATEGORIES
from synthetic.mjcf import PEG_SHAPES
from synthetic.peg_scene import PegBoardScene
from synthetic.render import RenderLayers


@dataclass
class InstanceTruth:
    """One object in one frame.

    Attributes:
        instance_id: stable id of the object slot (1-based; the MOT track id).
        category: "peg", "pole" or "tool".
        visible_mask, amodal_mask: bool (H, W); visible = first surface along the ray (the
            liquid and clots occlude), amodal = the whole silhouette with no occluder.
        T_world_obj, T_cam_obj: float64 (4, 4); object frames: peg and pole at their centre
            with z along the axis, tool at the jaw pivot with z up the shaft.
        submerged_fraction: share of the object's height below the local liquid surface.
        symmetry: rotational symmetry order about the object z (0 = continuous).
        shape: "tri"/"hex" for pegs, "" otherwise.
    """

    instance_id: int
    category: str
    name: str
    visible_mask: np.ndarray
    amodal_mask: np.ndarray
    T_world_obj: np.ndarray
    T_cam_obj: np.ndarray
    submerged_fraction: float
    symmetry: int
    shape: str

    visible_pixels: int = 0
    amodal_pixels: int = 0

    def __post_init__(self) -> None:
        self.visible_pixels = int(np.count_nonzero(self.visible_mask))
        self.amodal_pixels = int(np.count_nonzero(self.amodal_mask))

    @property
    def category_index(self) -> int:
        return CATEGORIES.index(self.category)

    @property
    def visible_fraction(self) -> float:
        a = self.amodal_pixels
        return float(min(1.0, self.visible_pixels / a)) if a else 0.0


def mask_box(mask: np.ndarray) -> list[float]:
    """COCO box [x, y, w, h] in pixels of a bool mask (pixel edges; [0, 0, 0, 0] if empty)."""
    ys = np.flatnonzero(mask.any(axis=1))
    xs = np.flatnonzero(mask.any(axis=0))
    if len(xs) == 0:
        return [0.0, 0.0, 0.0, 0.0]
    return [float(xs[0]), float(ys[0]), float(xs[-1] - xs[0] + 1), float(ys[-1] - ys[0] + 1)]


def annotate(scene: PegBoardScene, layers: RenderLayers) -> list[InstanceTruth]:
    """Ground truth of every present object in the scene's current state (visible or not)."""
    state = scene.state
    T_cam_world = invert(state.T_world_cam)
    half = np.array(scene.config.board.size) / 2
    # Fortran order, so masks compared out of it are ready for pycocotools' RLE encoder
    labels = np.asfortranarray(layers.labels)
    empty = np.zeros(labels.shape, dtype=bool, order="F")
    out = []
    for spec in scene.instances:
        if not scene.instance_present(spec):
            continue
        T_world_obj = scene.instance_pose(spec)
        corners = scene.instance_box_corners(spec)
        zmin, zmax = corners[:, 2].min(), corners[:, 2].max()
        surface = float(surface_height_at(state.blood, half, T_world_obj[:2, 3][None])[0])
        submerged = float(np.clip((surface - zmin) / max(zmax - zmin, 1e-9), 0.0, 1.0))
        shape = ""
        if spec.category == "peg":
            shape = PEG_SHAPES[state.pegs[spec.instance_id - 1].shape]
        symmetry = {"tri": 3, "hex": 6}.get(shape, spec.symmetry)
        out.append(InstanceTruth(
            instance_id=spec.instance_id, category=spec.category, name=spec.name,
            visible_mask=labels == spec.instance_id,
            amodal_mask=layers.amodal.get(spec.instance_id, empty),
            T_world_obj=T_world_obj, T_cam_obj=T_cam_world @ T_world_obj,
            submerged_fraction=submerged, symmetry=symmetry, shape=shape))
    return out
