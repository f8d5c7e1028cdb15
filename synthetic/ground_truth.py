"""Exact per-frame ground truth from the scene state and its rendered layers."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibration.transforms import invert
from common.mask_boxes import label_boxes, masks_in_boxes
from synthetic.blood import surface_height_at
from common.classes import ALL_CATEGORIES
from synthetic.mjcf import PEG_SHAPES
from synthetic.peg_scene import PegBoardScene
from synthetic.render import RenderLayers


@dataclass
class InstanceTruth:
    """One object in one frame.

    Attributes:
        instance_id: stable id of the object slot (1-based; the MOT track id).
        category: a name of ``common.classes.ALL_CATEGORIES``.
        visible_mask, amodal_mask: bool (H, W); visible = first surface along the ray (the
            liquid and clots occlude), amodal = the whole silhouette with no occluder.
        T_world_obj, T_cam_obj: float64 (4, 4); object frames: peg and pole at their centre
            with z along the axis, tool at the jaw pivot with z up the shaft.
        submerged_fraction: share of the object's height below the local liquid surface.
        symmetry: rotational symmetry order about the object z (0 = continuous).
        shape: "tri"/"hex" for pegs, "" otherwise.
        visible_box, amodal_box: the masks' tight boxes, (rows, columns) slices; None for an
            empty mask (scanning a small box instead of the whole image is what makes the
            counts, COCO boxes and RLE cheap).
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

    visible_box: tuple[slice, slice] | None
    amodal_box: tuple[slice, slice] | None

    visible_pixels: int = 0
    amodal_pixels: int = 0
    extra: dict = field(default_factory=dict)   # scene-specific truth for poses/ (a burn's boundary)

    def __post_init__(self) -> None:
        self.visible_pixels = _count(self.visible_mask, self.visible_box)
        self.amodal_pixels = _count(self.amodal_mask, self.amodal_box)

    @property
    def category_index(self) -> int:
        """The global class id (YOLO class; COCO category_id - 1), the same in every task."""
        return ALL_CATEGORIES.index(self.category)

    @property
    def visible_fraction(self) -> float:
        a = self.amodal_pixels
        return float(min(1.0, self.visible_pixels / a)) if a else 0.0


def _count(mask: np.ndarray, box: tuple[slice, slice] | None) -> int:
    return 0 if box is None else int(np.count_nonzero(mask[box]))


def annotate_instances(scene, layers: RenderLayers, describe) -> list[InstanceTruth]:
    """Ground truth of every present object of ``scene`` (any scene: peg board or skin) in its
    current state, visible or not: masks and boxes from ``layers``, poses from the scene, and
    the scene-specific fields from ``describe(spec, T_world_obj)``, a dict of
    ``submerged_fraction``, ``symmetry``, ``shape`` and optionally ``extra``."""
    T_cam_world = invert(scene.state.T_world_cam)
    labels = layers.labels
    empty = np.zeros(labels.shape, dtype=bool, order="F")
    present = [spec for spec in scene.instances if scene.instance_present(spec)]
    boxes = label_boxes(labels)
    visible = masks_in_boxes(labels, [spec.instance_id for spec in present], boxes)
    out = []
    for spec in present:
        T_world_obj = scene.instance_pose(spec)
        out.append(InstanceTruth(
            instance_id=spec.instance_id, category=spec.category, name=spec.name,
            visible_mask=visible[spec.instance_id], visible_box=boxes.get(spec.instance_id),
            amodal_mask=layers.amodal.get(spec.instance_id, empty),
            amodal_box=layers.amodal_boxes.get(spec.instance_id),
            T_world_obj=T_world_obj, T_cam_obj=T_cam_world @ T_world_obj, **describe(spec, T_world_obj)))
    return out


def annotate(scene: PegBoardScene, layers: RenderLayers) -> list[InstanceTruth]:
    """Ground truth of every present object in the peg scene's current state (visible or not)."""
    state = scene.state
    half = np.array(scene.config.board.size) / 2

    def describe(spec, T_world_obj: np.ndarray) -> dict:
        corners = scene.instance_box_corners(spec)
        zmin, zmax = corners[:, 2].min(), corners[:, 2].max()
        surface = float(surface_height_at(state.blood, half, T_world_obj[:2, 3][None])[0])
        submerged = float(np.clip((surface - zmin) / max(zmax - zmin, 1e-9), 0.0, 1.0))
        shape = ""
        if spec.category == "peg":
            shape = PEG_SHAPES[state.pegs[spec.instance_id - 1].shape]
        return {"submerged_fraction": submerged, "symmetry": {"tri": 3, "hex": 6}.get(shape, spec.symmetry),
                "shape": shape}

    return annotate_instances(scene, layers, describe)
