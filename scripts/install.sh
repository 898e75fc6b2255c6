#!/usr/bin/env bash
# Create .venv and install fabloop with its dev extras (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${1:-python3}"
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[dev]'
