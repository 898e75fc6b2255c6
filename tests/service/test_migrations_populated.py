"""Schema upgrades keep a lab's data: every released revision's fixture upgraded to head on both databases.

A fixture (tests/fixtures/upgrade/REVISION.json, made by tests/upgrade_fixtures.py with the code of
that revision's era) is loaded into an empty database migrated to its revision, upgraded with
``fabloop db upgrade``, and then every row must be there with its meaning: the same values in every
column the fixture had, the value stated in :data:`NEW_COLUMNS` in every column added since, the same
campaign bests, trial rewards and controllers, claim states, tokens that still authenticate, dashboard
sessions that still sign in, and a campaign that goes on (a worker claims and posts, the next wafer is
planned). A deliberately broken migration leaves the fixture's database exactly as it was.
"""

from __future__ import annotations

import shutil
import textwrap
from datetime import datetime
from pathlib import Path
from typing import Any

import pg
import pytest
import upgrade_fixtures as uf
from fastapi.testclient import TestClient
from service_helpers import Api, make_settings, tune_robot
from sqlalchemy import create_engine, text
from typer.testing import CliRunner

from fabloop.cli import app as cli
from fabloop.cli import db as db_cli
from service import migrate
from service.clock import FakeClock
from service.main import create_app

REVISIONS = uf.revisions()
HEAD = REVISIONS[-1]
FIXTURED = [r for r in REVISIONS if uf.fixture_path(r).exists()]

#: Every column a migration added to an existing table, with the value the rows it found must get: the
#: value under which an old row means what it meant (an old token never expires...), or a function of
#: the old row giving it. A new migration that adds a column lists it here, or the populated-upgrade
#: test fails.
NEW_COLUMNS: dict[tuple[str, str], Any] = {
    ("api_token", "expires_at"): None,
    ("claim", "request_id"): None,  # an old claim was made without a request id
    ("campaign", "evaluators"): ["sim", "manual", "command"],  # any worker took any robot
    ("campaign", "max_failures"): 3,
    ("robot", "failures"): 0,  # no failure was counted before
    # what a new campaign of the same space gets: the paper robot's 3.7 mm leg per paper leg scale
    ("campaign", "nominal_dimensions_mm"): lambda old: {
        p["name"]: 3.7
        for p in old["morphology_space"]
        if p["name"] in ("leg_scale_front", "leg_scale_mid", "leg_scale_rear")
        and p.get("unit", "") in ("ratio", "")
    },
    ("campaign", "fabrication_precision_mm"): 0.01,
    ("wafer", "po"): "",  # no purchase order was recorded (the notes keep what staff wrote)
    # every trial counted: a campaign that admits sim keeps counting its simulated trials; one that
    # admits only physical kinds has none, and gets what a new one of those evaluators gets
    ("campaign", "results_fidelity"): lambda old: (
        "any" if "sim" in old.get("evaluators", ["sim", "manual", "command"]) else "physical"
    ),
    ("campaign", "sim_trials_per_robot"): 0,  # no sim pass: one budget every trial counts toward
    ("claim", "sim_pass"): False,  # no claim was a robot's sim pass
}
#: Tables a migration created and filled from existing rows (none so far): table -> expected row count
#: as a function of the fixture. Any other new table must come out empty.
BACKFILLED_TABLES: dict[str, Any] = {}


# ----------------------------------------------------------------------------- helpers


