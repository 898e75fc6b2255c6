"""How ``Database.read`` reads on PostgreSQL: in autocommit, each statement on its own snapshot (no
BEGIN and ROLLBACK round trips); a write through a read session is refused, nothing written;
``Database.snapshot`` still holds one snapshot for all its statements. And a claim of a robot with no
trials answers an empty trial list without reading the trial table."""

from __future__ import annotations

import pytest
from service_helpers import Api, small_campaign, trial_body
from sqlalchemy import event, text
from sqlalchemy.orm import Session

from service.db import ReadOnlyViolation

pytestmark = pytest.mark.parametrize("backend", ["postgresql"])

# now() is the start time of the transaction: equal across the statements of one transaction, later
# for a statement that starts after pg_sleep in autocommit.
_CLOCK = text("SELECT now()")
_PAUSE = text("SELECT pg_sleep(0.02)")


def _two_clocks(session: Session) -> tuple[object, object]:
    first = session.execute(_CLOCK).scalar_one()
    session.execute(_PAUSE)
    return first, session.execute(_CLOCK).scalar_one()


def test_a_read_runs_each_statement_in_its_own_transaction(api: Api) -> None:
    first, second = api.ctx.db.read(_two_clocks)
    assert second > first  # type: ignore[operator]


def test_a_snapshot_still_reads_in_one_transaction(api: Api) -> None:
    with api.ctx.db.snapshot() as session:
        first, second = _two_clocks(session)
        level = session.execute(text("SHOW transaction_isolation")).scalar_one()
    assert first == second
    assert level == "repeatable read"
    # The pooled connection went back to autocommit reads and READ COMMITTED writes.
    a, b = api.ctx.db.read(_two_clocks)
    assert b > a  # type: ignore[operator]
    level = api.ctx.db.write(lambda s: s.execute(text("SHOW transaction_isolation")).scalar_one())
    assert level == "read committed"


@pytest.mark.parametrize(
    "statement",
    [
        "UPDATE campaign SET name = 'renamed'",
        "DELETE FROM campaign",
        "INSERT INTO worker (name, created_at, last_seen_at) VALUES ('x', now(), now())",
    ],
)
def test_a_write_through_a_read_session_is_refused_and_nothing_written(api: Api, statement: str) -> None:
    r = api.post("/api/v1/campaigns", small_campaign(name="kept"))
    assert r.status_code == 201, r.text
    with pytest.raises(ReadOnlyViolation):
        api.ctx.db.read(lambda s: s.execute(text(statement)))
    names = api.ctx.db.read(lambda s: list(s.execute(text("SELECT name FROM campaign")).scalars()))
    workers = api.ctx.db.read(lambda s: s.execute(text("SELECT count(*) FROM worker")).scalar_one())
    assert names == ["kept"]
    assert workers == 0


def test_a_fresh_robot_is_granted_with_no_trial_read_and_a_reclaimed_one_with_its_trials(api: Api) -> None:
    r = api.post("/api/v1/campaigns", small_campaign(name="grants", strategy="random", wafer_capacity=3))
    assert r.status_code == 201, r.text
    statements: list[str] = []

    def record(_conn: object, _cursor: object, statement: str, *_args: object) -> None:
        statements.append(statement)

    engine = api.ctx.db.write_engine
    event.listen(engine, "before_cursor_execute", record)
    try:
        r = api.post("/api/v1/claims", {"worker_name": "w1"}, role="worker")
        assert r.status_code == 201, r.text
        grant = r.json()
        assert grant["trials"] == []
        # The robot's trial list is the only statement that selects trial rows (``robot_trials``).
        assert not [s for s in statements if s.lstrip().startswith("SELECT controller_trial.")]
        body = trial_body(grant, 0, 1.5)
        r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", body, role="worker")
        assert r.status_code == 201, r.text
        r = api.post(
            f"/api/v1/claims/{grant['claim_id']}/release",
            {"epoch": grant["epoch"], "reason": "x"},
            role="worker",
        )
        assert r.status_code == 200, r.text
        r = api.post(
            "/api/v1/claims",
            {"worker_name": "w1", "campaign_id": grant["robot"]["campaign_id"]},
            role="worker",
        )
        assert r.status_code == 201, r.text
    finally:
        event.remove(engine, "before_cursor_execute", record)
    again = r.json()
    same = again["robot"]["id"] == grant["robot"]["id"]
    assert same, "the released robot (fewest failures, oldest) is claimed again"
    assert [t["reward"] for t in again["trials"]] == [1.5]
