"""A token sent in a query string never reaches the access log in plain text (issue 14 point 9)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import httpx
import pytest
from service_helpers import add_tokens, make_settings

from fabloop.local import serve_in_thread
from service.log_redaction import REDACTED, redact_path
from service.main import create_app

TOKEN = "fbl_" + "A1b2-C3d4_" * 4


@pytest.mark.parametrize(
    ("path", "expected"),
    [
        (f"/api/v1/campaigns?token={TOKEN}", f"/api/v1/campaigns?token={REDACTED}"),
        ("/x?access_token=abc&page=2", f"/x?access_token={REDACTED}&page=2"),
        (f"/x?q={TOKEN}", f"/x?q={REDACTED}"),  # a token under any name
        ("/x?API_KEY=1&csrf=2&limit=50", f"/x?API_KEY={REDACTED}&csrf={REDACTED}&limit=50"),
        (f"/x/{TOKEN}/y", f"/x/{REDACTED}/y"),
        ("/api/v1/campaigns/3/trials?after=10&limit=100", "/api/v1/campaigns/3/trials?after=10&limit=100"),
        ("/health", "/health"),
    ],
)
def test_redact_path(path: str, expected: str) -> None:
    assert redact_path(path) == expected


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_a_served_app_logs_requests_with_the_token_redacted(sqlite_template: Path, tmp_path: Path) -> None:
    db = tmp_path / "fabloop.db"
    shutil.copy(sqlite_template, db)
    app = create_app(make_settings(f"sqlite:///{db}"))
    staff = add_tokens(app)["staff"]
    lines = _Lines()
    access = logging.getLogger("uvicorn.access")
    try:
        with serve_in_thread(app, lifespan="off", access_log=True) as url:
            access.addHandler(lines)  # after uvicorn's logging set-up, which replaces the handlers
            r = httpx.get(f"{url}/api/v1/campaigns", params={"token": staff}, timeout=10)
            assert r.status_code == 401  # a query-string token is not a credential
            ok = httpx.get(f"{url}/api/v1/campaigns?limit=5", headers={"Authorization": f"Bearer {staff}"})
            assert ok.status_code == 200
    finally:
        access.removeHandler(lines)
    logged = "\n".join(lines.lines)
    assert staff not in logged
    assert f"/api/v1/campaigns?token={REDACTED}" in logged and "/api/v1/campaigns?limit=5" in logged
