#!/usr/bin/env bash
# Create (or bring up to date) ./.venv with dms-ray and its dev extra, at the exact versions of
# constraints.txt (the ones the test suite last passed with). Idempotent; safe to re-run: it
# reinstalls only when constraints.txt or pyproject.toml changed since the last setup.
# Refresh the pins with scripts/refresh-constraints.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${DMS_RAY_VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
stamp=$(cat constraints.txt pyproject.toml | sha256sum | cut -d' ' -f1)
if [ "$(cat "$VENV/.dms-ray-setup" 2>/dev/null)" != "$stamp" ] \
   || ! "$VENV/bin/python" -c "import dms_ray, torch, ray, diffusers, accelerate, mlflow, skimage, pytest, psutil, numba" 2>/dev/null; then
  "$VENV/bin/pip" install -q --upgrade pip
  # constraints.txt pins torch 2.13.0: the CPU build is on this machine's disk (a bare "torch"
  # from PyPI would pull a multi-GB CUDA build).
  "$VENV/bin/pip" install -q -c constraints.txt torch
  "$VENV/bin/pip" install -q -c constraints.txt -e ".[dev]"
  echo "$stamp" > "$VENV/.dms-ray-setup"
fi
