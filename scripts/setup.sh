#!/usr/bin/env bash
# Idempotent set-up of a fresh machine: system packages, the venv with the pinned stack, the
# headless OpenCV swap (last), and the project in editable mode. Skips work already done: the
# venv is reused while requirements.txt and pyproject.toml are unchanged (a stamp holds their hash).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3.11}

# --- system packages: libusb for open3d, Mesa EGL/OSMesa for headless MuJoCo -----------------
need=()
for pkg in libusb-1.0-0 libegl1 libgl1-mesa-dri libosmesa6; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
    echo "setup: installing system packages: ${need[*]}"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi

# --- python venv ------------------------------------------------------------------------------
stamp="$VENV/.asap-stamp"
want=$(cat requirements.txt pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    exit 0
fi
echo "setup: building $VENV (a few minutes on a fresh machine)"
# pip warns once per package about this machine's extra index folders; drop only those lines
pip_q() { "$VENV/bin/pip" "$@" 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }; }
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
pip_q install -q --upgrade pip wheel setuptools
pip_q install -q -r requirements.txt
pip_q install -q --no-deps -e .
# ultralytics and trackeval pull the GUI OpenCV; both builds write cv2/, so the headless one is
# force-reinstalled last, at the same version (never `pip uninstall opencv-python`).
cvver=$("$VENV/bin/python" -c "import importlib.metadata as m; print(m.version('opencv-python'))" 2>/dev/null || true)
if [ -n "$cvver" ]; then
    pip_q install -q --force-reinstall --no-deps "opencv-python-headless==$cvver"
else
    pip_q install -q "opencv-python-headless"
fi
YOLO_CONFIG_DIR="${TMPDIR:-/tmp}/asap-setup-yolo" YOLO_OFFLINE=1 "$VENV/bin/python" -c "import cv2, torch, torchvision, ultralytics, open3d, mujoco, filterpy, lap, trackeval, pycocotools, cryptography, hypothesis; print('setup: stack imports ok, cv2', cv2.__version__)"
echo "$want" > "$stamp"
