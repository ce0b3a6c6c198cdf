#!/usr/bin/env bash
# One-time, idempotent set-up: headless GL, headless Chromium (report test), a virtual
# environment, the CPU torch wheel, and rlaif (editable) with its test extras. Sourced by run.sh and test.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${RLAIF_VENV:-$ROOT/.venv}"
PYTHON="${PYTHON:-python3}"

# 1. Headless OpenGL for MuJoCo (OSMesa). EGL machines with a GPU can skip it.
if ! ldconfig -p 2>/dev/null | grep -q 'libOSMesa\.so'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "[setup] installing libosmesa6 (headless OpenGL)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null
  else
    echo "[setup] OSMesa is missing; install it with:  sudo apt-get install -y libosmesa6" >&2
    exit 1
  fi
fi

# 1b. Headless Chromium for the report test (tests/test_pipeline.py); optional for everything else.
if ! command -v chromedriver >/dev/null || ! { command -v chromium >/dev/null || command -v chromium-browser >/dev/null; }; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "[setup] installing chromium and chromium-driver (the report test's headless browser)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null
  else
    echo "[setup] chromium/chromium-driver missing: the report test will fail; install them with:" \
         " sudo apt-get install -y chromium chromium-driver" >&2
  fi
fi

# 2. The virtual environment.
if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check -q)

# 3. torch first, pinned to the CPU wheel on this machine's disk, so that no
#    dependency pulls a multi-GB CUDA build.
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  echo "[setup] installing torch==2.13.0 (CPU)"
  "${PIP[@]}" install "torch==2.13.0" 2>&1 | grep -v "is ignored: it is neither" || true
  "$VENV/bin/python" -c "import torch" || { echo "[setup] torch failed to install" >&2; exit 1; }
fi

# 4. rlaif itself, reinstalled when pyproject.toml changes.
STAMP="$VENV/.rlaif-installed"
HASH="$(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$HASH" ]; then
  echo "[setup] installing rlaif and its dependencies"
  "${PIP[@]}" install -e "$ROOT[test]" 2>&1 | grep -v "is ignored: it is neither" || true
  "$VENV/bin/python" -c "import rlaif, rlaif_recipes, torchrl, metaworld, cv2" || { echo "[setup] install failed" >&2; exit 1; }
  echo "$HASH" > "$STAMP"
fi

export MUJOCO_GL="${MUJOCO_GL:-osmesa}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-osmesa}"
