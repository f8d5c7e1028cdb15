"""Exact per-frame ground truth of the burned-skin scene.

Beyond the masks and poses every scene gives, a burn carries its area, 3D centroid and boundary
(the outline's vertices in order, the cut path) and whether each boundary joint still holds;
the skin carries the deformation field (every vertex of every piece, world metres).
"""

from __future__ import annotations

import numpy as np

from synthetic.ground_truth import InstanceTruth, annotate_instances
from synthetic.render import RenderLayers
from synthetic.skin_scene import SkinScene


def _r(a: np.ndarray) -> list:
    return np.round(np.asarray(a, float), 6).tolist()


def annotate_skin(scene: SkinScene, layers: RenderLayers) -> list[InstanceTruth]:
    """Ground truth of every present object in the skin scene's current state."""

    def describe(spec, _T_world_obj: np.ndarray) -> dict:
        extra: dict = {}
        if spec.category == "burn":
            k = int(spec.name.removeprefix("burn"))
            g = scene.burn_geometry(k)
            extra = {"area_m2": round(g["area_m2"], 9), "centroid": _r(g["centroid"]),
                     "boundary": _r(g["boundary"]), "attached": scene.attached(k).astype(int).tolist()}
        elif spec.category == "skin":
            extra = {"vertices": [_r(scene.piece_vertices(p)) for p in range(len(scene.mesh.pieces))]}
        return {"submerged_fraction": 0.0, "symmetry": spec.symmetry, "shape": "", "extra": extra}

    return annotate_instances(scene, layers, describe)
