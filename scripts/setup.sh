#!/usr/bin/env bash
# Sets up everything torchrl_core needs on a fresh Debian/Ubuntu machine, idempotently:
# Debian's libosmesa6 (offscreen MuJoCo rendering), a virtual environment in .venv, torch 2.13.0
# (CPU build) first, then the package and its pinned dependencies (constraints.txt).
# Usage: source scripts/setup.sh   (or bash scripts/setup.sh)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${TORCHRL_CORE_VENV:-$ROOT/.venv}"
PYTHON="${PYTHON:-python3}"

if ! ldconfig -p 2>/dev/null | grep -q libOSMesa; then
  echo "[setup] installing libosmesa6 (offscreen OpenGL for MuJoCo)"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libosmesa6 >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating virtual environment $VENV"
  "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check -q)
# torch first, exactly 2.13.0: any other spec makes pip fetch a multi-GB CUDA build.
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null; then
  echo "[setup] installing torch 2.13.0"
  "${PIP[@]}" install torch==2.13.0
fi
STAMP="$VENV/.torchrl_core_installed"
if [ ! -f "$STAMP" ] || [ "$ROOT/pyproject.toml" -nt "$STAMP" ] || [ "$ROOT/constraints.txt" -nt "$STAMP" ]; then
  echo "[setup] installing torchrl_core and its pinned dependencies"
  "${PIP[@]}" install -c "$ROOT/constraints.txt" -e "$ROOT[test,all,docs]"
  touch "$STAMP"
fi
export MUJOCO_GL="${MUJOCO_GL:-osmesa}"
export PATH="$VENV/bin:$PATH"
