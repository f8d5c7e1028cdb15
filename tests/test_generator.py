"""synthetic/: the dataset a user gets from `asap generate peg`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils
from pycocotools.coco import COCO

from synthetic.generate import GenerateError, GenerateRequest, generate

from conftest import TINY

ROOT = Path(__file__).resolve().parents[1]


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_meta(tiny_dataset):
    meta = json.loads((tiny_dataset / "meta.json").read_text())
    assert meta["complete"] is True and meta["seed"] == 3 and meta["frames"] == 6
    assert meta["size"] == list(TINY)
    assert set(meta["versions"]) >= {"python", "numpy", "mujoco"}
    for split, info in meta["splits"].items():
        n = info["images"]
        for sub, ext in [("images", "png"), ("depth", "png"), ("depth_clean", "png"), ("masks", "png"),
                         ("labels", "txt"), ("poses", "json")]:
            assert len(list((tiny_dataset / sub / split).glob(f"*.{ext}"))) == n
        assert (tiny_dataset / "annotations" / f"{split}.json").exists()
    assert sum(i["images"] for i in meta["splits"].values()) == 6
    assert (tiny_dataset / "preview.png").exists()
    assert "path:" not in (tiny_dataset / "data.yaml").read_text()   # portable: relative to itself


def test_image_and_depth_formats(tiny_dataset):
    rgb = cv2.imread(str(next((tiny_dataset / "images").rglob("*.png"))), cv2.IMREAD_UNCHANGED)
    assert rgb.shape == (TINY[1], TINY[0], 3) and rgb.dtype == np.uint8
    for sub in ("depth", "depth_clean"):
        d = cv2.imread(str(next((tiny_dataset / sub).rglob("*.png"))), cv2.IMREAD_UNCHANGED)
        assert d.dtype == np.uint16 and d.shape == (TINY[1], TINY[0])
        valid = d[d > 0]
        assert 200 < np.median(valid) < 700      # millimetres: the board is 0.3-0.5 m away
    noisy = cv2.imread(str(next((tiny_dataset / "depth").rglob("*.png"))), cv2.IMREAD_UNCHANGED)
    clean = cv2.imread(str(next((tiny_dataset / "depth_clean").rglob("*.png"))), cv2.IMREAD_UNCHANGED)
    assert (noisy == 0).sum() > (clean == 0).sum()          # the sensor loses pixels
    both = (noisy > 0) & (clean > 0)
    # disparity noise of the sensor model at this (tiny) resolution: sigma = z^2 * 0.08 / (f * b)
    from synthetic.config import SensorConfig

    sc = SensorConfig()
    z = np.median(clean[both]) / 1000.0
    sigma_mm = 1000 * z * z * sc.subpixel / (sc.focal_px * TINY[0] / 640 * sc.baseline)
    assert np.median(np.abs(noisy[both].astype(int) - clean[both])) <= 1.0 * sigma_mm + 1


def test_coco_loads_and_masks_decode_to_the_rendered_ones(tiny_dataset):
    for ann_file in (tiny_dataset / "annotations").glob("*.json"):
        coco = COCO(str(ann_file))
        assert {c["name"] for c in coco.loadCats(coco.getCatIds())} == {"peg", "pole", "tool"}
        for img in coco.loadImgs(coco.getImgIds()):
            ids = cv2.imread(str(tiny_dataset / img["file_name"].replace("images/", "masks/")), cv2.IMREAD_UNCHANGED)
            for ann in coco.loadAnns(coco.getAnnIds(imgIds=img["id"])):
                decoded = coco.annToMask(ann).astype(bool)
                np.testing.assert_array_equal(decoded, ids == ann["instance_id"])
                # masks agree with boxes
                np.testing.assert_allclose(mask_utils.toBbox(ann["segmentation"]), ann["bbox"])
                assert ann["area"] == decoded.sum()
                amodal = mask_utils.decode(ann["amodal_segmentation"]).astype(bool)
                assert not np.any(decoded & ~amodal)             # visible part of the whole
                assert 0.0 < ann["visible_fraction"] <= 1.0


def test_yolo_labels_are_normalised_and_match_coco(tiny_dataset):
    for ann_file in (tiny_dataset / "annotations").glob("*.json"):
        coco = json.loads(ann_file.read_text())
        by_image = {}
        for a in coco["annotations"]:
            by_image.setdefault(a["image_id"], []).append(a)
        for img in coco["images"]:
            label = tiny_dataset / img["file_name"].replace("images/", "labels/").replace(".png", ".txt")
            rows = np.loadtxt(label, ndmin=2) if label.read_text().strip() else np.zeros((0, 5))
            anns = by_image.get(img["id"], [])
            assert len(rows) == len(anns)
            assert np.all((rows[:, 1:] >= 0) & (rows[:, 1:] <= 1))
            W, H = img["width"], img["height"]
            for row, a in zip(rows, anns):
                x, y, w, h = a["bbox"]
                assert int(row[0]) == a["category_id"] - 1
                np.testing.assert_allclose(row[1:], [(x + w / 2) / W, (y + h / 2) / H, w / W, h / H], atol=1e-6)


def test_poses_are_rigid_and_consistent(tiny_dataset):
    pose = json.loads(next((tiny_dataset / "poses").rglob("*.json")).read_text())
    T_wc = np.array(pose["T_world_cam"])
    cats = {o["category"] for o in pose["objects"]}
    assert {"peg", "pole", "tool"} <= cats
    for o in pose["objects"]:
        T_wo, T_co = np.array(o["T_world_obj"]), np.array(o["T_cam_obj"])
        np.testing.assert_allclose(T_wo[:3, :3] @ T_wo[:3, :3].T, np.eye(3), atol=1e-6)
        np.testing.assert_allclose(T_wc @ T_co, T_wo, atol=1e-6)
        assert 0.0 <= o["submerged_fraction"] <= 1.0
    pegs = [o for o in pose["objects"] if o["category"] == "peg"]
    assert all(o["symmetry"] in (3, 6) and o["shape"] in ("tri", "hex") for o in pegs)


def test_same_seed_same_bytes_and_worker_count_does_not_matter(tmp_path):
    kw = dict(frames=4, seed=9, size=(64, 48), progress=False)
    generate(GenerateRequest(out=tmp_path / "a", **kw))
    generate(GenerateRequest(out=tmp_path / "b", **kw))
    generate(GenerateRequest(out=tmp_path / "c", workers=2, **kw))
    a, b, c = (_files(tmp_path / n) for n in "abc")
    assert a == b
    assert a == c
    generate(GenerateRequest(out=tmp_path / "d", **{**kw, "seed": 10}))
    d = _files(tmp_path / "d")
    assert [d[k] for k in sorted(d) if k.startswith("images/")] != [a[k] for k in sorted(a) if k.startswith("images/")]


def test_frame_depends_only_on_seed_and_index(tmp_path):
    """Frame 2 of a 3-frame run is frame 2 of a 5-frame run (same split forced)."""
    kw = dict(seed=4, size=(64, 48), progress=False, split="test")
    generate(GenerateRequest(out=tmp_path / "short", frames=3, **kw))
    generate(GenerateRequest(out=tmp_path / "long", frames=5, **kw))
    for sub in ("images", "depth", "masks"):
        rel = f"{sub}/test/000002.png"
        assert (tmp_path / "short" / rel).read_bytes() == (tmp_path / "long" / rel).read_bytes()


def test_sequence_has_mot_ground_truth_and_a_moving_peg(tiny_sequence):
    gt = np.loadtxt(tiny_sequence / "mot" / "seq0000" / "gt" / "gt.txt", delimiter=",", ndmin=2)
    assert gt.shape[1] == 9
    assert set(np.unique(gt[:, 0]).astype(int)) <= set(range(1, 13))
    assert set(np.unique(gt[:, 7]).astype(int)) <= {1, 2, 3}
    ini = (tiny_sequence / "mot" / "seq0000" / "seqinfo.ini").read_text()
    assert "seqLength=12" in ini
    poses = [json.loads(p.read_text()) for p in sorted((tiny_sequence / "poses" / "test").glob("*.json"))]
    assert len(poses) == 12 and [p["frame_in_sequence"] for p in poses] == list(range(12))
    first = {o["instance_id"]: np.array(o["T_world_obj"])[:3, 3] for o in poses[0]["objects"]}
    last = {o["instance_id"]: np.array(o["T_world_obj"])[:3, 3] for o in poses[-1]["objects"]}
    moved = [i for i in first if np.linalg.norm(first[i] - last[i]) > 0.02]
    moved_pegs = [i for i in moved if i <= 6]
    assert len(moved_pegs) == 1          # exactly the transferred peg, same id throughout
    # the camera is fixed within a sequence
    assert poses[0]["T_world_cam"] == poses[-1]["T_world_cam"]


def test_peg_yaml_holds_the_defaults():
    from common.config import load_yaml
    from synthetic.config import GeneratorConfig

    assert load_yaml(GeneratorConfig, ROOT / "synthetic" / "peg.yaml") == GeneratorConfig()


def test_unknown_config_key_names_the_nearest(tmp_path):
    from common.config import ConfigError, load_yaml
    from synthetic.config import GeneratorConfig

    (tmp_path / "c.yaml").write_text("blood:\n  opacty: [0.5, 0.6]\n")
    with pytest.raises(ConfigError, match="opacity"):
        load_yaml(GeneratorConfig, tmp_path / "c.yaml")


@pytest.mark.parametrize("kw, match", [
    (dict(size=(0, 48)), "impossible image size"),
    (dict(size=(10000, 48)), "impossible image size"),
    (dict(frames=0), "at least 1"),
    (dict(turbulence=(1.5, 1.5)), r"\[0, 1\]"),
    (dict(turbulence=(-0.1, 0.5)), r"\[0, 1\]"),
    (dict(turbulence=(0.8, 0.2)), "reversed"),
    (dict(workers=0), "workers"),
    (dict(split="holdout"), "split"),
])
def test_bad_requests(tmp_path, kw, match):
    req = GenerateRequest(out=tmp_path / "x", **{"frames": 1, "size": (64, 48), "progress": False, **kw})
    with pytest.raises(GenerateError, match=match):
        generate(req)
    assert not (tmp_path / "x").exists()


def test_overwrite_replaces_only_our_own_datasets(tmp_path, monkeypatch):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    for overwrite in (False, True):          # not a dataset of ours: never deleted
        with pytest.raises(GenerateError, match="not a dataset"):
            generate(GenerateRequest(out=out, frames=1, size=(64, 48), progress=False, overwrite=overwrite))
    assert (out / "keep.txt").read_text() == "mine"
    monkeypatch.chdir(out)
    for where in ("", "."):                  # an unset variable, the current folder
        with pytest.raises(GenerateError, match="--out"):
            generate(GenerateRequest(out=where, frames=1, size=(64, 48), progress=False, overwrite=True))
    assert (out / "keep.txt").read_text() == "mine"
    ds = tmp_path / "ours"
    generate(GenerateRequest(out=ds, frames=1, size=(64, 48), progress=False))
    with pytest.raises(GenerateError, match="--overwrite"):
        generate(GenerateRequest(out=ds, frames=1, size=(64, 48), progress=False))
    (ds / "extra.txt").write_text("x")
    generate(GenerateRequest(out=ds, frames=1, size=(64, 48), progress=False, overwrite=True))
    assert not (ds / "extra.txt").exists() and (ds / "meta.json").exists()


def test_interrupted_run_leaves_nothing_that_looks_complete(tmp_path, monkeypatch):
    import synthetic.generate as gen

    calls = {"n": 0}
    real = gen.render_shard

    def dying(shard):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(shard)

    monkeypatch.setattr(gen, "render_shard", dying)
    with pytest.raises(KeyboardInterrupt):
        generate(GenerateRequest(out=tmp_path / "ds", frames=8, size=(64, 48), progress=False))
    assert list(tmp_path.iterdir()) == []


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, cwd=ROOT)


def test_cli_bad_input_exit_code_2(tmp_path):
    r = _cli("generate", "peg", "--frames", "1", "--out", str(tmp_path / "a"), "--size", "12x-3")
    assert r.returncode == 2 and "impossible image size" in r.stderr
    r = _cli("generate", "peg", "--frames", "1", "--out", str(tmp_path / "a"), "--turbulence", "abc")
    assert r.returncode == 2 and "turbulence" in r.stderr
    r = _cli("generate", "peg", "--frames", "1", "--out", str(tmp_path / "a"), "--size", "64x48",
             env={"MUJOCO_GL": "nonexistent"})
    assert r.returncode == 2 and "apt-get install" in r.stderr
    assert not (tmp_path / "a").exists()


def test_cli_generates(tmp_path):
    r = _cli("generate", "peg", "--frames", "2", "--out", str(tmp_path / "ds"), "--size", "64x48",
             "--turbulence", "1", "--split", "test", "--quiet")
    assert r.returncode == 0, r.stderr
    meta = json.loads((tmp_path / "ds" / "meta.json").read_text())
    assert meta["turbulence"] == [1.0, 1.0] and list(meta["splits"]) == ["test"]


def test_same_seed_same_scene_at_every_turbulence():
    """Only the blood changes with turbulence: the draws before and after it do not shift."""
    from synthetic.config import GeneratorConfig
    from synthetic.mjcf import pole_positions
    from synthetic.randomization import FRAME, sample_frame_state, unit_rng

    cfg = GeneratorConfig()
    poles = pole_positions(cfg)
    calm, _ = sample_frame_state(unit_rng(5, FRAME, 0), cfg, 0.0, poles)
    rough, _ = sample_frame_state(unit_rng(5, FRAME, 0), cfg, 1.0, poles)
    assert calm.board_material == rough.board_material and calm.time == rough.time
    np.testing.assert_array_equal(calm.T_world_cam, rough.T_world_cam)
    assert [p.pole for p in calm.pegs] == [p.pole for p in rough.pegs]
    assert len(calm.blood.clots) == 0 and len(rough.blood.clots) > 0


def test_split_counts_follow_the_ratios_exactly():
    from synthetic.generate import assign_splits

    s = assign_splits(5, 0, (0.5, 0.5, 0.0))
    assert s.count("test") == 0 and sorted([s.count("train"), s.count("val")]) == [2, 3]
    s = assign_splits(100, 1, (0.8, 0.1, 0.1))
    assert (s.count("train"), s.count("val"), s.count("test")) == (80, 10, 10)


def test_config_rejects_wrong_types():
    from common.config import ConfigError, from_dict
    from synthetic.config import GeneratorConfig

    for bad in ({"blood": {"max_wave_amplitude": "0.003"}}, {"blood": {"opacity": [0.7, True]}},
                {"dataset": {"sequence_fps": None}}):
        with pytest.raises(ConfigError):
            from_dict(GeneratorConfig, bad)


def test_jaws_at_a_seated_peg_when_asked_and_no_draw_when_not():
    """tools.p_at_peg puts tool 1's jaws where a grasp closes on a seated peg's wall; at its
    default 0 it takes no random draw, so every later draw (the liquid, the clock) is unchanged."""
    import dataclasses

    from synthetic.config import GeneratorConfig
    from synthetic.mjcf import pole_positions
    from synthetic.randomization import FRAME, grasp_offset, sample_frame_state, unit_rng

    cfg = GeneratorConfig()
    at_peg = dataclasses.replace(cfg, tools=dataclasses.replace(cfg.tools, p_holds_peg=0.0, p_at_peg=1.0))
    poles = pole_positions(cfg)
    for frame in range(20):
        s, _ = sample_frame_state(unit_rng(7, FRAME, frame), at_peg, 1.0, poles)
        tool = s.tools[0]
        wall = [p.position - grasp_offset(at_peg, tool) for p in s.pegs if p.pole >= 0]
        gaps = [tool.tip - w for w in wall]
        near = [g for g in gaps if np.linalg.norm(g[:2]) < 1e-9 and 0.0 <= g[2] <= 0.02]
        assert near, f"frame {frame}: tool tip {tool.tip} is at no seated peg's wall"
        assert np.radians(3.0) <= tool.jaw_open <= np.radians(cfg.tools.jaw_open_deg[1])
    # tools.at_peg_height (0, 0): the jaws at the grasp's own height, where a grasp dwells
    at_grasp = dataclasses.replace(at_peg, tools=dataclasses.replace(at_peg.tools, at_peg_height=(0.0, 0.0)))
    for frame in range(5):
        s, _ = sample_frame_state(unit_rng(7, FRAME, frame), at_grasp, 1.0, poles)
        tool = s.tools[0]
        gaps = [tool.tip - (p.position - grasp_offset(at_grasp, tool)) for p in s.pegs if p.pole >= 0]
        assert min(np.linalg.norm(g) for g in gaps) < 1e-12
    # the defaults' draws as the code before p_at_peg made them (commit 040dfea, the same calls);
    # frames 0, 2 and 3 take the p_holds_peg branch, the other nine reach the p_at_peg test
    before = [(99.61357194896088, [0.041223639027, -0.031932786963, 0.032283437201], 8),
              (88.98208858027267, [0.071431415001, 0.01137991318, 0.047240331638], 12),
              (60.351018844693094, [0.043763585368, 0.007638717139, 0.044960223863], 12),
              (3.3528507793253226, [0.009339564641, -0.02521497414, 0.080194968388], 10),
              (40.71283367964873, [0.106794433209, 0.051713284108, 0.040637467695], 10),
              (88.33119608817762, [0.101590790205, -0.001588170842, 0.013426091934], 11),
              (35.523146825155216, [-0.032460052133, 0.00815039406, 0.079184749993], 10),
              (36.21733368828832, [0.012601451917, -0.027499717765, 0.028417183626], 12),
              (51.302067656517636, [0.087379897622, -0.039778010459, 0.052808692857], 13),
              (34.33701740613739, [-0.085328699132, -0.034396028994, 0.023102560321], 12),
              (96.45988691198542, [0.003045919894, -0.026020622469, 0.012999059514], 14),
              (5.576873126947612, [-0.08865703671, -0.019433471012, 0.056628514259], 8)]
    for frame, (time, tip, clots) in enumerate(before):
        s, _ = sample_frame_state(unit_rng(7, FRAME, frame), cfg, 1.0, poles)
        assert s.time == pytest.approx(time, abs=1e-12) and len(s.blood.clots) == clots
        np.testing.assert_allclose(s.tools[0].tip, tip, atol=1e-11)


def test_insulated_shafts_darken_the_shaft_and_nothing_else():
    """tools.p_insulated_shaft draws after the scene, so the scene (layout, liquid, clock, tips)
    is the one p_insulated_shaft 0 makes (the headlight, board material and sensor noise, drawn
    after it, differ); the shafts' pixels turn dark while the jaws and wrist keep their
    metal, and at 0 no tool has an insulated shaft (the default draws 90 % of shafts so)."""
    import dataclasses

    from synthetic import generate as gen
    from synthetic.config import GeneratorConfig
    from synthetic.peg_scene import SHAFT
    from synthetic.randomization import FRAME, sample_frame_state, unit_rng

    default = GeneratorConfig()
    assert default.tools.p_insulated_shaft == 0.9
    cfg = dataclasses.replace(default, tools=dataclasses.replace(default.tools, p_insulated_shaft=0.0))
    insulated = dataclasses.replace(cfg, tools=dataclasses.replace(cfg.tools, p_insulated_shaft=1.0))
    scene, renderer = gen._scene_for(cfg, (320, 240))
    tool_ids = [spec.instance_id for spec in scene.instances if spec.category == "tool"]
    shaft_means, tip_means = [], []
    for frame in range(4):
        metal, _ = sample_frame_state(unit_rng(11, FRAME, frame), cfg, 0.5, scene.pole_xy)
        dark, _ = sample_frame_state(unit_rng(11, FRAME, frame), insulated, 0.5, scene.pole_xy)
        assert metal.time == dark.time and [p.pole for p in metal.pegs] == [p.pole for p in dark.pegs]
        for a, b in zip(metal.tools, dark.tools):
            assert a.shaft_rgba is None and b.shaft_rgba is not None
            np.testing.assert_array_equal(a.tip, b.tip)
            np.testing.assert_array_equal(a.rgba, b.rgba)
            assert cfg.tools.shaft_value[0] <= b.shaft_rgba[0] <= cfg.tools.shaft_value[1]
        layers = []
        for state in (metal, dark):
            scene.apply(state)
            layers.append(renderer.render(amodal=False))
            for t, tool in enumerate(state.tools):
                np.testing.assert_allclose(scene.model.mat_rgba[scene._mat(f"metal{t}")], tool.rgba, rtol=1e-6)
        np.testing.assert_array_equal(layers[0].labels, layers[1].labels)
        # interiors only: an edge pixel blends with its neighbour (a dark shaft darkens the tip's rim)
        kernel = np.ones((3, 3), np.uint8)
        shaft = cv2.erode((layers[0].labels == SHAFT).astype(np.uint8), kernel) > 0
        tip = cv2.erode(np.isin(layers[0].labels, tool_ids).astype(np.uint8), kernel) > 0
        if shaft.sum() < 50 or tip.sum() < 10:
            continue
        grey = [lay.rgb.astype(float).mean(axis=2) for lay in layers]
        shaft_means.append((grey[0][shaft].mean(), grey[1][shaft].mean()))
        tip_means.append((grey[0][tip].mean(), grey[1][tip].mean()))
    assert len(shaft_means) >= 2
    for (metal_shaft, dark_shaft), (metal_tip, dark_tip) in zip(shaft_means, tip_means):
        assert dark_shaft < 0.6 * metal_shaft and dark_shaft < dark_tip
        # the tip keeps its metal (what little changes is light the shaft scattered before)
        assert metal_shaft - dark_shaft > 5 * abs(metal_tip - dark_tip)
