"""R10: SQLite embedded mode. Every new connection has WAL, busy_timeout >= 5000 and foreign keys on;
write transactions take the write lock at once (``BEGIN IMMEDIATE``); a held lock makes writers wait,
never answer 5xx."""

from __future__ import annotations

import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
from contract_helpers import seed
from service_helpers import Api, trial_body
from sqlalchemy import event, text

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])


def _pragmas(dbapi_connection: Any) -> dict[str, Any]:
    cur = dbapi_connection.cursor()
    try:
        return {
            "journal_mode": cur.execute("PRAGMA journal_mode").fetchone()[0],
            "busy_timeout": cur.execute("PRAGMA busy_timeout").fetchone()[0],
            "foreign_keys": cur.execute("PRAGMA foreign_keys").fetchone()[0],
        }
    finally:
        cur.close()


def _ok(p: dict[str, Any]) -> bool:
    return (
        str(p["journal_mode"]).lower() == "wal" and int(p["busy_timeout"]) >= 5000 and p["foreign_keys"] == 1
    )


def test_every_new_connection_of_both_engines_has_the_pragmas(api: Api) -> None:
    db = api.ctx.db
    for engine in (db.write_engine, db.read_engine):
        engine.dispose()
        conns = [engine.connect() for _ in range(6)]  # all open at once: six new connections
        try:
            seen = [_pragmas(c.connection.dbapi_connection) for c in conns]
        finally:
            for c in conns:
                c.close()
        assert len({id(c) for c in conns}) == 6
        assert all(_ok(p) for p in seen), seen


def test_connections_opened_while_serving_have_the_pragmas(api: Api) -> None:
    db = api.ctx.db
    recorded: list[dict[str, Any]] = []
    lock = threading.Lock()

    def record(dbapi_connection: Any, _record: Any) -> None:  # runs after the app's own connect hook
        p = _pragmas(dbapi_connection)
        with lock:
            recorded.append(p)

    engines = {id(db.write_engine): db.write_engine, id(db.read_engine): db.read_engine}.values()
    for engine in engines:
        event.listen(engine, "connect", record)
        engine.dispose()
    try:
        seeded = seed(api)

        def worker(i: int) -> list[int]:
            codes = [api.get("/api/v1/campaigns", role="staff").status_code]
            body = trial_body(seeded.grant, 100 + i, 0.5)
            codes.append(
                api.post(f"/api/v1/claims/{seeded.claim_id}/trials", body, role="worker").status_code
            )
            codes.append(api.get(f"/api/v1/robots/{seeded.robot_id}/trials").status_code)
            return codes

        with ThreadPoolExecutor(8) as pool:
            codes = [c for cs in pool.map(worker, range(16)) for c in cs]
    finally:
        for engine in engines:
            event.remove(engine, "connect", record)
    assert all(c < 500 for c in codes), codes
    assert len(recorded) >= 2, "expected the server to open new connections"
    assert all(_ok(p) for p in recorded), recorded


def test_write_transactions_take_the_lock_at_once(api: Api, db_url: str) -> None:
    path = db_url.removeprefix("sqlite:///")
    inside, release = threading.Event(), threading.Event()

    def hold(session: Any) -> int:
        session.execute(text("SELECT 1"))  # a read only: a deferred BEGIN would hold no write lock yet
        inside.set()
        assert release.wait(10)
        return 1

    t = threading.Thread(target=lambda: api.ctx.db.write(hold))
    t.start()
    try:
        assert inside.wait(10)
        other = sqlite3.connect(path, timeout=0, isolation_level=None)
        try:
            with pytest.raises(sqlite3.OperationalError, match="locked"):
                other.execute("BEGIN IMMEDIATE")
        finally:
            other.close()
        # WAL: readers are not blocked by the writer
        assert api.ctx.db.read(lambda s: s.execute(text("SELECT 1")).scalar_one()) == 1
    finally:
        release.set()
        t.join(10)


def test_a_held_write_lock_makes_requests_wait_not_fail(api: Api, db_url: str) -> None:
    seeded = seed(api)
    path = db_url.removeprefix("sqlite:///")
    blocker = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    blocker.execute("BEGIN IMMEDIATE")
    timer = threading.Timer(0.8, blocker.rollback)
    t0 = time.monotonic()
    timer.start()
    try:
        body = trial_body(seeded.grant, 1, 0.5)
        r = api.post(f"/api/v1/claims/{seeded.claim_id}/trials", body, role="worker")
    finally:
        timer.join()
        blocker.close()
    assert r.status_code == 201, r.text
    assert time.monotonic() - t0 >= 0.7  # it waited for the lock (busy_timeout), then succeeded
