"""The rendered geometry agrees with the camera model: MuJoCo <-> OpenCV conventions."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.transforms import transform_points
from synthetic.config import GeneratorConfig
from synthetic.peg_scene import LIQUID
from synthetic.randomization import FRAME, sample_frame_state, unit_rng


@pytest.fixture(scope="module")
def world():
    from synthetic.peg_scene import PegBoardScene
    from synthetic.render import SceneRenderer

    cfg = GeneratorConfig()
    scene = PegBoardScene(cfg, 320, 240)
    renderer = SceneRenderer(scene)
    yield cfg, scene, renderer
    renderer.close()


def _frame(world, index, turbulence=0.5):
    cfg, scene, renderer = world
    state, _ = sample_frame_state(unit_rng(11, FRAME, index), cfg, turbulence, scene.pole_xy)
    scene.apply(state)
    return state


@pytest.mark.parametrize("index", [0, 1, 2])
def test_backprojected_pole_pixels_lie_on_the_poles(world, index):
    """Every pixel labelled as a pole back-projects onto that pole's cap or side (< 0.5 mm)."""
    cfg, scene, renderer = world
    state = _frame(world, index)
    layers = renderer.render(amodal=False, liquid=False)
    cam = scene.camera_model(state.fovy_deg)
    world_pts = transform_points(state.T_world_cam, cam.backproject_depth(layers.depth))
    b = cfg.board
    checked = 0
    for spec in scene.instances:
        if spec.category != "pole":
            continue
        mask = layers.labels == spec.instance_id
        if not mask.any():
            continue
        p = world_pts[mask]
        centre = scene.instance_pose(spec)[:3, 3]
        radial = np.hypot(p[:, 0] - centre[0], p[:, 1] - centre[1])
        on_cap = (np.abs(p[:, 2] - b.pole_height) < 5e-4) & (radial < b.pole_radius + 5e-4)
        on_side = np.abs(radial - b.pole_radius) < 5e-4
        assert np.all(on_cap | on_side), f"{spec.name}: {np.sum(~(on_cap | on_side))} pixels off the pole"
        checked += mask.sum()
    assert checked > 50


def test_projected_pole_top_lands_on_its_label(world):
    cfg, scene, renderer = world
    state = _frame(world, 4)
    layers = renderer.render(amodal=False, liquid=False)
    cam = scene.camera_model(state.fovy_deg)
    hits = 0
    for spec in scene.instances:
        if spec.category != "pole":
            continue
        top = scene.instance_pose(spec)[:3, 3] + [0, 0, cfg.board.pole_height / 2]
        u, v = cam.project(transform_points(np.linalg.inv(state.T_world_cam), top))
        iu, iv = int(round(u)), int(round(v))
        if 0 <= iu < 320 and 0 <= iv < 240:
            hits += layers.labels[iv, iu] == spec.instance_id or layers.labels[iv, iu] <= cfg.board.n_pegs
    assert hits >= 10


def test_liquid_shows_its_surface_in_depth(world):
    """Where the liquid covers an object the depth is the surface: nearer than the object."""
    cfg, scene, renderer = world
    state = _frame(world, 5, turbulence=0.0)
    wet = renderer.render(amodal=True, liquid=True)
    dry = renderer.render(amodal=False, liquid=False)
    covered = (wet.labels == LIQUID) & (dry.labels > 0)     # submerged parts of objects
    assert covered.sum() > 20
    assert np.all(wet.depth[covered] < dry.depth[covered])
    # calm liquid (turbulence 0): the surface is the plane z = level everywhere it is seen
    cam = scene.camera_model(state.fovy_deg)
    pts = transform_points(state.T_world_cam, cam.backproject_depth(wet.depth))[wet.labels == LIQUID]
    np.testing.assert_allclose(pts[:, 2], state.blood.level, atol=5e-4)
    # amodal masks contain the visible ones
    for spec in scene.instances:
        vis = wet.labels == spec.instance_id
        if vis.any():
            assert not np.any(vis & ~wet.amodal[spec.instance_id])


