"""Exact per-frame ground truth of the burned-skin scene.

Beyond the masks and poses every scene gives, a burn carries its area, 3D centroid and boundary
(the outline's vertices in order, the cut path) and whether each boundary joint still holds;
the skin carries the deformation field (every vertex of every piece, world metres).
"""

from __future__ import annotations

import numpy as np

from calibration.transforms import invert
from common.mask_boxes import label_boxes, masks_in_boxes
from synthetic.ground_truth import InstanceTruth
from synthetic.render import RenderLayers
from synthetic.skin_scene import SkinScene


def _r(a: np.ndarray) -> list:
    return np.round(np.asarray(a, float), 6).tolist()


def annotate_skin(scene: SkinScene, layers: RenderLayers) -> list[InstanceTruth]:
    """Ground truth of every present object in the skin scene's current state."""
    T_cam_world = invert(scene.state.T_world_cam)
    labels = layers.labels
    empty = np.zeros(labels.shape, dtype=bool, order="F")
    present = [spec for spec in scene.instances if scene.instance_present(spec)]
    boxes = label_boxes(labels)
    visible = masks_in_boxes(labels, [spec.instance_id for spec in present], boxes)
    out = []
    for spec in present:
        T_world_obj = scene.instance_pose(spec)
        extra: dict = {}
        if spec.category == "burn":
            k = int(spec.name.removeprefix("burn"))
            g = scene.burn_geometry(k)
            extra = {"area_m2": round(g["area_m2"], 9), "centroid": _r(g["centroid"]),
                     "boundary": _r(g["boundary"]), "attached": scene.attached(k).astype(int).tolist()}
        elif spec.category == "skin":
            extra = {"vertices": [_r(scene.piece_vertices(p)) for p in range(len(scene.mesh.pieces))]}
        out.append(InstanceTruth(
            instance_id=spec.instance_id, category=spec.category, name=spec.name,
            visible_mask=visible[spec.instance_id], visible_box=boxes.get(spec.instance_id),
            amodal_mask=layers.amodal.get(spec.instance_id, empty),
            amodal_box=layers.amodal_boxes.get(spec.instance_id),
            T_world_obj=T_world_obj, T_cam_obj=T_cam_world @ T_world_obj,
            submerged_fraction=0.0, symmetry=spec.symmetry, shape="", extra=extra))
    return out
