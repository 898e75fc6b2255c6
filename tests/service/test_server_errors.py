"""An unexpected exception is a 500 ErrorBody on a connection that stays open (issue 14 item 8, L8)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import httpx
import pytest
from service_helpers import make_settings

from fabloop.local import serve_in_thread
from service.main import create_app


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_a_500_keeps_the_keep_alive_connection(sqlite_template: Path, tmp_path: Path) -> None:
    db = tmp_path / "fabloop.db"
    shutil.copy(sqlite_template, db)
    app = create_app(make_settings(f"sqlite:///{db}"))

    def boom() -> None:
        raise RuntimeError("a bug")

    app.add_api_route("/boom", boom)  # a route with a bug, as any route could have one
    records = _Records()
    for name in ("uvicorn.error", "service.main"):
        logging.getLogger(name).addHandler(records)
    try:
        with serve_in_thread(app, lifespan="off") as url:
            for name in ("uvicorn.error",):  # uvicorn's logging set-up replaced the handlers
                logging.getLogger(name).addHandler(records)
            with httpx.Client(base_url=url, timeout=10) as client:
                r = client.get("/boom")
                assert r.status_code == 500 and r.json() == {
                    "code": "internal_error",
                    "message": "internal server error",
                }
                assert r.headers.get("connection", "").lower() != "close"
                for _ in range(3):  # the next requests reuse the connection, none is reset
                    assert client.get("/health").status_code == 200
    finally:
        for name in ("uvicorn.error", "service.main"):
            logging.getLogger(name).removeHandler(records)
    messages = [rec.getMessage() for rec in records.records]
    assert "unhandled error" in messages  # logged once, by us, with its traceback
    assert not [m for m in messages if "Exception in ASGI application" in m]
    logged = next(rec for rec in records.records if rec.getMessage() == "unhandled error")
    assert logged.exc_info is not None and "a bug" in str(logged.exc_info[1])


@pytest.mark.parametrize("path", ["/boom"])
def test_the_answer_is_the_same_in_process(sqlite_template: Path, tmp_path: Path, path: str) -> None:
    from fastapi.testclient import TestClient

    db = tmp_path / "fabloop.db"
    shutil.copy(sqlite_template, db)
    app = create_app(make_settings(f"sqlite:///{db}"))
    app.add_api_route(path, lambda: 1 / 0)
    with TestClient(app, raise_server_exceptions=False) as client:
        r = client.get(path)
    assert r.status_code == 500 and r.json()["code"] == "internal_error"