@pytest.mark.parametrize("index", [0, 3])
def test_layered_amodal_masks_and_boxed_ground_truth_match_the_whole_image_computation(world, index):
    """The amodal masks of a layered pass equal each instance rendered alone, and the ground
    truth computed inside each mask's box (counts, COCO boxes, RLE) equals the whole-image one."""
    from common.rle import encode_rle
    from synthetic import mjcf
    from synthetic.ground_truth import annotate

    cfg, scene, renderer = world
    _frame(world, index)
    layers = renderer.render()
    m = scene.model
    saved = m.geom_group.copy()
    alone = {}
    try:
        for spec in scene.instances:
            if spec.instance_id not in layers.amodal:
                continue
            m.geom_group[:] = mjcf.GROUP_HIDDEN
            for g in spec.geom_ids:
                if saved[g] == mjcf.GROUP_SCENE:
                    m.geom_group[g] = mjcf.GROUP_LAYER
            renderer._update((mjcf.GROUP_LAYER,))
            ids, _ = renderer._draw(segment=True, want_depth=False)
            alone[spec.instance_id] = renderer._segment_labels(ids) == spec.instance_id
    finally:
        m.geom_group[:] = saved
    assert len(alone) > 15
    for iid, mask in alone.items():
        assert np.array_equal(layers.amodal[iid], mask), f"instance {iid}"
    for t in annotate(scene, layers):
        for got, box, n in ((t.visible_mask, t.visible_box, t.visible_pixels), (t.amodal_mask, t.amodal_box, t.amodal_pixels)):
            assert n == int(got.sum())
            ys, xs = np.nonzero(got)
            if n:
                assert box == (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
                assert encode_rle(got, (box[1].start, box[1].stop)) == encode_rle(got)
            else:
                assert box is None
        assert np.array_equal(t.visible_mask, layers.labels == t.instance_id)


def test_turbulent_liquid_shows_its_wave_heights_in_depth(world):
    """The liquid's mesh is posed through MuJoCo's inertial frame: seen in depth, the turbulent
    surface lies at the heights the blood model gives (``surface_height_at``), within 0.5 mm."""
    from synthetic.blood import surface_height_at

    cfg, scene, renderer = world
    state = _frame(world, 6, turbulence=1.0)
    layers = renderer.render(amodal=False, liquid=True)
    cam = scene.camera_model(state.fovy_deg)
    pts = transform_points(state.T_world_cam, cam.backproject_depth(layers.depth))[layers.labels == LIQUID]
    assert len(pts) > 1000
    expected = surface_height_at(state.blood, np.array(cfg.board.size) / 2, pts[:, :2])
    assert np.ptp(expected) > 2e-3                          # waves of millimetres, not a plane
    np.testing.assert_allclose(pts[:, 2], expected, atol=5e-4)


def test_turbulent_liquid_is_shaded_smoothly_not_in_facets(world):
    """Per-vertex normals: with the liquid's texture made uniform, the lit surface varies
    smoothly (the height field drawn with one normal per triangle showed its grid as facets:
    mean |Laplacian| 18 grey levels over these frames, 5.5 with the mesh)."""
    import cv2

    cfg, scene, renderer = world
    m = scene.model
    lap = []
    for index in range(6):
        state = _frame(world, index, turbulence=1.0)
        t = scene.blood_texture
        adr, n = m.tex_adr[t], m.tex_width[t] * m.tex_height[t] * m.tex_nchannel[t]
        m.tex_data[adr:adr + n] = 200
        layers = renderer.render(amodal=False, liquid=True)
        grey = cv2.cvtColor(layers.rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
        liquid = cv2.erode((layers.labels == LIQUID).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        lap.append(np.abs(cv2.Laplacian(grey, cv2.CV_32F, ksize=1))[liquid].mean())
    assert state.blood.heights.std() > 5e-4
    assert np.mean(lap) < 9.0, lap