def _database(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> str:
    if backend == "sqlite":
        return f"sqlite:///{tmp_path / 'lab.db'}"
    pg.require_pg()
    name = pg.unique_name("fabloop_upg")
    url = pg.create_database(name)
    request.addfinalizer(lambda: pg.drop_database(name))
    return url


def _loaded(revision: str, backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> tuple[str, dict]:
    """An empty database with the fixture of ``revision`` loaded, still at that revision."""
    fixture = uf.load_fixture(revision)
    url = _database(backend, tmp_path, request)
    uf.restore(fixture, url)
    assert migrate.current(url) == revision
    assert uf.rows_of(uf.read_tables(url)) == uf.rows_of(fixture["tables"]), (
        "the fixture did not load as made"
    )
    return url, fixture


def _upgrade(*args: str) -> Any:
    return CliRunner().invoke(cli, ["db", "upgrade", *args])


def _upgraded(
    revision: str, backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> tuple[str, dict]:
    """The fixture of ``revision`` upgraded to head with ``fabloop db upgrade``, its backup checked."""
    url, fixture = _loaded(revision, backend, tmp_path, request)
    result = _upgrade("--db", url)
    assert result.exit_code == 0, result.output
    applied = REVISIONS[REVISIONS.index(revision) + 1 :]
    for rev in applied:
        assert f"  {rev}  " in result.output, result.output
    if not applied:
        assert "nothing to apply" in result.output
    elif backend == "sqlite":
        (backup,) = tmp_path.glob(f"lab.*.{revision}.backup.db")
        assert f"backup written: {backup}" in result.output
        assert uf.rows_of(uf.read_tables(f"sqlite:///{backup}")) == uf.rows_of(fixture["tables"])
        assert migrate.current(f"sqlite:///{backup}") == revision
    else:
        assert "pg_dump --format=custom" in result.output, result.output
    assert migrate.current(url) == HEAD
    return url, fixture


def _rows(fixture: dict, table: str) -> list[dict[str, Any]]:
    return list(fixture["tables"][table]["rows"])


def _iso(value: str) -> datetime:
    return datetime.fromisoformat(value)


def _broken_migrations(tmp_path: Path, body: str, name: str = "2099_broken") -> Path:
    """A copy of alembic.ini and migrations/ with one more revision after head (never committed)."""
    root = tmp_path / "broken-tree"
    root.mkdir()
    shutil.copy(uf.ROOT / "alembic.ini", root / "alembic.ini")
    shutil.copytree(uf.ROOT / "migrations", root / "migrations", ignore=shutil.ignore_patterns("__pycache__"))
    header = textwrap.dedent(
        f'''
        """{name}: a migration written for a test

        Revision ID: {name}
        Revises: {HEAD}
        """

        import sqlalchemy as sa
        from alembic import op

        revision = "{name}"
        down_revision = "{HEAD}"
        branch_labels = None
        depends_on = None


        def downgrade() -> None:
            pass


        def upgrade() -> None:
        '''
    )
    source = header + textwrap.indent(textwrap.dedent(body).strip(), "    ") + "\n"
    (root / "migrations" / "versions" / f"{name}.py").write_text(source)
    return root


# ----------------------------------------------------------------------------- CI: a fixture per revision


def test_every_released_revision_has_a_populated_fixture() -> None:
    """A new migration makes the revision it follows a released one: that revision needs its fixture."""
    missing = [r for r in REVISIONS[:-1] if not uf.fixture_path(r).exists()]
    assert not missing, (
        f"no populated-upgrade fixture for {', '.join(missing)}: before adding a migration, run "
        "`.venv/bin/python tests/upgrade_fixtures.py` (it populates with the code of each revision's era) "
        "and commit tests/fixtures/upgrade/"
    )
    known = set(REVISIONS)
    strays = sorted(p.stem for p in uf.FIXTURES.glob("*.json") if p.stem not in known)
    assert not strays, f"fixtures of unknown revisions: {strays}"
    for revision in FIXTURED:
        fixture = uf.load_fixture(revision)
        assert fixture["revision"] == revision and fixture["format"] == uf.FORMAT
        statuses = {
            t: {r.get("status") for r in _rows(fixture, t)} for t in ("campaign", "wafer", "robot", "claim")
        }
        assert statuses["campaign"] == {"active", "complete", "cancelled"}
        assert statuses["wafer"] == {"proposed", "ordered", "fabricated", "testing", "complete", "cancelled"}
        assert statuses["robot"] == {
            "awaiting_fabrication",
            "ready",
            "claimed",
            "done",
            "defective",
            "failed",
            "needs_attention",
        }
        assert statuses["claim"] == {"active", "completed", "released", "expired"}
        assert {t["provenance_kind"] for t in _rows(fixture, "controller_trial")} == {"sim", "real"}
        assert any(t["revoked_at"] for t in _rows(fixture, "api_token"))


# ----------------------------------------------------------------------------- every row survives


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
@pytest.mark.parametrize("revision", FIXTURED)
def test_upgrade_keeps_every_row(
    revision: str, backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    url, fixture = _upgraded(revision, backend, tmp_path, request)
    after = uf.read_tables(url)
    for table, stored in fixture["tables"].items():
        assert table in after, f"table {table} is gone"
        rows = after[table]["rows"]
        assert len(rows) == len(stored["rows"]), (
            f"{table}: {len(stored['rows'])} rows before, {len(rows)} after"
        )
        added = set(after[table]["columns"]) - set(stored["columns"])
        unstated = sorted(c for c in added if (table, c) not in NEW_COLUMNS)
        assert not unstated, (
            f"{table} has new columns {unstated}: state in NEW_COLUMNS the value old rows must get "
            "(the one that keeps an old campaign behaving as before)"
        )
        dropped = set(stored["columns"]) - set(after[table]["columns"])
        assert not dropped, f"{table} lost columns {sorted(dropped)}"
        for old, new in zip(stored["rows"], rows, strict=True):
            for column, value in old.items():
                assert new[column] == value, (
                    f"{table} row {old.get('id', old)}: {column} {value!r} -> {new[column]!r}"
                )
            for column in added:
                expected = NEW_COLUMNS[(table, column)]
                expected = expected(old) if callable(expected) else expected
                assert new[column] == expected, f"{table}.{column} of an old row: {new[column]!r}"
    for table in set(after) - set(fixture["tables"]):
        expected = BACKFILLED_TABLES.get(table, lambda _f: 0)(fixture)
        assert len(after[table]["rows"]) == expected, f"new table {table}: {len(after[table]['rows'])} rows"
    migrate.check(url)  # the upgraded schema is the models' schema


# ----------------------------------------------------------------------------- ... with its meaning


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
@pytest.mark.parametrize("revision", FIXTURED)
def test_upgraded_lab_means_the_same_and_goes_on(
    revision: str, backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    url, fixture = _upgraded(revision, backend, tmp_path, request)
    meta = fixture["meta"]
    clock = FakeClock(datetime.fromisoformat(meta["now"]))
    app = create_app(make_settings(url), clock=clock)
    secrets = {k: t["secret"] for k, t in meta["tokens"].items()}
    with TestClient(app) as client:
        api = Api(client=client, app=app, clock=clock, tokens=secrets)

        # tokens: every one authenticates as before (the revoked one is still refused)
        for key, token in meta["tokens"].items():
            r = api.get("/api/v1/campaigns", role=key)
            assert r.status_code == (401 if token["revoked"] else 200), (key, r.text)

        # campaigns: status, best robot and reward, counts
        for key, cid in meta["campaigns"].items():
            c = api.get(f"/api/v1/campaigns/{cid}").json()
            view = meta["views"][key]
            assert c["status"] == view["status"], key
            best = (
                None
                if c["best"] is None
                else {"robot_id": c["best"]["robot_id"], "reward": c["best"]["reward"]}
            )
            assert best == view["best"], key
            assert {k: c["counts"][k] for k in view["counts"]} == view["counts"], key

        # trials: every reward and controller, read through the API
        stored = {t["trial_id"]: t for t in _rows(fixture, "controller_trial")}
        seen: dict[str, dict[str, Any]] = {}
        for cid in meta["campaigns"].values():
            after = 0
            while True:
                page = api.get(
                    f"/api/v1/campaigns/{cid}/trials", params={"after": after, "limit": 1000}
                ).json()
                seen.update({t["trial_id"].replace("-", ""): t for t in page["items"]})
                if len(page["items"]) < 1000:  # a short page: caught up
                    break
                after = page["next_cursor"]
        assert set(seen) == set(stored)
        for trial_id, t in stored.items():
            assert seen[trial_id]["reward"] == t["reward"], trial_id
            assert seen[trial_id]["controller"] == t["controller"], trial_id
            assert seen[trial_id]["metrics"] == t["metrics"], trial_id
            assert seen[trial_id]["provenance"]["kind"] == t["provenance_kind"], trial_id

        # robots: the status each had
        for robot in _rows(fixture, "robot"):
            r = api.get(f"/api/v1/robots/{robot['id']}").json()
            assert r["status"] == robot["status"], robot["id"]

        # dashboard sessions opened before the upgrade still sign in
        for session in meta["sessions"]:
            client.cookies.clear()
            client.cookies.set(session["cookie"], session["secret"])
            page = client.get("/dashboard/", follow_redirects=False)
            assert page.status_code == 200, (session["token"], page.status_code)
        client.cookies.clear()

        # claims: the live one is held, the lapsed one is reaped now, the ended ones stay ended
        claims = {c["id"]: c for c in _rows(fixture, "claim")}
        live, lapsed = claims[meta["claims"]["live"]], claims[meta["claims"]["lapsed"]]
        assert live["status"] == lapsed["status"] == "active"
        now = datetime.fromisoformat(meta["now"]).replace(tzinfo=None)  # rows hold naive UTC
        assert _iso(live["lease_expires_at"]) > now > _iso(lapsed["lease_expires_at"])
        r = api.post(f"/api/v1/claims/{live['id']}/heartbeat", {"epoch": live["epoch"]}, role="worker")
        assert r.status_code == 200, r.text
        assert app.state.reaper.run_once() == 1
        engine = create_engine(url)
        with engine.connect() as conn:
            now_states = dict(conn.execute(text("SELECT id, status FROM claim")).all())
        engine.dispose()
        for cid, claim in claims.items():
            expected = "expired" if cid == lapsed["id"] else claim["status"]
            assert now_states[cid] == expected, (cid, claim["status"], now_states[cid])

        # the lab goes on: staff order and record wafers, a worker claims, posts and completes, and the
        # planner proposes the next wafer from the trials stored before the upgrade
        proposed = api.get(f"/api/v1/campaigns/{meta['campaigns']['proposed']}/wafers").json()["items"][-1]
        assert api.post(f"/api/v1/wafers/{proposed['id']}/order", {}).status_code == 200
        ordered = api.get(f"/api/v1/campaigns/{meta['campaigns']['ordered']}/wafers").json()["items"][-1]
        assert (
            api.post(f"/api/v1/wafers/{ordered['id']}/fabricated", {"defective_slots": [0]}).status_code
            == 200
        )
        campaign_id = meta["campaigns"]["next_wafer"]
        wafers = api.get(f"/api/v1/campaigns/{campaign_id}/wafers").json()["items"]
        assert len(wafers) == 2 and wafers[-1]["status"] == "testing"
        r = api.post("/api/v1/claims", {"worker_name": "rig-1", "campaign_id": campaign_id}, role="worker")
        assert r.status_code == 201, r.text
        grant = r.json()
        assert grant["robot"]["wafer_id"] == wafers[-1]["id"]
        tune_robot(api, grant)
        api.plan()
        wafers = api.get(f"/api/v1/campaigns/{campaign_id}/wafers").json()["items"]
        assert [w["index"] for w in wafers] == [0, 1, 2]
        assert wafers[1]["status"] == "complete"
        assert len(wafers[2]["robots"]) == grant["campaign"].get("wafer_capacity", len(wafers[0]["robots"]))
        r = api.post("/api/v1/claims", {"worker_name": "rig-1", "campaign_id": campaign_id}, role="worker")
        assert r.status_code == 201, r.text  # auto-fabricated: its robots are ready
        assert r.json()["robot"]["wafer_id"] == wafers[2]["id"]


# ----------------------------------------------------------------------------- a failed migration


BROKEN = """
    # Damage first: a new column, rewritten rewards, a dropped table...
    with op.batch_alter_table("campaign") as batch:
        batch.add_column(sa.Column("broken_flag", sa.Boolean(), nullable=True))
    op.execute("UPDATE controller_trial SET reward = 0")
    op.execute("DELETE FROM api_token WHERE revoked_at IS NOT NULL")
    op.drop_table("event")
    # ... then fail on the existing rows, as a careless migration would: most tokens were never revoked.
    with op.batch_alter_table("api_token") as batch:
        batch.alter_column("revoked_at", existing_type=sa.DateTime(timezone=True), nullable=False)
"""


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_broken_migration_leaves_the_database_as_it_was(
    backend: str, tmp_path: Path, request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
) -> None:
    oldest = FIXTURED[0]
    url, _fixture = _loaded(oldest, backend, tmp_path, request)
    before = uf.snapshot(url)
    monkeypatch.setattr(migrate, "_ROOT", _broken_migrations(tmp_path, BROKEN))
    result = _upgrade("--db", url)
    assert result.exit_code == 1, result.output
    assert "2099_broken" in result.output  # it said what it would apply
    assert "migration failed: IntegrityError" in result.output, result.output
    assert f"the database is unchanged, still at revision {oldest}" in result.output, result.output
    assert uf.snapshot(url) == before
    if backend == "sqlite":
        assert len(list(tmp_path.glob(f"lab.*.{oldest}.backup.db"))) == 1


def test_sqlite_table_rebuild_keeps_the_rows_that_point_at_it(
    tmp_path: Path, request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A batch-mode rebuild drops and re-creates a table; with foreign keys on, the drop would delete the
    dashboard sessions of every token and null the claims' and workers' token ids."""
    url, _fixture = _loaded(FIXTURED[-1], "sqlite", tmp_path, request)
    migrate.upgrade(url)
    before = uf.read_tables(url)
    assert before["dashboard_session"]["rows"] and any(c["token_id"] for c in before["claim"]["rows"])
    rebuild = """
        with op.batch_alter_table("api_token", recreate="always") as batch:
            batch.alter_column("name", existing_type=sa.String(200), type_=sa.String(200))
    """
    monkeypatch.setattr(migrate, "_ROOT", _broken_migrations(tmp_path, rebuild, "2099_rebuild"))
    result = _upgrade("--db", url)
    assert result.exit_code == 0, result.output
    assert migrate.current(url) == "2099_rebuild"
    assert uf.read_tables(url) == before


# ----------------------------------------------------------------------------- the command's other answers


def test_postgres_on_another_machine_needs_yes(
    tmp_path: Path, request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
) -> None:
    url, _fixture = _loaded(FIXTURED[0], "postgresql", tmp_path, request)
    before = uf.snapshot(url)
    monkeypatch.setattr(db_cli, "pg_is_local", lambda _url: False)
    result = _upgrade("--db", url)
    assert result.exit_code == 2, result.output
    assert "pg_dump --format=custom" in result.output and "--yes" in result.output
    assert uf.snapshot(url) == before
    result = _upgrade("--db", url, "--yes", "--json")
    assert result.exit_code == 0, result.output
    assert migrate.current(url) == HEAD


def test_local_and_remote_postgres_urls() -> None:
    local = [
        "postgresql+psycopg://postgres@127.0.0.1:5432/fabloop",
        "postgresql+psycopg://u:p@localhost/fabloop",
        "postgresql+psycopg://u@[::1]/fabloop",
        "postgresql+psycopg:///fabloop?host=/var/run/postgresql",
    ]
    remote = [
        "postgresql+psycopg://fabloop:secret@db-host/fabloop",
        "postgresql+psycopg://u@10.0.0.5:5432/fabloop",
        "postgresql+psycopg://u@localhost/fabloop?host=db-host",
    ]
    assert all(db_cli.pg_is_local(u) for u in local)
    assert not any(db_cli.pg_is_local(u) for u in remote)
    dump = db_cli.pg_dump_command(
        "postgresql+psycopg://fabloop:secret@db-host:5433/lab",
        "0002_dashboard",
        datetime(2027, 1, 2, 3, 4, 5).astimezone(),
    )
    assert (
        "secret" not in dump and "postgresql://fabloop@db-host:5433/lab" in dump and "0002_dashboard" in dump
    )


def test_serve_backs_a_populated_sqlite_database_up_before_migrating(
    tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    url, fixture = _loaded(FIXTURED[0], "sqlite", tmp_path, request)
    said: list[str] = []
    backup = db_cli.backup_sqlite_before_upgrade(url, said.append)  # what `fabloop serve` runs first
    assert backup is not None and backup.parent == tmp_path and FIXTURED[0] in backup.name
    assert uf.rows_of(uf.read_tables(f"sqlite:///{backup}")) == uf.rows_of(fixture["tables"])
    assert said and str(backup) in said[0]
    migrate.upgrade(url)
    assert db_cli.backup_sqlite_before_upgrade(url, said.append) is None  # at head: nothing to keep


def test_sqlite_at_head_or_unknown_revision(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'lab.db'}"
    result = _upgrade("--db", url, "--json")  # empty: nothing to back up
    assert result.exit_code == 0, result.output
    assert '"backup": null' in result.output and migrate.current(url) == HEAD
    result = _upgrade("--db", url)
    assert result.exit_code == 0 and "nothing to apply" in result.output
    assert not list(tmp_path.glob("*.backup.db"))
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9999_future'"))
    engine.dispose()
    result = _upgrade("--db", url)
    assert result.exit_code == 1
    assert "revision 9999_future, which these migrations do not know" in result.output
