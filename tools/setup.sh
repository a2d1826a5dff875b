#!/usr/bin/env bash
# Sets up vat on a fresh Debian/Ubuntu machine: system libraries Open3D needs, a virtual
# environment in .venv, the package with its dev extras, and a check that exactly one
# OpenCV (the contrib build) is importable.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

need_apt=()
for pkg in libusb-1.0-0 libgomp1 libgl1 libegl1 libvulkan1 mesa-vulkan-drivers; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
    echo "setup: installing system packages: ${need_apt[*]}"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv"
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
echo "setup: installing vat and its dependencies"
.venv/bin/python -m pip install -q -e ".[dev]"

# OCR packages pull opencv-python-headless, which would shadow the contrib build: keep one.
if .venv/bin/python -m pip show -q opencv-python-headless >/dev/null 2>&1 || \
   .venv/bin/python -m pip show -q opencv-python >/dev/null 2>&1; then
    echo "setup: removing a second OpenCV build and restoring opencv-contrib-python-headless"
    .venv/bin/python -m pip uninstall -y -q opencv-python-headless opencv-python || true
    .venv/bin/python -m pip install -q --force-reinstall --no-deps opencv-contrib-python-headless
fi
.venv/bin/python -c "import cv2; cv2.aruco.ArucoDetector; cv2.SIFT_create(); cv2.fisheye.initUndistortRectifyMap; print('setup: OpenCV', cv2.__version__, 'with contrib modules')"
touch .venv/.installed
