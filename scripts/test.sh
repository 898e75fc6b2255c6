#!/usr/bin/env bash
# Every check: lint, layer rule, then the whole pytest suite.
set -euo pipefail
cd "$(dirname "$0")/.."
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
scripts/lint.sh
.venv/bin/python -m pytest -q "$@"
