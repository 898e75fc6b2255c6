#!/usr/bin/env bash
# Static checks: ruff (lint and format) and the layer rule (import-linter).
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/lint-imports
