"""MOTChallenge file I/O: round trip, known file, every frame yielded, errors naming the line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tracking import MotFormatError, MotTable, Sort, detections_by_frame, read_mot, write_mot

DATA = Path(__file__).parent / "data" / "mot15"


def test_read_tud_campus_gt():
    gt = read_mot(DATA / "TUD-Campus-gt.txt")
    assert len(gt) == 359 and gt.num_frames == 71 and len(np.unique(gt.id)) == 8
    assert (gt.cls == -1).all() and (gt.visibility == -1).all()  # MOT15: world coords, not classes
    np.testing.assert_allclose(gt.xywh[0], [399, 182, 121, 229])
    np.testing.assert_allclose(gt.xyxy[0], [399, 182, 520, 411])


@pytest.mark.parametrize("with_class", [False, True])
def test_results_round_trip(tmp_path, with_class):
    rng = np.random.default_rng(0)
    tracker = Sort(min_hits=1, presence=False)
    frames = []
    for f in range(1, 21):
        xy = np.array([[10 + 3 * f, 10], [200, 50 + 2 * f], [400, 300]], dtype=float)
        dets = np.column_stack([xy, xy + [40.123, 60.456], rng.uniform(0.5, 1, 3), [0, 1, 2]])
        frames.append((f, tracker.update(dets).tracks))
    table = MotTable.from_tracks(frames, with_class=with_class)
    assert len(table) == 60
    path = tmp_path / "res.txt"
    write_mot(path, table)
    back = read_mot(path)
    np.testing.assert_array_equal(back.frame, table.frame)
    np.testing.assert_array_equal(back.id, table.id)
    np.testing.assert_allclose(back.xywh, table.xywh, atol=5e-4)
    np.testing.assert_allclose(back.conf, table.conf, rtol=1e-5)
    np.testing.assert_array_equal(back.cls, table.cls if with_class else -1)
    first = path.read_text().splitlines()[0].split(",")
    assert len(first) == 10 and first[:2] == ["1", "1"]
    write_mot(tmp_path / "empty.txt", MotTable.empty())
    assert len(read_mot(tmp_path / "empty.txt")) == 0


def test_detections_by_frame_yields_every_frame(tmp_path):
    path = tmp_path / "det.txt"
    path.write_text("# comment\n1,-1,10,20,30,40,0.9,-1,-1,-1\n\n4,-1,5,5,10,10,0.5,-1,-1,-1\n4,-1,50,5,10,10,0.7\n")
    frames = list(detections_by_frame(read_mot(path)))
    assert [f for f, _ in frames] == [1, 2, 3, 4]
    assert [len(d) for _, d in frames] == [1, 0, 0, 2]
    assert all(d.shape[1] == 6 and d.dtype == np.float64 for _, d in frames)
    np.testing.assert_allclose(frames[0][1], [[10, 20, 40, 60, 0.9, 0]])
    np.testing.assert_allclose(frames[3][1][:, 4], [0.5, 0.7])
    assert [f for f, _ in detections_by_frame(read_mot(path), num_frames=6)] == [1, 2, 3, 4, 5, 6]


def test_class_column_is_read_when_every_row_has_one(tmp_path):
    path = tmp_path / "gt.txt"
    path.write_text("1,1,10,20,30,40,1,2,0.5\n2,1,12,20,30,40,1,3,1.0\n")
    t = read_mot(path)
    assert t.cls.tolist() == [2, 3] and t.visibility.tolist() == [0.5, 1.0]
    assert [d[0, 5] for _, d in detections_by_frame(t)] == [2.0, 3.0]


@pytest.mark.parametrize("line, message", [
    ("1,-1,10,20,30", "at least 6 fields"),
    ("1,-1,10,abc,30,40,1", "not a number"),
    ("1,-1,10,nan,30,40,1", "NaN or infinite"),
    ("0,-1,10,20,30,40,1", "frame must be an integer >= 1"),
    ("1.5,-1,10,20,30,40,1", "frame must be an integer >= 1"),
    ("1,2.5,10,20,30,40,1", "id must be an integer"),
    ("1,-1,10,20,-30,40,1", "width and height must be positive"),
    ("1,-1,10,20,30,0,1", "width and height must be positive"),
])
def test_format_errors_name_file_and_line(tmp_path, line, message):
    path = tmp_path / "det.txt"
    path.write_text("1,-1,1,1,5,5,1,-1,-1,-1\n" + line + "\n")
    with pytest.raises(MotFormatError, match=f"det.txt:2: .*{message}"):
        read_mot(path)


def test_missing_file_is_a_format_error(tmp_path):
    with pytest.raises(MotFormatError, match="cannot read MOT file"):
        read_mot(tmp_path / "nope.txt")
