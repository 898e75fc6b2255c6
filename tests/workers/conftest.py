"""Fixtures of the worker tests: an in-memory service and a client on it."""

from __future__ import annotations

import pytest
from worker_fakes import FakeService

from workers.client import ServiceClient


@pytest.fixture
def service() -> FakeService:
    svc = FakeService()
    svc.add_robot(1, [1.0, 1.1, 0.9])
    return svc


@pytest.fixture
def client(service: FakeService) -> ServiceClient:
    return ServiceClient(service.client(), token=service.token, timeout_s=2.0)
