"""The tracking benchmark's readers of SORT's TUD detection files and its runs over both sequences."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_tracking", ROOT / "benchmarks" / "bench_tracking.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def _write(path: Path, rows: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(r + "\n" for r in rows))
    return path


def test_a_corner_file_is_read_as_corners_and_a_mot_file_as_it_is(tmp_path):
    # TUD-Stadtmitte's det.txt at abewley/sort d415d6e: x1, y1, x2, y2 (a box clipped at x2 = 639)
    corners = _write(tmp_path / "TUD-Stadtmitte" / "det.txt", ["1,-1,570.789,80.8348,639,284.425,0.998,-1,-1,-1",
                                                               "1,-1,100.5,87.25,157.0,311.5,0.995,-1,-1,-1"])
    det, as_corners = bench.read_sort_det(corners)
    assert as_corners
    np.testing.assert_allclose(det.xywh[0], [570.789, 80.8348, 68.211, 203.5902], atol=1e-9)
    mot = _write(tmp_path / "TUD-Campus" / "det.txt", ["1,-1,281.931,187.466,79.93,209.537,0.997,-1,-1,-1"])
    det, as_corners = bench.read_sort_det(mot)
    assert not as_corners and det.xywh[0, 2] == pytest.approx(79.93)


def test_a_file_that_is_neither_layout_is_refused(tmp_path):
    bad = _write(tmp_path / "TUD-Campus" / "det.txt", ["1,-1,600,80,700,200,0.9,-1,-1,-1",
                                                       "1,-1,300,80,100,200,0.9,-1,-1,-1"])   # x2 < x1 as corners
    with pytest.raises(ValueError, match="not \\[x1, y1, x2, y2\\] either"):
        bench.read_sort_det(bad)


def test_the_sequence_is_named_by_the_folder(tmp_path):
    assert bench._sequence_of(tmp_path / "sort" / "data" / "TUD-Stadtmitte" / "det.txt") == "TUD-Stadtmitte"
    with pytest.raises(ValueError, match="name its sequence by its folder"):
        bench._sequence_of(tmp_path / "det.txt")


def test_tud_sort_det_runs_every_setting_per_sequence_and_together(tmp_path):
    # the ground truth itself as the detections: the layout and the totals, not the tracker, are under test
    paths = []
    for seq in ("TUD-Campus", "TUD-Stadtmitte"):
        rows = (bench.MOT15_DIR / f"{seq}-gt.txt").read_text().splitlines()
        paths.append(_write(tmp_path / seq / "det.txt", [",".join(["-1" if i == 1 else v for i, v in enumerate(r.split(","))])
                                                          for r in rows]))
    r = bench.tud_sort_det(paths)
    assert list(r["settings"]) == [label for label, _ in bench.TUD_SETTINGS]
    assert not any(d["read_as_corners"] for d in r["det"].values())
    for label, row in r["settings"].items():
        assert set(row) == {"config", "TUD-Campus", "TUD-Stadtmitte", "together"}
        a, b, t = row["TUD-Campus"], row["TUD-Stadtmitte"], row["together"]
        assert t["GT_Dets"] == a["GT_Dets"] + b["GT_Dets"] == 359 + 1156
        assert t["MOTA"] == pytest.approx(1 - (t["FN"] + t["FP"] + t["IDSW"]) / t["GT_Dets"])
        assert min(a["MOTA"], b["MOTA"]) <= t["MOTA"] <= max(a["MOTA"], b["MOTA"])
        assert t["MOTA"] > 0.8, label          # perfect detections
    with pytest.raises(ValueError, match="TUD-Campus given twice"):
        bench.tud_sort_det([paths[0], paths[0]])
