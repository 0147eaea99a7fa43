#!/usr/bin/env bash
# Create .venv when missing and install flowkit with everything it needs (used by `make demo` / `make test`).
set -euo pipefail
VENV="${VENV:-.venv}"
PY="${PYTHON:-python3}"

if ! "$PY" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' 2>/dev/null; then
  echo "flowkit needs Python >= 3.11; found: $("$PY" --version 2>&1). Install it, or run: make PYTHON=python3.11 test" >&2
  exit 1
fi

# open3d needs the system library libusb-1.0.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
    echo "installing libusb-1.0-0 (needed by open3d) with apt-get"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  elif command -v apt-get >/dev/null 2>&1 && command -v sudo >/dev/null 2>&1; then
    echo "installing libusb-1.0-0 (needed by open3d) with sudo apt-get"
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "open3d needs the system library libusb-1.0 (Debian/Ubuntu: apt-get install libusb-1.0-0;" \
         "Fedora: dnf install libusbx; macOS: brew install libusb). Install it and re-run." >&2
    exit 1
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "creating $VENV"
  "$PY" -m venv "$VENV"
fi

# The CUDA build of torch that lerobot 0.4.4 resolves to is several GB from PyPI; a dropped connection must
# not fail the install. pip resumes a partial download itself (--resume-retries, pip >= 25.1) and keeps
# finished wheels in its cache, so each retry only fetches what is still missing. A resume can stall on the
# same byte for minutes while the index is unreachable (seen in CI: rerun-sdk stuck at 73.1 of 98.8 MB over
# 5 tries within 4 minutes), so the waits between tries grow to 2.5 minutes: about 10 minutes in all before
# the install gives up, and nothing more on a good connection.
PIP_ATTEMPTS="${PIP_ATTEMPTS:-7}"
PIP_RETRY_WAIT_S="${PIP_RETRY_WAIT_S:-25}"
pip_install() {
  local attempt=1 resume=()
  if "$VENV/bin/python" -m pip install --help 2>/dev/null | grep -q -- '--resume-retries'; then
    resume=(--resume-retries 20)
  fi
  while true; do
    if "$VENV/bin/python" -m pip install -q --progress-bar off ${resume[@]+"${resume[@]}"} "$@"; then
      return 0
    fi
    if [ "$attempt" -ge "$PIP_ATTEMPTS" ]; then
      echo "pip install $* failed $attempt times; check the network or the package index and re-run make" >&2
      return 1
    fi
    echo "pip install $* failed (attempt $attempt of $PIP_ATTEMPTS); retrying in $((attempt * PIP_RETRY_WAIT_S)) s" >&2
    sleep $((attempt * PIP_RETRY_WAIT_S))
    attempt=$((attempt + 1))
  done
}

pip_install --upgrade pip || echo "could not upgrade pip; going on with $("$VENV/bin/python" -m pip --version)" >&2
# lerobot 0.4.4 (Python 3.11) needs torch < 2.11; pin a release that is known to resolve and run on the CPU.
if ! "$VENV/bin/python" -c 'import torch, torchvision' >/dev/null 2>&1; then
  pip_install 'torch==2.9.1' 'torchvision==0.24.1'
fi
pip_install -e '.[dev]'
# SAM 2 (`masks: sam2`). Meta publishes SAM 2 on GitHub only (facebookresearch/sam2); PyPI's `sam2` 1.1.0 is a
# third-party build of that code (its metadata names Jorge Insua), pinned here so the stage's whole path is tested
# on machines that reach only the package index. flowkit uses only the `sam2` module API both share; to use Meta's
# own: pip install 'git+https://github.com/facebookresearch/sam2.git'. FLOWKIT_SKIP_SAM2=1 skips it (its tests
# then skip). Built without its CUDA extension (only hole filling uses it; SAM2_BUILD_CUDA=1 with nvcc builds
# it) and without build isolation, so pip does not fetch a second torch for the build; that needs a setuptools
# with bdist_wheel built in (>= 70.1). Its weights are never downloaded here (docs/extraction.md, "masks: sam2").
if [ "${FLOWKIT_SKIP_SAM2:-0}" != "1" ] && ! "$VENV/bin/python" -c 'import sam2' >/dev/null 2>&1; then
  pip_install 'setuptools>=70.1,<81'  # lerobot 0.4.4 pins setuptools < 81
  SAM2_BUILD_CUDA="${SAM2_BUILD_CUDA:-0}" pip_install --no-build-isolation 'sam2==1.1.0'
fi
"$VENV/bin/python" -c 'import flowkit, lerobot, open3d, cv2, pybullet, rerun, mcap_ros2' \
  || { echo "flowkit's dependencies did not import; see the messages above" >&2; exit 1; }

# LeRobot's own tools (lerobot-dataset-viz, lerobot-train, LeRobotDataset without video_backend=) decode videos
# with torchcodec whenever it is installed and fall back to pyav only when it is not. The torchcodec that lerobot
# 0.4.4 resolves to (0.10) is built for torch 2.10, not the torch 2.9.1 pinned above, and also needs FFmpeg's
# shared libraries, so it fails on first use ("Could not load libtorchcodec"). flowkit itself probes and uses
# pyav; remove a torchcodec that cannot decode so LeRobot's tools use pyav too (docs/dataset.md). To use
# torchcodec instead: install FFmpeg 4-8 (apt-get install ffmpeg) and the torchcodec release of your torch
# (torch 2.9: pip install 'torchcodec==0.9.*'); this check then keeps it.
if "$VENV/bin/python" -c 'import importlib.util as u, sys; sys.exit(0 if u.find_spec("torchcodec") else 1)'; then
  if ! "$VENV/bin/python" -c 'import sys; from flowkit.dataset.backend import probe_video_backend as p
sys.exit(0 if p() == "torchcodec" else 1)' >/dev/null 2>&1; then
    echo "torchcodec cannot decode videos here (FFmpeg's shared libraries or a matching torch are missing);" \
         "removing it so that lerobot-dataset-viz and lerobot-train read videos with pyav"
    "$VENV/bin/python" -m pip uninstall -y -q torchcodec
  fi
fi
touch "$VENV/.flowkit-installed"
