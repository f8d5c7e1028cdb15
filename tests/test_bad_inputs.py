"""Bad input across every command: exit 2, a message that names the problem, no traceback,
nothing of the user's deleted, nothing left behind that looks complete (issue 12's table).

Each row is (argv, fragment): ``{file}`` is a text file of the user's, ``{dir}`` a folder of
the user's (not ours), ``{empty}`` an empty folder, ``{missing}`` a path that does not exist,
``{badjson}`` a truncated JSON file, ``{badpng}`` a file named .png that is not an image,
``{dets}`` a valid MOTChallenge detection file, ``{poses}`` a valid hand-eye poses file."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

OK_DETS = "1,-1,10,10,20,20,0.9\n2,-1,11,10,20,20,0.9\n"

CASES = [
    # ------------------------------------------------------------------ generate peg
    (["generate", "peg", "--frames", "0", "--out", "{missing}"], "--frames"),
    (["generate", "peg", "--frames", "-3", "--out", "{missing}"], "--frames"),
    (["generate", "peg", "--frames", "1", "--size", "-160x120", "--out", "{missing}"], "--size"),
    (["generate", "peg", "--frames", "1", "--size", "160", "--out", "{missing}"], "--size"),
    (["generate", "peg", "--frames", "1", "--size", "0x0", "--out", "{missing}"], "size"),
    (["generate", "peg", "--frames", "1", "--size", "100000x100000", "--out", "{missing}"], "size"),
    (["generate", "peg", "--frames", "1", "--turbulence", "2", "--out", "{missing}"], "turbulence"),
    (["generate", "peg", "--frames", "1", "--turbulence", "0.8:0.2", "--out", "{missing}"], "turbulence"),
    (["generate", "peg", "--frames", "1", "--turbulence", "abc", "--out", "{missing}"], "turbulence"),
    (["generate", "peg", "--frames", "1", "--seed", "-1", "--out", "{missing}"], "--seed"),
    (["generate", "peg", "--frames", "1", "--workers", "0", "--out", "{missing}"], "--workers"),
    (["generate", "peg", "--frames", "1", "--out", "{file}"], "file"),
    (["generate", "peg", "--frames", "1", "--out", "{dir}"], "not a dataset"),
    (["generate", "peg", "--frames", "1", "--out", "{dir}", "--overwrite"], "not a dataset"),
    (["generate", "peg", "--frames", "1", "--out", "", "--overwrite"], "--out"),
    (["generate", "peg", "--frames", "1", "--config", "{missing}", "--out", "{missing}"], "config"),
    (["generate", "peg", "--frames", "1", "--config", "{badjson}", "--out", "{missing}"], "config"),
    (["generate", "peg", "--frames", "1", "--config", "{reversed_cfg}", "--out", "{missing}"], "reversed"),
    (["generate", "peg", "--frames", "1", "--config", "{negative_cfg}", "--out", "{missing}"], "max_clots"),
    (["generate", "peg", "--frames", "1", "--config", "{fov_cfg}", "--out", "{missing}"], "fovy"),
    (["generate", "peg", "--frames", "1", "--sequences", "3", "--out", "{missing}"], "--sequence"),
    (["generate", "peg", "--frames", "10000000", "--out", "{missing}"], "--frames"),
    # ------------------------------------------------------------------ generate kinematics
    (["generate", "kinematics", "--subjects", "0", "--out", "{missing}"], "--subjects"),
    (["generate", "kinematics", "--trials", "-1", "--out", "{missing}"], "--trials"),
    (["generate", "kinematics", "--cap", "1", "--out", "{missing}"], "--cap"),
    (["generate", "kinematics", "--workers", "0", "--out", "{missing}"], "--workers"),
    (["generate", "kinematics", "--subjects", "1000", "--trials", "1000", "--out", "{missing}"], "100000"),
    (["generate", "kinematics", "--subjects", "1", "--trials", "1", "--out", "{dir}", "--overwrite"],
     "not a kinematics dataset"),
    (["generate", "kinematics", "--subjects", "1", "--trials", "1", "--out", "{file}"], "file"),
    # ------------------------------------------------------------------ track
    (["track", "--dets", "{missing}", "--out", "{out_txt}"], "missing"),
    (["track", "--dets", "{file}", "--out", "{out_txt}"], "fields"),
    (["track", "--dets", "{dets}", "--out", "{dir}"], "folder"),
    (["track", "--dets", "{dets}", "--out", "{missing}/sub/r.txt"], "does not exist"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--max-age", "-1"], "max_age"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--min-hits", "-2"], "min_hits"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--iou", "1.5"], "iou"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--presence-window", "0"], "presence_window"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--presence-window", "100"], "presence_window"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--presence-min", "20"], "presence_min"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--presence-evidence", "0"], "presence_evidence"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--presence-miss-cost", "-1"], "presence_miss_cost"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--presence-evidence", "nan"], "presence_evidence"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--frames", "0"], "--frames"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--frames", "1"], "dropped silently"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--config", "{missing}"], "missing"),
    (["track", "--dets", "{dets}", "--out", "{out_txt}", "--config", "{badjson}"], "bad"),
    (["track", "--dets", "{nan_dets}", "--out", "{out_txt}"], "finite"),
    (["track", "--dets", "{frac_dets}", "--out", "{out_txt}"], "integer"),
    (["track", "--dets", "{neg_dets}", "--out", "{out_txt}"], "width"),
    # ------------------------------------------------------------------ eval tracking
    (["eval", "tracking", "--gt", "{missing}", "--res", "{dets}"], "missing"),
    (["eval", "tracking", "--gt", "{dets}", "--res", "{missing}"], "missing"),
    (["eval", "tracking", "--gt", "{file}", "--res", "{dets}"], "fields"),
    (["eval", "tracking", "--gt", "{gt}", "--res", "{dets}", "--json", "{dir}"], "folder"),
    (["eval", "tracking", "--gt", "{gt}", "--res", "{dets}", "--frames", "0"], "--frames"),
    (["eval", "tracking", "--gt", "{gt}", "--res", "{dets}", "--frames", "1"], "left out silently"),
    (["eval", "tracking", "--gt", "{gt}", "--res", "{badjson}"], "bad.json"),
    (["eval", "tracking", "--gt", "{empty_txt}", "--res", "{dets}"], "no rows"),
    # ------------------------------------------------------------------ eval detection / pose / fp
    (["eval", "detection", "--data", "{missing}"], "missing"),
    (["eval", "detection", "--data", "{dir}"], "dataset"),
    (["eval", "detection", "--data", "{empty}"], "dataset"),
    (["eval", "detection", "--data", "{file}"], "dataset"),
    (["eval", "detection", "--data", "{dir}", "--conf", "7"], "--conf"),
    (["eval", "detection", "--data", "{dir}", "--imgsz", "0"], "--imgsz"),
    (["eval", "detection", "--data", "{dir}", "--weights", "{file}"], "weights"),
    (["eval", "pose", "--data", "{missing}"], "missing"),
    (["eval", "pose", "--data", "{dir}"], "dataset"),
    (["eval", "pose", "--data", "{empty}"], "dataset"),
    (["eval", "pose", "--data", "{dir}", "--fail-mm", "-1"], "--fail-mm"),
    (["eval", "pose", "--data", "{dir}", "--max-frames", "0"], "--max-frames"),
    (["eval", "pose", "--data", "{dir}", "--json", "{empty}"], "is a folder"),
    (["eval", "pose", "--data", "{dir}", "--json", "{missing}/sub/p.json"], "does not exist"),
    (["eval", "fp", "--turbulence", "2", "--out", "{missing}"], "turbulence"),
    (["eval", "fp", "--turbulence", "x", "--out", "{missing}"], "turbulence"),
    (["eval", "fp", "--sequences", "0", "--out", "{missing}"], "--sequences"),
    (["eval", "fp", "--frames", "0", "--out", "{missing}"], "--frames"),
    (["eval", "fp", "--raw-conf", "5", "--out", "{missing}"], "conf"),
    (["eval", "fp", "--tracker", "{missing}", "--out", "{missing}"], "--tracker"),
    (["eval", "fp", "--workers", "0", "--out", "{missing}"], "--workers"),
    (["eval", "fp", "--weights", "{file}", "--out", "{missing}"], "weights"),
    (["eval", "fp", "--data", "{file}", "--out", "{missing}"], "dataset"),
    # ------------------------------------------------------------------ detect / train
    (["detect", "--source", "{missing}", "--out", "{missing}"], "missing"),
    (["detect", "--source", "{empty}", "--out", "{missing}"], "no images"),
    (["detect", "--source", "{badpng_dir}", "--out", "{missing}"], "could be read"),
    (["detect", "--source", "{badpng_dir}", "--out", "{file}"], "file"),
    (["detect", "--source", "{badpng_dir}", "--conf", "5", "--out", "{missing}"], "--conf"),
    (["detect", "--source", "{badpng_dir}", "--imgsz", "0", "--out", "{missing}"], "--imgsz"),
    (["detect", "--source", "{badpng_dir}", "--imgsz", "33", "--out", "{missing}"], "--imgsz"),
    (["detect", "--source", "{badpng_dir}", "--weights", "{file}", "--out", "{missing}"], "weights"),
    (["detect", "--source", "{badpng_dir}", "--max-overlays", "-1", "--out", "{missing}"], "--max-overlays"),
    (["train", "detector", "--data", "{missing}", "--out", "{missing}"], "missing"),
    (["train", "detector", "--data", "{dir}", "--out", "{missing}"], "dataset"),
    (["train", "detector", "--data", "{dir}", "--out", "{missing}", "--epochs", "0"], "--epochs"),
    (["train", "segmenter", "--data", "{dir}", "--out", "{missing}"], "dataset"),
    (["train", "segmenter", "--data", "{dir}", "--out", "{missing}", "--epochs", "0"], "--epochs"),
    (["train", "segmenter", "--data", "{dir}", "--out", "{missing}", "--lr", "-1"], "--lr"),
    (["train", "recogniser", "--data", "{missing}", "--out", "{out_pt}"], "missing"),
    (["train", "recogniser", "--data", "{dir}", "--out", "{out_pt}"], "index.json"),
    (["train", "recogniser", "--data", "{dir}", "--out", "{out_pt}", "--epochs", "0"], "--epochs"),
    (["train", "recogniser", "--data", "{dir}", "--out", "{out_pt}", "--hidden", "0"], "--hidden"),
    # ------------------------------------------------------------------ calibrate
    (["calibrate", "intrinsics", "--images", "{missing}/*.png", "--pattern", "chessboard", "--grid", "9x6",
      "--spacing", "0.02", "--out", "{out_json}"], "no images"),
    (["calibrate", "intrinsics", "--images", "{badpng_dir}/*.png", "--pattern", "chessboard", "--grid", "100000x100000",
      "--spacing", "0.02", "--out", "{out_json}"], "at most"),
    (["calibrate", "intrinsics", "--images", "{badpng_dir}/*.png", "--pattern", "chessboard", "--grid", "9x6",
      "--spacing", "-1", "--out", "{out_json}"], "spacing"),
    (["calibrate", "intrinsics", "--images", "{badpng_dir}/*.png", "--pattern", "chessboard", "--grid", "nine",
      "--spacing", "0.02", "--out", "{out_json}"], "grid"),
    (["calibrate", "intrinsics", "--images", "{badpng_dir}/*.png", "--pattern", "chessboard", "--grid", "9x6",
      "--spacing", "0.02", "--out", "{dir}"], "folder"),
    (["calibrate", "handeye", "--poses", "{missing}", "--out", "{out_json}"], "missing"),
    (["calibrate", "handeye", "--poses", "{badjson}", "--out", "{out_json}"], "bad.json"),
    (["calibrate", "handeye", "--poses", "{file}", "--out", "{out_json}"], "f.txt"),
    (["calibrate", "handeye", "--poses", "{poses}", "--out", "{dir}"], "folder"),
    # ------------------------------------------------------------------ run / eval loop / recognition
    (["run", "robot", "--trials", "0", "--out", "{missing}"], "--trials must be >= 1"),
    (["run", "robot", "--transfers", "9", "--out", "{missing}"], "--transfers"),
    (["run", "robot", "--transfers", "7", "--out", "{missing}"], "--transfers must be in 1..6"),
    (["run", "robot", "--turbulence", "-1", "--out", "{missing}"], "--turbulence"),
    (["run", "robot", "--turbulence", "1.5", "--out", "{missing}"], "--turbulence"),
    (["run", "robot", "--latency", "99", "--out", "{missing}"], "--latency"),
    (["run", "robot", "--cap", "0", "--out", "{missing}"], "--cap"),
    (["run", "robot", "--out", "{dir}", "--overwrite"], "not a robot run"),
    (["run", "robot", "--out", "{file}"], "is a file"),
    (["run", "loop", "--delay", "-1", "--out", "{missing}"], "--delay (delay_s)"),
    (["run", "loop", "--loss", "2", "--out", "{missing}"], "--loss"),
    (["run", "loop", "--loss", "1.5", "--out", "{missing}"], "loss"),
    (["run", "loop", "--jitter", "-1", "--out", "{missing}"], "--jitter"),
    (["run", "loop", "--outage", "3", "--out", "{missing}"], "START:DURATION"),
    (["run", "loop", "--cap", "0", "--out", "{missing}"], "--cap"),
    (["run", "loop", "--out", "{dir}"], "not a loop run"),
    (["run", "loop", "--record", "{dir}", "--out", "{missing}"], "--record"),
    (["run", "loop", "--recogniser", "lstm", "--recogniser-weights", "{file}", "--out", "{missing}"], "weights"),
    (["eval", "loop", "--delays", "x", "--out", "{missing}"], "--delays"),
    (["eval", "loop", "--delays", "a,b", "--out", "{missing}"], "--delays"),
    (["eval", "loop", "--delays", "-1", "--out", "{missing}"], "--delays"),
    (["eval", "loop", "--modes", "fly", "--out", "{missing}"], "--modes"),
    (["eval", "loop", "--modes", "asap,fly", "--out", "{missing}"], "--modes"),
    (["eval", "loop", "--trials", "0", "--out", "{missing}"], "--trials"),
    (["eval", "loop", "--workers", "0", "--out", "{missing}"], "--workers"),
    (["eval", "loop", "--out", "{dir}"], "not a loop sweep"),
    (["eval", "recognition", "--data", "{missing}", "--out", "{missing}"], "missing"),
    (["eval", "recognition", "--data", "{dir}", "--out", "{missing}"], "index.json"),
    (["eval", "recognition", "--data", "{dir}", "--weights", "{file}", "--out", "{missing}"], "weights"),
    # ------------------------------------------------------------------ link
    (["link", "keygen", "--out", "{file}"], "exists"),
    (["link", "relay", "--listen", "nonsense", "--to", "127.0.0.1:1"], "--listen"),
    (["link", "relay", "--listen", "127.0.0.1:99999", "--to", "127.0.0.1:1"], "port"),
    (["link", "relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:1", "--loss", "3"], "--loss"),
    (["link", "relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:1", "--delay", "-1"], "--delay"),
    (["link", "relay", "--listen", "127.0.0.1:0", "--to", "127.0.0.1:1", "--delay-trace", "{missing}"], "missing"),
    (["link", "selftest", "--surgemes", "0"], "--surgemes"),
    (["link", "selftest", "--rate", "0"], "--rate"),
    (["link", "selftest", "--feedback-hz", "-5"], "--feedback-hz"),
    (["link", "selftest", "--json", "{dir}"], "folder"),
    (["link", "bench", "--fuzz", "-1"], "--fuzz"),
    (["link", "bench", "--surgemes", "0"], "--surgemes"),
]


@pytest.fixture()
def places(tmp_path: Path) -> dict[str, str]:
    user = tmp_path / "user"
    user.mkdir()
    (user / "mine.txt").write_text("the user's")
    (tmp_path / "empty").mkdir()
    (tmp_path / "f.txt").write_text("x")
    (tmp_path / "bad.json").write_text('{"a": [1, 2')
    bad = tmp_path / "badpng"
    bad.mkdir()
    for i in range(3):
        (bad / f"im{i}.png").write_bytes(b"not a png at all")
    (tmp_path / "dets.txt").write_text(OK_DETS)
    (tmp_path / "gt.txt").write_text("1,1,10,10,20,20,1,1,1\n2,1,11,10,20,20,1,1,1\n")
    (tmp_path / "empty.txt").write_text("")
    (tmp_path / "nan.txt").write_text("1,-1,nan,10,20,20,0.9\n")
    (tmp_path / "frac.txt").write_text("1.5,-1,10,10,20,20,0.9\n")
    (tmp_path / "neg.txt").write_text("1,-1,10,10,-20,20,0.9\n")
    eye = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    (tmp_path / "poses.json").write_text(json.dumps({"T_base_gripper": [eye] * 3, "T_cam_target": [eye] * 3}))
    (tmp_path / "reversed.yaml").write_text("camera:\n  distance: [0.5, 0.3]\n")
    (tmp_path / "negative.yaml").write_text("blood:\n  max_clots: -3\n")
    (tmp_path / "fov.yaml").write_text("camera:\n  fovy_deg: 0\n")
    return {"file": str(tmp_path / "f.txt"), "dir": str(user), "empty": str(tmp_path / "empty"),
            "missing": str(tmp_path / "missing"), "badjson": str(tmp_path / "bad.json"), "badpng_dir": str(bad),
            "dets": str(tmp_path / "dets.txt"), "gt": str(tmp_path / "gt.txt"), "empty_txt": str(tmp_path / "empty.txt"),
            "nan_dets": str(tmp_path / "nan.txt"), "frac_dets": str(tmp_path / "frac.txt"),
            "neg_dets": str(tmp_path / "neg.txt"), "poses": str(tmp_path / "poses.json"),
            "out_txt": str(tmp_path / "r.txt"), "out_json": str(tmp_path / "o.json"), "out_pt": str(tmp_path / "o.pt"),
            "reversed_cfg": str(tmp_path / "reversed.yaml"), "negative_cfg": str(tmp_path / "negative.yaml"),
            "fov_cfg": str(tmp_path / "fov.yaml"), "root": str(tmp_path)}


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("argv, fragment", CASES, ids=[" ".join(a[:3]) + f" #{i}" for i, (a, _) in enumerate(CASES)])
def test_bad_input_exits_2_with_a_message(argv, fragment, places, capsys):
    from pipeline.cli.main import main

    root = Path(places["root"])
    before = _snapshot(root)
    argv = [a.format(**places) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as exc:           # argparse's own errors exit 2 with usage
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, f"exit {rc}; stderr: {err[-500:]}"
    assert "Traceback" not in err
    assert fragment.lower() in err.lower(), err[-500:]
    after = _snapshot(root)
    assert {k: v for k, v in after.items() if k in before} == before, "a file of the user's changed"
    assert not [k for k in after if k not in before and not k.startswith(".")], f"left behind: {set(after) - set(before)}"


def test_the_table_is_big_enough():
    assert len(CASES) >= 100


def test_help_shows_no_internal_names(capsys):
    from pipeline.cli.main import main

    for argv in (["eval", "--help"], ["run", "--help"], ["train", "--help"], ["generate", "--help"]):
        with pytest.raises(SystemExit):
            main(argv)
        out = capsys.readouterr().out
        assert "_register" not in out and "_SUBCOMMANDS" not in out, argv


def test_the_segmenter_refuses_the_detectors_weights_by_name():
    from vision.detector import DEFAULT_WEIGHTS, WeightsError
    from vision.segmenter import Segmenter

    with pytest.raises(WeightsError, match="not a segmenter checkpoint"):
        Segmenter(DEFAULT_WEIGHTS)


def test_an_evaluation_that_cannot_read_an_image_fails_and_names_it(tmp_path, capsys):
    from pipeline.cli.main import main

    data = tmp_path / "ds"
    assert main(["generate", "peg", "--frames", "3", "--size", "320x240", "--split", "test", "--seed", "5",
                 "--out", str(data), "--quiet"]) == 0
    victim = sorted((data / "images" / "test").glob("*.png"))[1]
    victim.write_bytes(b"\x89PNG truncated")
    capsys.readouterr()
    assert main(["eval", "detection", "--data", str(data), "--out", str(tmp_path / "ev"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert victim.name in err and "1 of 3 images" in err
    assert not (tmp_path / "ev" / "detection.json").exists()
