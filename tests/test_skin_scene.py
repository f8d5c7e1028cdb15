"""The burned-skin generator: mesh pieces, the flex scene, its ground truth and sequences."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from common.classes import ALL_CATEGORIES
from synthetic.skin_config import SkinConfig
from synthetic.skin_mesh import build_sheet, edge_vertices, piece_area_centroid, sample_burns

ROOT = Path(__file__).resolve().parents[1]
SIZE = (128, 96)


@pytest.fixture(scope="module")
def skin_frames(tmp_path_factory) -> Path:
    from synthetic.generate import GenerateRequest, generate

    out = tmp_path_factory.mktemp("skin") / "frames"
    generate(GenerateRequest(out=out, frames=5, seed=11, size=SIZE, progress=False, preview=True,
                             task="skin", config=SkinConfig(), turbulence=(0.5, 0.5)))
    return out


@pytest.fixture(scope="module")
def skin_sequence(tmp_path_factory) -> Path:
    from synthetic.generate import GenerateRequest, generate

    out = tmp_path_factory.mktemp("skin") / "seq"
    generate(GenerateRequest(out=out, frames=30, seed=4, size=SIZE, progress=False, sequence=True,
                             task="skin", config=SkinConfig(), split="test"))
    return out


def _poses(root: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((root / "poses").glob("*/*.json"))]


def test_sheet_pieces_partition_the_sheet_and_joints_coincide():
    cfg = SkinConfig()
    for seed in range(5):
        rng = np.random.default_rng(seed)
        burns = sample_burns(rng, cfg.sheet.size, 3, cfg.burns.radius, cfg.burns.corners, cfg.burns.margin)
        mesh = build_sheet(cfg.sheet.size, burns, cfg.sheet.mesh_spacing)
        areas = [piece_area_centroid(p.rest, p.triangles)[0] for p in mesh.pieces]
        assert sum(areas) == pytest.approx(cfg.sheet.size[0] * cfg.sheet.size[1], rel=1e-9)
        skin = mesh.pieces[0]
        for k, (burn, joints) in enumerate(zip(mesh.burns, mesh.joints)):
            piece = mesh.pieces[1 + k]
            # each joint ties two vertices that sit at the same rest point
            assert np.allclose(piece.rest[joints[:, 0]], skin.rest[joints[:, 1]])
            assert len(joints) >= cfg.burns.corners * 0.75
            # the burn piece covers the burn's outline polygon (shoelace area) to within a few %
            x, y = burn.outline[:, 0], burn.outline[:, 1]
            polygon = 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
            assert areas[1 + k] == pytest.approx(polygon, rel=0.08)
            # the boundary runs once around the burn, in order of angle
            d = piece.rest[piece.boundary, :2] - burn.centre
            assert np.all(np.diff(np.arctan2(d[:, 1], d[:, 0])) > 0)
        assert len(edge_vertices(skin, cfg.sheet.size)) > 20


def test_burns_that_cannot_fit_are_a_clear_error(tmp_path):
    from synthetic.generate import GenerateError, GenerateRequest, generate
    from synthetic.skin_config import BurnConfig

    big = SkinConfig(burns=BurnConfig(radius=(0.03, 0.04)))
    with pytest.raises(GenerateError, match="cannot place 3 burns"):
        generate(GenerateRequest(out=tmp_path / "x", frames=1, task="skin", config=big, progress=False))
    with pytest.raises(GenerateError, match="needs a SkinConfig"):
        generate(GenerateRequest(out=tmp_path / "x", frames=1, task="skin", progress=False))
    assert not (tmp_path / "x").exists()


def test_skin_yaml_holds_the_defaults():
    from common.config import ConfigError, load_yaml

    assert load_yaml(SkinConfig, ROOT / "synthetic" / "skin.yaml") == SkinConfig()
    from synthetic.skin_config import BurnConfig

    with pytest.raises(ConfigError, match="burns.count must be 3"):
        SkinConfig(burns=BurnConfig(count=2))


def test_frames_have_global_classes_and_masks_that_decode(skin_frames):
    meta = json.loads((skin_frames / "meta.json").read_text())
    assert meta["task"] == "skin" and meta["blood"] == [0.5, 0.5]
    assert list(meta["categories"].values()) == list(ALL_CATEGORIES)
    assert "nc: 5" in (skin_frames / "data.yaml").read_text()
    classes = set()
    for lab in (skin_frames / "labels").glob("*/*.txt"):
        classes |= {int(line.split()[0]) for line in lab.read_text().splitlines()}
    assert classes <= {2, 3, 4} and {3, 4} <= classes
    for split_file in (skin_frames / "annotations").glob("*.json"):
        coco = json.loads(split_file.read_text())
        assert [c["name"] for c in coco["categories"]] == list(ALL_CATEGORIES)
        for img in coco["images"]:
            ids = cv2.imread(str(skin_frames / img["file_name"].replace("images", "masks")), cv2.IMREAD_UNCHANGED)
            pose = json.loads((skin_frames / img["file_name"].replace("images", "poses").replace(".png", ".json")).read_text())
            for ann in (a for a in coco["annotations"] if a["image_id"] == img["id"]):
                visible = mask_utils.decode(ann["segmentation"]).astype(bool)
                assert np.array_equal(visible, ids == ann["instance_id"])
                amodal = mask_utils.decode(ann["amodal_segmentation"]).astype(bool)
                if ALL_CATEGORIES[ann["category_id"] - 1] == "burn":
                    assert (visible & ~amodal).sum() <= 0.02 * visible.sum() + 2
            burns = [o for o in pose["objects"] if o["category"] == "burn"]
            skin = next(o for o in pose["objects"] if o["category"] == "skin")
            assert len(skin["vertices"]) == 4
            for b in burns:
                boundary = np.array(b["boundary"])
                c = np.array(b["centroid"])
                assert np.all(c[:2] > boundary[:, :2].min(axis=0)) and np.all(c[:2] < boundary[:, :2].max(axis=0))
                assert np.allclose(np.array(b["T_world_obj"])[:3, 3], c, atol=1e-6)
                assert all(b["attached"])


def test_same_seed_same_bytes_whatever_the_worker_count(tmp_path):
    from synthetic.generate import GenerateRequest, generate

    for w in (1, 2):
        generate(GenerateRequest(out=tmp_path / f"w{w}", frames=3, seed=2, size=(64, 48), workers=w,
                                 progress=False, task="skin", config=SkinConfig()))
    files = sorted(p.relative_to(tmp_path / "w1") for p in (tmp_path / "w1").rglob("*") if p.is_file())
    for f in files:
        if f.name != "meta.json":
            assert (tmp_path / "w1" / f).read_bytes() == (tmp_path / "w2" / f).read_bytes(), f


def test_a_debridement_sequence_lifts_cuts_and_removes_one_burn(skin_sequence):
    poses = _poses(skin_sequence)
    assert len(poses) == 30
    burns = [{o["name"]: o for o in p["objects"] if o["category"] == "burn"} for p in poses]
    attached = {name: [sum(b[name]["attached"]) for b in burns] for name in burns[0]}
    cut = [n for n, a in attached.items() if a[-1] == 0]
    assert len(cut) == 1, attached                              # one burn cut free ...
    target = cut[0]
    a = attached[target]
    assert a[0] == len(burns[0][target]["attached"]) and all(x >= y for x, y in zip(a, a[1:]))  # ... joint by joint
    assert all(a[-1] == a[0] for n, a in attached.items() if n != target)
    c = np.array([b[target]["centroid"] for b in burns])
    assert c[:, 2].max() > 0.008                                # lifted
    assert np.linalg.norm(c[-1, :2] - c[0, :2]) > 0.015         # and carried away
    # the skin around the grasped burn is stretched up while the burn still holds
    skin_z = [max(max(v[2] for v in piece) for piece in next(o for o in p["objects"] if o["name"] == "skin")["vertices"][:1])
              for p in poses]
    assert max(skin_z) > 0.005 and skin_z[-1] < 0.004
    # MOT ground truth keeps one id per burn for the whole sequence
    gt = np.loadtxt(skin_sequence / "mot" / "seq0000" / "gt" / "gt.txt", delimiter=",")
    burn_ids = set(gt[gt[:, 7] == ALL_CATEGORIES.index("burn") + 1, 1].astype(int))
    assert burn_ids == {2, 3, 4}


def test_rebinding_the_renderer_draws_what_a_fresh_context_draws():
    from synthetic.render import SceneRenderer
    from synthetic.skin_randomization import sample_mesh, sample_skin_frame
    from synthetic.skin_scene import SkinScene

    cfg = SkinConfig()
    scenes = []
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        mesh = sample_mesh(rng, cfg)
        scene = SkinScene(cfg, mesh, 96, 72)
        scene.apply(sample_skin_frame(rng, cfg, mesh, 0.5))
        scenes.append(scene)
    with SceneRenderer(scenes[0]) as first:
        first.render()
        first.rebind(scenes[1])
        rebound = first.render()
    with SceneRenderer(scenes[1]) as fresh:
        own = fresh.render()
    assert np.array_equal(rebound.rgb, own.rgb) and np.array_equal(rebound.labels, own.labels)
    assert np.array_equal(rebound.depth, own.depth)
    assert rebound.amodal.keys() == own.amodal.keys()


def test_cli_generate_skin(tmp_path):
    env_cmd = [sys.executable, "-m", "pipeline.cli", "generate", "skin", "--frames", "2", "--size", "64x48",
               "--quiet", "--out", str(tmp_path / "d")]
    bad = subprocess.run([*env_cmd, "--blood", "1.5"], capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "--blood must lie in [0, 1]" in bad.stderr
    ok = subprocess.run(env_cmd, capture_output=True, text=True, cwd=ROOT)
    assert ok.returncode == 0, ok.stderr
    assert json.loads((tmp_path / "d" / "meta.json").read_text())["task"] == "skin"


def _camera_above_the_plane():
    """A 320x240 camera 0.3 m above the z = 0 plane looking down: (camera, T_world_cam, the
    world xy (240, 320, 2) m each pixel sees on the plane)."""
    from calibration.camera import PinholeCamera

    cam = PinholeCamera.from_fovy(42.0, 320, 240)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])        # looking down at the z = 0 plane from 0.3 m
    T[:3, 3] = (0.0, 0.0, 0.3)
    yy, xx = np.mgrid[0:240, 0:320]
    rays = cam.normalized_rays(np.stack([xx, yy], axis=-1).astype(float))
    world_xy = np.stack([rays[..., 0] * 0.3, -rays[..., 1] * 0.3], axis=-1)
    return cam, T, world_xy


def test_patch_geometry_of_a_disc_seen_from_above():
    from vision.burn_geometry import chamfer_distance, patch_geometry

    cam, T, world_xy = _camera_above_the_plane()
    centre, radius = np.array([0.01, -0.005]), 0.012
    mask = np.linalg.norm(world_xy - centre, axis=-1) < radius
    depth = np.full((240, 320), 0.3, np.float32)
    depth[::7, ::5] = 0.0                          # holes, as a stereo sensor leaves them
    g = patch_geometry(mask, depth, cam, T)
    assert g.valid and np.linalg.norm(g.centroid - [*centre, 0.0]) < 2e-4
    assert abs(g.normal @ [0, 0, 1]) > 0.999
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    truth = np.c_[centre + radius * np.c_[np.cos(ang), np.sin(ang)], np.zeros(64)]
    assert chamfer_distance(g.boundary, truth) < 5e-4
    assert chamfer_distance(truth, truth + [0.002, 0, 0]) == pytest.approx(0.002 * 2 / np.pi, rel=0.15)
    empty = patch_geometry(np.zeros_like(mask), depth, cam, T)
    assert not empty.valid and np.isnan(empty.centroid).all()


def test_an_outline_a_tool_hides_in_part_is_flagged_and_completed_from_the_last_whole_one():
    from vision.burn_geometry import OutlineMemory, chamfer_distance, patch_geometry

    cam, T, world_xy = _camera_above_the_plane()
    radius = 0.012
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)

    def view(centre, bar_x=None):
        """The disc's visible mask and the depth: a tool's bar 5 cm nearer hides x > bar_x."""
        mask = np.linalg.norm(world_xy - centre, axis=-1) < radius
        depth = np.full((240, 320), 0.3, np.float32)
        if bar_x is not None:
            bar = (world_xy[..., 0] > bar_x) & (world_xy[..., 0] < bar_x + 0.01)
            depth[bar] = 0.25
            mask &= ~bar
        truth = np.c_[centre + radius * np.c_[np.cos(ang), np.sin(ang)], np.zeros(64)]
        return patch_geometry(mask, depth, cam, T), truth

    memory = OutlineMemory()
    whole, truth0 = view(np.array([0.0, 0.0]))
    assert whole.whole and not whole.occluded.any()
    assert chamfer_distance(memory.complete(whole), truth0) < 8e-4      # whole: itself (a pixel is ~1 mm), remembered
    # next frame: the patch slid 2 mm and the bar hides its right third
    hidden, truth = view(np.array([0.002, 0.001]), bar_x=0.006)
    assert not hidden.whole
    on_bar = hidden.boundary[:, 0] > 0.0045           # the bar's edge (pixels are ~1 mm)
    assert hidden.occluded[on_bar].all()              # and only the disc's own outline near the bar's corners
    # (within the 8 px occluder radius, ~8 mm at this camera's ~1 mm pixels):
    assert (hidden.boundary[hidden.occluded & ~on_bar, 0] > 0.006 - 0.009).all()
    visible_only = chamfer_distance(hidden.boundary, truth)
    completed = chamfer_distance(memory.complete(hidden), truth)
    assert visible_only > 1.5e-3 and completed < 8e-4
    # nothing whole seen yet: the visible outline as it is
    assert chamfer_distance(OutlineMemory().complete(hidden), truth) == pytest.approx(visible_only)


def test_eval_burns_with_true_masks_on_visible_burns(skin_sequence):
    from evaluation.burn_metrics import evaluate_burns

    result = evaluate_burns(skin_sequence)
    seen = result.summary["groups"]["visible>=0.9"]
    assert seen["burns"] > 20
    # at 128 x 96 a pixel spans ~1.5 mm of skin (at 640 x 480 the medians are ~0.3 and ~0.6 mm)
    assert seen["centroid_error_mm"]["median"] < 1.0 and seen["chamfer_mm"]["median"] < 2.5


def test_eval_burns_sharpens_the_segmenters_masks_unless_told_not_to(skin_sequence, monkeypatch):
    """The --masks pred path: each predicted burn mask goes through the colour refinement
    (its quality: tests/test_mask_refine.py) before the match, and --no-refine skips it."""
    import evaluation.burn_metrics as bm
    from common.dataset_format import open_dataset
    from vision.detections import Detections

    ds = open_dataset(skin_sequence)
    frames = iter(ds.frames("test"))

    class TrueBurnMasks:                 # stand-in segmenter: the frame's true burn masks
        def predict(self, _rgb):
            f = next(frames)
            ids = f.instance_ids()
            burns = [o["instance_id"] for o in f.poses()["objects"] if o["category"] == "burn" and o["annotated"]]
            masks = np.array([ids == i for i in burns]).reshape(-1, *ids.shape)
            return Detections(boxes=np.zeros((len(burns), 4)), scores=np.ones(len(burns)),
                              classes=np.full(len(burns), 4), masks=masks)

    calls = []
    monkeypatch.setattr(bm, "refine_edge_by_colour", lambda rgb, m: calls.append(m.sum()) or m)
    result = bm.evaluate_burns(skin_sequence, masks="pred", segmenter=TrueBurnMasks(), max_frames=3)
    assert result.summary["refined"] and len(calls) == result.summary["groups"]["all"]["matched"] > 0
    frames, calls[:] = iter(ds.frames("test")), []
    result = bm.evaluate_burns(skin_sequence, masks="pred", segmenter=TrueBurnMasks(), max_frames=3, refine=False)
    assert not result.summary["refined"] and calls == []
    assert result.summary["groups"]["all"]["matched"] == result.summary["groups"]["all"]["burns"]


def test_cli_eval_pose_on_a_skin_dataset_measures_the_burns(skin_sequence, tmp_path, capsys):
    from pipeline.cli.main import main

    out = tmp_path / "pose.json"
    assert main(["eval", "pose", "--data", str(skin_sequence), "--max-frames", "4", "--json", str(out)]) == 0
    assert "burns:" in capsys.readouterr().out
    summary = json.loads(out.read_text())
    assert summary["frames"] == 4 and summary["groups"]["all"]["burns"] == 12
    assert main(["eval", "pose", "--data", str(skin_sequence), str(skin_sequence)]) == 2
    assert "one at a time" in capsys.readouterr().err


def test_eval_burns_refuses_a_peg_dataset(tiny_dataset):
    from evaluation.burn_metrics import evaluate_burns

    with pytest.raises(ValueError, match="not a skin dataset"):
        evaluate_burns(tiny_dataset)


def test_burn_tracking_eval_counts_no_switch_for_perfect_boxes(skin_sequence):
    """The tracking evaluation's plumbing (detector -> tracker -> MOT metrics per sequence),
    fed the true boxes: every burn keeps its identity. (The shipped detector's own figures
    come from `asap eval burns --track`, see docs/skin.md.)"""
    from common.dataset_format import open_dataset
    from evaluation.burn_metrics import evaluate_burn_tracking
    from vision.detections import Detections

    ds = open_dataset(skin_sequence)
    frames = [f for s, fs in sorted(ds.sequences("test").items()) for f in sorted(fs, key=lambda f: f.frame_in_sequence)]
    ann = ds.annotations_by_image("test")
    boxes = iter([[(x, y, x + w, y + h, 0.95, a["category_id"] - 1) for a in ann.get(f.image_id, [])
                   for x, y, w, h in [a["bbox"]]] for f in frames])

    class TrueBoxes:
        def predict(self, _rgb):
            rows = np.asarray(next(boxes), float).reshape(-1, 6)
            return Detections.from_rows(rows)

    result = evaluate_burn_tracking(skin_sequence, TrueBoxes())
    seq = result["per_sequence"][0]
    assert result["sequences"] == 1 and result["IDSW_total"] == seq["IDSW"]
    assert result["no_id_switch"] == int(seq["IDSW"] == 0)
    # true boxes: nothing missed or invented; the one burn carried away in this short (30-frame,
    # 2 s) sequence moves fast enough between frames that an IoU tracker may re-identify it once
    assert seq["FP"] == 0 and seq["FN"] == 0 and seq["IDSW"] <= 1 and seq["MOTA"] > 0.95


def test_shipped_models_are_picked_by_the_dataset_task(skin_frames, tiny_dataset):
    from common.classes import dataset_categories
    from vision.detect_run import source_task
    from vision.detector import default_weights, task_of_classes
    from vision.segmenter import default_segmenter_weights

    assert source_task(skin_frames) == "skin" and source_task(tiny_dataset) == "peg"
    assert default_weights("skin").name == "skin_detector.pt" and default_weights("peg").name == "detector.pt"
    assert default_segmenter_weights("skin").name == "skin_segmenter.pt"
    assert task_of_classes(dataset_categories("skin")) == "skin"
    assert task_of_classes(("peg", "pole", "tool")) == "peg" and task_of_classes(("skin", "burn")) is None
    with pytest.raises(ValueError, match="unknown task"):
        default_weights("suturing")


def test_fragment_suppression_keeps_the_whole_burn_and_other_classes():
    from vision.filters import suppress_fragments

    rows = np.array([[10, 10, 50, 50, 0.8, 4],      # a burn
                     [12, 30, 30, 48, 0.9, 4],      # a piece of it (a tool splits the burn): dropped
                     [60, 10, 90, 40, 0.7, 4],      # another burn, apart
                     [20, 20, 40, 40, 0.9, 2],      # a tool over the burn: another class, kept
                     [45, 10, 70, 40, 0.6, 4]])     # overlaps two burns a little: kept
    kept = suppress_fragments(rows, (4,))
    assert kept.tolist() == rows[[0, 2, 3, 4]].tolist()
    assert len(suppress_fragments(np.zeros((0, 6)), (4,))) == 0
