#!/usr/bin/env bash
# The paper-scale contextual HPC-BBO campaign through the service (docs/algorithm.md §3: 21 wafers × 5 robots ×
# 50 controller trials, full 401-step episodes), one server on SQLite and 2 simulation workers, timed.
# The results report goes to docs/results/paper_scale/ (README.md, best_so_far.png, summary.json); the
# database, logs, export and CSVs to runs/paper_scale/<UTC time>/.
#
#   scripts/paper_scale.sh                       # in the foreground
#   nohup scripts/paper_scale.sh > runs/paper_scale.log 2>&1 &   # in the background
# Extra arguments go to `fabloop demo`, e.g. `--wafers 6` for a shorter faithful part.
set -euo pipefail
cd "$(dirname "$0")/.."
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
RUN_DIR="runs/paper_scale/$(date -u +%Y%m%dT%H%M%SZ)"
exec .venv/bin/fabloop demo --preset paper --no-live --run-dir "$RUN_DIR" \
    --report-dir docs/results/paper_scale "$@"
