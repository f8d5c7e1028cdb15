"""The one dataset reader (``common.dataset_format.open_dataset``): what it refuses, and that its
typed frames give exactly what the writer put on disk."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from common.dataset_format import CLOT_ID, LIQUID_ID, SHAFT_ID, DatasetError, depth_to_png16, open_dataset


def test_open_dataset_reads_frames_layers_and_sequences(tiny_sequence, tiny_dataset):
    ds = open_dataset(tiny_sequence, split="test")
    assert ds.splits == ("test",) and ds.meta["seed"] == 5 and ds.camera["width"] == 128
    frames = ds.frames("test")
    assert len(frames) == 12 and [f.image_id for f in frames] == sorted(f.image_id for f in frames)
    by_image = ds.annotations_by_image("test")
    f = max(frames, key=lambda g: len(by_image.get(g.image_id, [])))
    assert by_image.get(f.image_id)
    rgb, depth, ids = f.rgb(), f.depth(), f.instance_ids()
    assert rgb.shape == (96, 128, 3) and rgb.dtype == np.uint8
    assert np.array_equal(rgb, cv2.imread(str(f.image_path))[..., ::-1])
    assert depth.dtype == np.float32 and depth.shape == (96, 128)
    raw = cv2.imread(str(tiny_sequence / "depth" / "test" / f"{f.name}.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(depth_to_png16(depth), raw)          # the encoding round-trips exactly
    assert f.depth(clean=True).shape == (96, 128)
    assert ids.dtype == np.uint16 and set(np.unique(ids)) <= {0, SHAFT_ID, CLOT_ID, LIQUID_ID} | set(range(1, 100))
    poses = f.poses()
    assert poses["turbulence"] == pytest.approx(f.turbulence) == 0.5
    annotated = {o["instance_id"] for o in poses["objects"] if o["annotated"]}
    assert {a["instance_id"] for a in by_image[f.image_id]} == annotated
    seqs = ds.sequences("test")
    assert list(seqs) == [0] and [g.frame_in_sequence for g in seqs[0]] == list(range(12))
    assert ds.mot_gt_path(0).is_file()
    # a dataset of independent frames: every split the generator wrote, frames outside sequences
    tiny = open_dataset(tiny_dataset)
    assert set(tiny.splits) <= {"train", "val", "test"} and sum(len(tiny.frames(s)) for s in tiny.splits) == 6
    assert all(g.sequence is None for s in tiny.splits for g in tiny.frames(s))


def test_open_dataset_refuses_what_is_not_a_complete_dataset(tmp_path, tiny_sequence):
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="no meta.json"):
        open_dataset(tmp_path)
    copy = tmp_path / "copy"
    shutil.copytree(tiny_sequence, copy)
    with pytest.raises(DatasetError, match="no 'train' split"):
        open_dataset(copy, split="train")
    ds = open_dataset(copy)
    with pytest.raises(DatasetError, match="no 'val' split"):
        ds.frames("val")
    f = ds.frames("test")[0]
    (copy / "depth" / "test" / f"{f.name}.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="cannot read"):
        f.depth()
    (copy / "poses" / "test" / f"{f.name}.json").write_text("{")
    with pytest.raises(DatasetError, match="bad pose file"):
        f.poses()
    meta = json.loads((copy / "meta.json").read_text())
    (copy / "meta.json").write_text(json.dumps({**meta, "complete": False}))
    with pytest.raises(DatasetError, match="incomplete"):
        open_dataset(copy)
    with pytest.raises(ValueError):                            # the CLI's catch-all for bad input
        open_dataset(copy)
