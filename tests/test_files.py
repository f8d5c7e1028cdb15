"""Output files and folders: permissions of atomic writes, which folders a command may replace,
and what interrupted runs leave behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.files import atomic_write_json, install_file, output_folder_problem, remove_stale_partials


def test_atomic_writes_keep_the_umask_permissions(tmp_path):
    mask = os.umask(0o022)
    try:
        import importlib

        import common.files as files

        importlib.reload(files)          # the module reads the umask once, at import
        files.atomic_write_json(tmp_path / "a.json", {"x": 1})
        (tmp_path / "src.bin").write_bytes(b"1")
        files.install_file(tmp_path / "src.bin", tmp_path / "b.bin")
        for name in ("a.json", "b.bin"):
            assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name     # not mkstemp's 0600
    finally:
        os.umask(mask)
        importlib.reload(files)
    assert atomic_write_json and install_file        # the names the rest of the code imports


@pytest.mark.parametrize("make, overwrite, fragment", [
    (lambda d: None, False, None),                                          # missing: fine
    (lambda d: d.mkdir(), False, None),                                     # empty: fine
    (lambda d: d.write_text("x"), True, "is a file"),
    (lambda d: (d.mkdir(), (d / "mine.txt").write_text("x")), True, "not a run"),
    (lambda d: (d.mkdir(), (d / "summary.json").write_text("{}")), False, "pass --overwrite"),
    (lambda d: (d.mkdir(), (d / "summary.json").write_text("{}")), True, None),
])
def test_an_output_folder_is_replaced_only_if_ours(tmp_path, make, overwrite, fragment):
    out = tmp_path / "out"
    make(out)
    bad = output_folder_problem(out, overwrite=overwrite, marker="summary.json", what="run")
    assert (bad is None) if fragment is None else (fragment in bad), bad


def test_the_current_folder_and_an_empty_name_are_refused(tmp_path, monkeypatch):
    (tmp_path / "mine.txt").write_text("x")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "summary.json").write_text("{}")
    assert "current or home" in output_folder_problem(Path("."), overwrite=True, marker="summary.json", what="run")
    assert "empty" in output_folder_problem("", overwrite=True, marker="summary.json", what="run")


def test_stale_partial_folders_of_dead_processes_are_removed(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".ds.partial-{dead.pid}"
    live = tmp_path / f".ds.partial-{os.getpid()}"
    other = tmp_path / f".other.partial-{dead.pid}"
    for d in (stale, live, other):
        d.mkdir()
    assert remove_stale_partials(tmp_path / "ds") == [stale]
    assert not stale.exists() and live.exists() and other.exists()


def test_sigterm_cleans_up_like_ctrl_c(tmp_path):
    out = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "generate", "peg", "--frames", "400",
                             "--size", "160x120", "--out", str(out), "--quiet"],
                            stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 120
    while not list(tmp_path.glob(".ds.partial-*")) and time.monotonic() < end and proc.poll() is None:
        time.sleep(0.2)
    assert proc.poll() is None, proc.stderr.read()
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "terminated" in err
    assert not out.exists() and not list(tmp_path.glob(".ds.*"))
