"""Fixtures of the service-contract tests (docs/reliability.md: S1-S4, R9, R10).

They reuse the service suite's fixtures rather than defining new ones: ``backend`` (SQLite and
PostgreSQL), ``db_url`` (a freshly migrated database per test), ``api`` (the app on a fake clock with
one token per role) and the per-run templates are loaded from ``tests/service/conftest.py`` under a
module name of their own, so both folders can be collected in one run.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

_SERVICE_TESTS = Path(__file__).resolve().parent.parent / "service"
if str(_SERVICE_TESTS) not in sys.path:
    sys.path.insert(0, str(_SERVICE_TESTS))  # service_helpers


def _load_service_conftest():
    name = "fabloop_service_tests_conftest"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, _SERVICE_TESTS / "conftest.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


_service = _load_service_conftest()

# Re-exported fixtures (pytest collects fixture objects found in a conftest's namespace).
sqlite_template = _service.sqlite_template
pg_template = _service.pg_template
backend = _service.backend
db_url = _service.db_url
api = _service.api
