#!/usr/bin/env bash
# The one install recipe: used by the Makefile and by both Dockerfiles.
# Env: VENV (default .venv; "system" installs into the current interpreter), PYTHON, TORCH_SPEC, EXTRAS (e.g.
# "test,ray": the Makefile's default, what CI installs).
set -euo pipefail
VENV="${VENV:-.venv}"
PYTHON="${PYTHON:-python3}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"
EXTRAS="${EXTRAS:-}"
if [ "$VENV" = "system" ]; then
  PY="$PYTHON"
else
  [ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
  PY="$VENV/bin/python"
fi
"$PY" -m pip install -q --upgrade pip
# torch first: its own spec decides CPU or CUDA build; the project's range is then already satisfied.
"$PY" -m pip install -q $TORCH_SPEC
if [ -n "$EXTRAS" ]; then
  "$PY" -m pip install -q -e ".[$EXTRAS]"
else
  "$PY" -m pip install -q -e .
fi
"$PY" -c "import torch, open3d, opengs_fusion; print('installed: torch', torch.__version__, '| open3d', open3d.__version__)"
# the C++ rasteriser and the native similarity are compiled once here (about a minute each on 2 cores, then
# cached), not at the first render or the first query; a failed build only means the pure-torch fallback
"$PY" -m opengs_fusion.native_build || true
