"""Importing any module of ours changes nothing process-wide: not the environment, not
``sys.modules["triton"]`` (the LLVM guard, set only by ``vision.torch_env.import_torch``), not
torch's thread count. Process-wide set-up happens only in functions that say so."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "calibration", "tracking", "vision", "evaluation", "synthetic", "pipeline")

PROBE = r"""
import importlib, json, os, pkgutil, sys
import torch
import cv2  # noqa: F401  (OpenCV's own loader appends to LD_LIBRARY_PATH when imported: not ours)
before = {"env": dict(os.environ), "triton": "triton" in sys.modules, "threads": torch.get_num_threads()}
names = []
for pkg in PACKAGES:
    mod = importlib.import_module(pkg)
    names.append(pkg)
    for info in pkgutil.walk_packages(mod.__path__, prefix=pkg + "."):
        if info.name.endswith("__main__"):
            continue
        importlib.import_module(info.name)
        names.append(info.name)
after = {"env": dict(os.environ), "triton": "triton" in sys.modules, "threads": torch.get_num_threads()}
changed_env = {k: (before["env"].get(k), after["env"].get(k)) for k in set(before["env"]) | set(after["env"])
               if before["env"].get(k) != after["env"].get(k)}
print(json.dumps({"modules": len(names), "env": changed_env, "triton": [before["triton"], after["triton"]],
                  "threads": [before["threads"], after["threads"]]}))
"""


def test_importing_every_module_changes_nothing_process_wide():
    code = f"PACKAGES = {PACKAGES!r}\n" + PROBE
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["modules"] > 60
    assert res["env"] == {}, res["env"]
    assert res["triton"][1] == res["triton"][0], "an import touched sys.modules['triton']"
    assert res["threads"][1] == res["threads"][0]


def test_the_command_line_starts_without_the_heavy_libraries():
    # every `asap` command pays for what the CLI imports at start-up: scipy and filterpy (the
    # tracker) took ~1.5 s of it, torch and mujoco more; each command imports its own
    code = ("import sys; import pipeline.cli.main as m; m.build_parser(); "
            "print(' '.join(k for k in ('scipy', 'filterpy', 'torch', 'mujoco', 'open3d', 'ultralytics') if k in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "", f"imported at start-up: {out.stdout.strip()}"


def test_the_command_line_lets_openmp_threads_sleep_unless_told_otherwise():
    # spinning OpenMP threads took the shared cores from the working ones (vision/torch_env.py);
    # `asap` sets the policy before any command imports torch, and leaves a user's own choice
    code = ("import os, pipeline.cli.main as m\n"
            "try:\n    m.main(['--help'])\nexcept SystemExit:\n    pass\n"
            "import sys; print('POLICY', os.environ.get('OMP_WAIT_POLICY'), 'torch' in sys.modules)")
    for preset, want in ((None, "PASSIVE"), ("ACTIVE", "ACTIVE")):
        env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        if preset:
            env["OMP_WAIT_POLICY"] = preset
        out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
        assert out.returncode == 0, out.stderr[-2000:]
        assert out.stdout.strip().splitlines()[-1] == f"POLICY {want} False"
