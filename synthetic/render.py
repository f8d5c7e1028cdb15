"""Offscreen rendering of a scene (:class:`PegBoardScene`, :class:`SkinScene`) into named layers.

Passes per frame: one lit RGB pass (liquid transparent); one segmentation pass with the liquid
drawn opaque, whose depth buffer is what a depth sensor sees (the surface, not the submerged
object); and a few segmentation passes for amodal masks, each holding a "layer" of instances
whose projected boxes do not overlap, with the liquid and everything else hidden.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from common.mask_boxes import label_boxes, masks_in_boxes
from synthetic import mjcf
from synthetic.gl import load_mujoco, make_gl_context
from synthetic.peg_scene import SHAFT, PegBoardScene


@dataclass
class RenderLayers:
    """Rendered layers of one frame.

    Attributes:
        rgb: uint8 (H, W, 3).
        depth: float32 (H, W) metres along the optical axis, noise-free, liquid surface
            included; 0 where nothing was hit.
        labels: int32 (H, W): instance id (>= 1), peg_scene.LIQUID, peg_scene.CLOT,
            peg_scene.SHAFT (a tool's shaft), or 0.
        amodal: dict instance id -> bool (H, W) full silhouette ignoring every occluder
            (Fortran order).
        amodal_boxes: dict instance id -> the tight (rows, columns) slices of its amodal mask
            (absent when the mask is empty).
    """

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    amodal: dict[int, np.ndarray]
    amodal_boxes: dict[int, tuple[slice, slice]] = field(default_factory=dict)


class SceneRenderer:
    """Owns the GL context of one scene; create one per process."""

    def __init__(self, scene: PegBoardScene) -> None:
        mj = load_mujoco()
        self._mj = mj
        self.scene = scene
        m = scene.model
        self.width, self.height = scene.width, scene.height
        self._gl = make_gl_context(self.width, self.height)
        self._ctx = mj.MjrContext(m, mj.mjtFontScale.mjFONTSCALE_150)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        self._ctx.readDepthMap = mj.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scn = mj.MjvScene(m, maxgeom=500)
        self._cam = mj.MjvCamera()
        self._cam.type = mj.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = 0
        if m.ngeom >= 255:
            raise ValueError(f"the scene has {m.ngeom} geoms; segmentation decoding assumes fewer than 255")
        if scene.geom_label.min() < SHAFT or scene.geom_label.max() - SHAFT > 255:
            raise ValueError("instance ids and label codes must fit 8 bits for the label decoder")
        self._opt = mj.MjvOption()
        self._rect = mj.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), np.uint8)
        self._zbuf = np.empty((self.height, self.width), np.float32)
        near = m.vis.map.znear * m.stat.extent
        far = m.vis.map.zfar * m.stat.extent
        # reversed-Z perspective: metric depth = d / (buffer + c)
        c = -(far + near) / (far - near)
        d = -(2.0 * far * near) / (far - near)
        self._zc, self._zd = -0.5 * c - 0.5, -0.5 * d

    def rebind(self, scene) -> None:
        """Draw ``scene`` from now on, keeping this GL context (the skin scene compiles a model
        per unit of work; its assets are the same every time, so the uploaded context serves
        them all, bit-identical to a fresh one, while making one costs ~70 ms a frame)."""
        old, new = self.scene.model, scene.model
        same = (old.ntex == new.ntex and old.nmesh == new.nmesh and old.nhfield == new.nhfield
                and np.array_equal(old.tex_width, new.tex_width) and np.array_equal(old.tex_height, new.tex_height)
                and (scene.width, scene.height) == (self.width, self.height))
        if not same:
            raise ValueError("rebind needs a scene with the same textures, meshes, height fields and image size")
        self.scene = scene
        self._scn = self._mj.MjvScene(new, maxgeom=500)

    def close(self) -> None:
        if self._ctx is not None:
            self._gl.make_current()
            self._ctx.free()
            self._gl.free()
            self._ctx = None

    def __enter__(self) -> "SceneRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ passes
    def _update(self, groups: tuple[int, ...]) -> None:
        mj = self._mj
        self._opt.geomgroup[:] = 0
        self._opt.flexgroup[:] = 0
        for g in groups:
            self._opt.geomgroup[g] = 1
            self._opt.flexgroup[g] = 1
        mj.mjv_updateScene(self.scene.model, self.scene.data, self._opt, None, self._cam,
                           mj.mjtCatBit.mjCAT_ALL, self._scn)

    def _draw(self, segment: bool, want_depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        mj = self._mj
        flags = self._scn.flags
        flags[mj.mjtRndFlag.mjRND_SEGMENT] = segment
        flags[mj.mjtRndFlag.mjRND_IDCOLOR] = segment
        flags[mj.mjtRndFlag.mjRND_SHADOW] = (not segment) and self.scene.config.render.shadows
        mj.mjr_render(self._rect, self._scn, self._ctx)
        mj.mjr_readPixels(self._rgb, self._zbuf if want_depth else None, self._rect, self._ctx)
        rgb = np.flipud(self._rgb).copy()  # GL rows run bottom-up
        if not want_depth:
            return rgb, None
        z = np.flipud(self._zbuf).astype(np.float64)
        depth = self._zd / (z + self._zc)
        far = self.scene.model.vis.map.zfar * self.scene.model.stat.extent
        depth[(z <= 0) | (depth >= 0.999 * far)] = 0.0
        return rgb, depth.astype(np.float32)

    def _label_lut(self) -> np.ndarray:
        """int32 (256,): the red channel of the last ID-colour pass -> geom-derived label
        (scene.geom_label values). MuJoCo writes segid + 1 as a 24-bit colour; the scene has
        fewer than 255 geoms (checked at start-up), so the red channel alone holds it."""
        lut = np.zeros(256, dtype=np.int32)  # segid 0 is the background
        geom_type, flex_type = int(self._mj.mjtObj.mjOBJ_GEOM), int(self._mj.mjtObj.mjOBJ_FLEX)
        for k in range(self._scn.ngeom):
            g = self._scn.geoms[k]
            if g.segid >= 0 and g.objtype == geom_type:
                lut[g.segid + 1] = self.scene.geom_label[g.objid]
            elif g.segid >= 0 and g.objtype == flex_type:
                lut[g.segid + 1] = self.scene.flex_label[g.objid]
        return lut

    def _segment_labels(self, rgb: np.ndarray) -> np.ndarray:
        """Decode an ID-colour image into int32 (H, W) labels (scene.geom_label values).

        Through OpenCV's 8-bit table lookup with the labels offset by 3 (SHAFT, the lowest
        code, becomes 0): ~10x faster than numpy's fancy indexing with an int32 table."""
        codes = self._label_lut() - SHAFT
        return cv2.LUT(np.ascontiguousarray(rgb[..., 0]), codes.astype(np.uint8)).astype(np.int32) + SHAFT

    def _instance_labels(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 (H, W) instance ids (0 elsewhere) of an ID-colour pass that draws instances only."""
        ids = np.clip(self._label_lut(), 0, 255).astype(np.uint8)
        return cv2.LUT(np.ascontiguousarray(rgb[..., 0]), ids)

    def upload_dynamic_assets(self) -> None:
        """Send the meshes and textures that change every frame (the peg scene's liquid, the skin
        scene's painted sheet) to the GPU."""
        mj = self._mj
        self._gl.make_current()
        meshes, textures = self.scene.dynamic_assets()
        for k in meshes:
            mj.mjr_uploadMesh(self.scene.model, self._ctx, k)
        for t in textures:
            mj.mjr_uploadTexture(self.scene.model, self._ctx, t)

    def render(self, *, amodal: bool = True, liquid: bool = True) -> RenderLayers:
        """Render the scene's current state (call ``scene.apply`` first).

        ``liquid=False`` leaves out the blood and clots (ground-truth geometry, tests).
        """
        self._gl.make_current()
        self.upload_dynamic_assets()
        self._update((mjcf.GROUP_SCENE, mjcf.GROUP_BLOOD) if liquid else (mjcf.GROUP_SCENE,))
        rgb, _ = self._draw(segment=False, want_depth=False)
        ids, depth = self._draw(segment=True, want_depth=True)
        labels = self._segment_labels(ids)
        masks, boxes = self._amodal_masks() if amodal else ({}, {})
        return RenderLayers(rgb=rgb, depth=depth, labels=labels, amodal=masks, amodal_boxes=boxes)

    # ------------------------------------------------------------------ amodal masks
    def project_footprints(self) -> dict[int, list[np.ndarray]]:
        """Per present instance, the convex pixel polygons (K, 2) float32 of its geoms' boxes.

        Each geom's oriented bounding box is projected and hulled, which is conservative (the
        geom lies inside) yet tight for thin shapes like a tool shaft seen diagonally.
        """
        scene = self.scene
        T = scene.state.T_world_cam
        cam = scene.camera_model(scene.state.fovy_deg)
        full = np.array([[0, 0], [self.width, 0], [self.width, self.height], [0, self.height]], np.float32)
        out: dict[int, list[np.ndarray]] = {}
        for spec in scene.instances:
            corners = scene.instance_box_corners(spec)
            if len(corners) == 0:
                continue
            polys = []
            for box in corners.reshape(-1, 8, 3):
                pc = (box - T[:3, 3]) @ T[:3, :3]
                if np.any(pc[:, 2] <= 1e-3):   # reaches behind the camera: take the whole image
                    polys.append(full)
                    continue
                hull = cv2.convexHull(cam.project(pc).astype(np.float32))
                polys.append(hull.reshape(-1, 2))
            out[spec.instance_id] = polys
        return out

    @staticmethod
    def _overlap(a: list[tuple[np.ndarray, tuple]], b: list[tuple[np.ndarray, tuple]]) -> bool:
        """Whether any polygon of ``a`` intersects (or contains) any polygon of ``b``; each
        polygon comes with its (xmin, xmax, ymin, ymax), which rules most pairs out cheaply.

        No margin is needed: GL fills a pixel only if its centre lies inside a triangle, so
        disjoint polygons never cover one pixel.
        """
        for pa, (ax0, ax1, ay0, ay1) in a:
            for pb, (bx0, bx1, by0, by1) in b:
                if ax0 > bx1 or bx0 > ax1 or ay0 > by1 or by0 > ay1:
                    continue
                area, _ = cv2.intersectConvexConvex(pa, pb)
                if area > 0:
                    return True
        return False

    def _amodal_masks(self) -> tuple[dict[int, np.ndarray], dict[int, tuple[slice, slice]]]:
        """Amodal masks (Fortran-ordered bool (H, W)) and their tight boxes, per instance in view."""
        scene, m = self.scene, self.scene.model
        feet = {iid: [(p, (p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max())) for p in polys]
                for iid, polys in self.project_footprints().items()}
        # keep only instances that reach into the image
        feet = {k: f for k, f in feet.items()
                if any(x1 >= 0 and y1 >= 0 and x0 < self.width and y0 < self.height for _, (x0, x1, y0, y1) in f)}
        # greedy layering: an instance joins the first layer none of whose members it overlaps;
        # instances of one layer can then share a pass without hiding each other
        layers: list[list[int]] = []
        for iid, f in feet.items():
            for layer in layers:
                if not any(self._overlap(f, feet[o]) for o in layer):
                    layer.append(iid)
                    break
            else:
                layers.append([iid])
        saved, saved_flex = m.geom_group.copy(), m.flex_group.copy()
        masks: dict[int, np.ndarray] = {}
        boxes: dict[int, tuple[slice, slice]] = {}
        try:
            spec_of = {s.instance_id: s for s in scene.instances}
            for layer in layers:
                m.geom_group[:] = mjcf.GROUP_HIDDEN
                m.flex_group[:] = mjcf.GROUP_HIDDEN
                for iid in layer:
                    for g in spec_of[iid].geom_ids:
                        if saved[g] == mjcf.GROUP_SCENE:
                            m.geom_group[g] = mjcf.GROUP_LAYER
                    for f in spec_of[iid].flex_ids:
                        if saved_flex[f] == mjcf.GROUP_SCENE:
                            m.flex_group[f] = mjcf.GROUP_LAYER
                self._update((mjcf.GROUP_LAYER,))
                ids, _ = self._draw(segment=True, want_depth=False)
                labels = self._instance_labels(ids)
                # one pass finds every member's box; each mask is compared only inside its own
                found = label_boxes(labels)
                masks.update(masks_in_boxes(labels, layer, found))
                boxes.update({iid: found[iid] for iid in layer if iid in found})
        finally:
            m.geom_group[:] = saved
            m.flex_group[:] = saved_flex
        return masks, boxes
