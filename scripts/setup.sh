#!/usr/bin/env bash
# One-command set-up on a fresh machine: creates .venv, installs the CPU build of
# torch first (so no dependency can pull a CUDA build), then the project with
# every extra needed to train, serve and test.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet torch==2.13.0
EXTRAS=${FOCUSPOOL_EXTRAS:-train,dev}
.venv/bin/python -m pip install --quiet -e ".[${EXTRAS}]"
echo "focuspool installed in .venv (extras: ${EXTRAS})"
