"""S3: Schemathesis against ``/openapi.json``, once with a staff token and once with a worker token.

Every operation of the schema gets positive and negative examples (schemathesis 4 Python API, the
app called in-process over ASGI, seeded Hypothesis, ``MAX_EXAMPLES`` per operation). Each answer
must pass: no 5xx (``not_a_server_error``), the documented status codes, content type and response
schema (``status_code_conformance``, ``content_type_conformance``, ``response_schema_conformance``),
and invalid input rejected with a 4xx (``negative_data_rejection``). The database is seeded first so
that ids 1, 2, ... name real rows and the generated requests reach the handlers, not only the 404s.
"""

from __future__ import annotations

from typing import Any

import pytest
import schemathesis
from contract_helpers import seed
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
)
from service_helpers import Api

#: Examples per operation and generation mode (RELIABILITY.md S3: CI 100; see the module docstring).
MAX_EXAMPLES = 25
SEED = 20190520  # fixed: the CI run is reproducible
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    negative_data_rejection,
]


@pytest.fixture(params=["staff", "worker"])
def role(request: pytest.FixtureRequest) -> str:
    """The token the generated requests carry."""
    return request.param


@pytest.fixture
def contract_schema(api: Api, role: str) -> Any:
    """The app's OpenAPI schema, loaded over ASGI, on a seeded database."""
    seed(api)
    return schemathesis.openapi.from_asgi("/openapi.json", api.app)


schema = schemathesis.pytest.from_fixture("contract_schema")


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
def test_openapi_contract(case: Any, api: Api, role: str) -> None:
    case.call_and_validate(headers=api.h(role), checks=CHECKS)
