#!/usr/bin/env bash
# Set up mgslam on a fresh machine: Debian's libusb-1.0-0 (open3d needs it) where missing, and a
# virtual environment at .venv with the package and its test extras, at the exact versions of
# constraints.txt (tools/refresh_constraints.sh renews them). Idempotent and quick when done.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "setup: installing libusb-1.0-0 (needed by open3d)" >&2
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    $SUDO apt-get install -y libusb-1.0-0 >/dev/null 2>&1 \
        || { $SUDO apt-get update >/dev/null && $SUDO apt-get install -y libusb-1.0-0 >/dev/null; }
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv

stamp=.venv/.mgslam-installed
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "setup: installing mgslam and its dependencies into .venv (first time: several minutes)" >&2
    .venv/bin/python -m pip install -q --upgrade pip
    # torch first, pinned: these builds lie on this machine's disk (a CUDA build that runs on the CPU)
    .venv/bin/python -m pip install -q -c constraints.txt torch==2.14.1 torchvision==0.29.1
    .venv/bin/python -m pip install -q -c constraints.txt -e ".[test]"
    echo "$want" > "$stamp"
fi

# the mapper's C++ compositor, compiled once into torch's extension cache (seconds when built);
# where it cannot be built mapping keeps the slower pure-torch compositor
.venv/bin/python -m mgslam.mapping.native 2>&1 | grep -v "No CUDA runtime" >&2 || true
