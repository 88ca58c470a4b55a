#!/usr/bin/env bash
# Sets up a fresh machine: the system library open3d needs, a virtual environment in .venv, and this
# package (editable) with its pinned dependencies. Safe to run again; it then installs nothing new.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q "libusb-1.0.so"; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = "0" ]; then
    echo "[setup] installing libusb-1.0 (needed by open3d)"
    apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "[setup] warning: libusb-1.0 not found and cannot install it here; open3d may fail to import" >&2
  fi
fi

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PYTHON --version)"
  "$PYTHON" -m venv .venv
fi
echo "[setup] installing atlasgs_ns (editable: edits to this checkout take effect at once) and pinned dependencies"
.venv/bin/python -m pip install -q --disable-pip-version-check -c requirements/lock.txt -e ".[test]" 2>&1 \
  | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import atlasgs_ns, nerfstudio, gsplat, open3d, pycolmap" \
  && echo "[setup] ok: $(.venv/bin/python -c 'import torch, nerfstudio; print("torch", torch.__version__, "nerfstudio", nerfstudio.__version__ if hasattr(nerfstudio, "__version__") else "1.1.5")')"
