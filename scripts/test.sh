#!/usr/bin/env bash
# Every check: lint, layer rule, then the whole pytest suite.
#
# The suite runs in two parts: every test not marked `serial`, spread over FABLOOP_TEST_PROCESSES
# pytest processes (pytest-xdist; default: one per core, at most 2), a test file per process at a
# time; then the `serial` tests alone (the chaos test restarts the shared PostgreSQL, which would
# break the other process's tests). Arguments go to both parts; with arguments that select tests
# (e.g. `scripts/test.sh tests/optimizer`), a part that selects none is not an error.
set -euo pipefail
cd "$(dirname "$0")/.."
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
scripts/lint.sh
cores=$(getconf _NPROCESSORS_ONLN 2>/dev/null || echo 1)
processes=${FABLOOP_TEST_PROCESSES:-$((cores < 2 ? 1 : 2))}
status=0
.venv/bin/python -m pytest -q -n "$processes" --dist loadfile -m "not serial" "$@" || status=$?
[[ $status -eq 5 ]] && status=0  # no test selected
if [[ $status -ne 0 ]]; then exit "$status"; fi
.venv/bin/python -m pytest -q -m serial "$@" || status=$?
[[ $status -eq 5 ]] && status=0
exit "$status"
