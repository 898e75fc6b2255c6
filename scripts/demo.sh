#!/usr/bin/env bash
# The main job on the embedded SQLite default.
set -euo pipefail
cd "$(dirname "$0")/.."
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
exec .venv/bin/fabloop demo "$@"
