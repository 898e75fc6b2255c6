#!/usr/bin/env bash
# Static checks: ruff (lint and format), the type checker (mypy, config in pyproject.toml) and the
# layer rules (import-linter).
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/lint-imports
