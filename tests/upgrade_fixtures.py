"""Populated-upgrade fixtures: one JSON snapshot of a lab's database per released schema revision.

A fixture is made by the code of its revision's era, not by today's code: ``python
tests/upgrade_fixtures.py REVISION`` finds the last commit at which REVISION was the head revision (the
parent of the commit that added its child revision; ``HEAD`` for the head itself), extracts that commit
with ``git archive`` into a temporary directory (the work tree is not touched), runs
``tests/upgrade_populate.py`` there against a fresh SQLite file, and dumps every table's rows, column by
column, to ``tests/fixtures/upgrade/REVISION.json`` with the plaintext secrets the populating run made.

The tests (``tests/service/test_migrations_populated.py``) load a fixture into an empty SQLite or
PostgreSQL database migrated to the fixture's revision (:func:`restore`), upgrade it to head and compare
(:func:`read_tables`). When a migration lands, make the fixture of the revision it follows first (it is
then still head, so the fixture is taken from ``HEAD``)::

    .venv/bin/python tests/upgrade_fixtures.py            # every revision without a fixture
    .venv/bin/python tests/upgrade_fixtures.py 0003_token_expiry --force
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import subprocess
import sys
import tempfile
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
FIXTURES = ROOT / "tests" / "fixtures" / "upgrade"
POPULATE = ROOT / "tests" / "upgrade_populate.py"
#: What an era's populating run needs of its commit.
ARCHIVE_PATHS = ("service", "optimizer", "migrations", "alembic.ini")
FORMAT = 1

if str(ROOT) not in sys.path:  # run as a script
    sys.path.insert(0, str(ROOT))


# ----------------------------------------------------------------------------- revisions and their eras


def _script() -> Any:
    from alembic.script import ScriptDirectory

    from service.migrate import alembic_config

    return ScriptDirectory.from_config(alembic_config("sqlite://"))


def revisions() -> list[str]:
    """Every revision of ``migrations/versions``, oldest first (the history must be linear)."""
    script = _script()
    heads = script.get_heads()
    if len(heads) != 1:
        raise RuntimeError(f"the migrations have {len(heads)} heads ({heads}); merge them first")
    return [r.revision for r in reversed(list(script.walk_revisions("base", "heads")))]


def head() -> str:
    """The head revision."""
    return revisions()[-1]


def fixture_path(revision: str) -> Path:
    """Where the fixture of ``revision`` lives."""
    return FIXTURES / f"{revision}.json"


def load_fixture(revision: str) -> dict[str, Any]:
    """The fixture document of ``revision``."""
    return dict(json.loads(fixture_path(revision).read_text()))


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()


def era_commit(revision: str) -> str:
    """The last commit at which ``revision`` was the head revision."""
    script = _script()
    children = [r for r in script.walk_revisions() if r.down_revision == revision]
    if not children:
        return _git("rev-parse", "HEAD")
    path = os.path.relpath(children[0].path, ROOT)
    added = _git("log", "--diff-filter=A", "--format=%H", "--", path).splitlines()
    if not added:
        raise RuntimeError(
            f"{path} (the child of {revision}) is not committed; commit the fixture of {revision} first"
        )
    return _git("rev-parse", f"{added[-1]}^")


# ----------------------------------------------------------------------------- rows to JSON and back


def _kind(column_type: Any) -> str:
    import sqlalchemy as sa

    for cls, kind in (
        (sa.Uuid, "uuid"),
        (sa.DateTime, "datetime"),
        (sa.JSON, "json"),
        (sa.LargeBinary, "bytes"),
        (sa.Boolean, "bool"),
        (sa.Integer, "int"),
        (sa.Float, "float"),
    ):
        if isinstance(column_type, cls):
            return kind
    return "str"


def _encode(value: Any) -> Any:
    """One stored value as JSON (datetimes as naive UTC ISO text, uuids as 32 hex digits, bytes base64)."""
    if isinstance(value, datetime):
        if value.tzinfo is not None:
            value = value.astimezone(UTC).replace(tzinfo=None)
        return value.isoformat()
    if isinstance(value, uuid.UUID):
        return value.hex
    if isinstance(value, memoryview):
        value = value.tobytes()
    if isinstance(value, bytes):
        return base64.b64encode(value).decode()
    return value


def _decode(value: Any, column_type: Any, dialect: str) -> Any:
    if value is None:
        return None
    kind = _kind(column_type)
    if kind == "datetime":
        parsed = datetime.fromisoformat(value)
        return parsed if dialect == "sqlite" else parsed.replace(tzinfo=UTC)
    if kind == "uuid":
        return uuid.UUID(hex=value)
    if kind == "bytes":
        return base64.b64decode(value)
    return value


def _metadata(engine: Any) -> Any:
    import sqlalchemy as sa

    metadata = sa.MetaData()
    metadata.reflect(engine)
    return metadata


def read_tables(url: str) -> dict[str, dict[str, Any]]:
    """Every table but ``alembic_version``: its columns and its rows (dicts, by primary key)."""
    import sqlalchemy as sa

    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        metadata = _metadata(engine)
        out: dict[str, dict[str, Any]] = {}
        with engine.connect() as conn:
            for table in metadata.sorted_tables:
                if table.name == "alembic_version":
                    continue
                order = list(table.primary_key.columns) or list(table.columns)
                rows = conn.execute(sa.select(table).order_by(*order)).mappings().all()
                out[table.name] = {
                    "columns": {c.name: _kind(c.type) for c in table.columns},
                    "rows": [{k: _encode(v) for k, v in row.items()} for row in rows],
                }
        return out
    finally:
        engine.dispose()


def rows_of(tables: dict[str, dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """The rows of :func:`read_tables`' answer, table by table (column kinds differ between databases:
    a uuid is CHAR(32) text on SQLite)."""
    return {name: table["rows"] for name, table in tables.items()}


def restore(fixture: dict[str, Any], url: str) -> None:
    """Migrate the empty database at ``url`` to the fixture's revision and insert the fixture's rows."""
    import sqlalchemy as sa

    from service import migrate

    migrate.upgrade(url, fixture["revision"])
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        metadata = _metadata(engine)
        dialect = engine.dialect.name
        with engine.begin() as conn:
            for table in metadata.sorted_tables:
                if table.name == "alembic_version":
                    continue
                stored = fixture["tables"].get(table.name)
                if stored is None:
                    raise AssertionError(f"the fixture of {fixture['revision']} has no table {table.name}")
                rows = [
                    {k: _decode(v, table.c[k].type, dialect) for k, v in row.items()}
                    for row in stored["rows"]
                ]
                if rows:
                    conn.execute(table.insert(), rows)
                if dialect == "postgresql" and "id" in table.c and rows:
                    # rows came with their ids: move the serial sequence past them, as a restore would
                    conn.execute(
                        sa.text(
                            f"SELECT setval(pg_get_serial_sequence('{table.name}', 'id'), max(id)) FROM \"{table.name}\""
                        )
                    )
    finally:
        engine.dispose()


def snapshot(url: str) -> dict[str, Any]:
    """The revision, every table's columns (with their types) and every row: equal iff nothing changed."""
    import sqlalchemy as sa

    from service import migrate

    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        inspector = sa.inspect(engine)
        schema = {
            t: sorted((c["name"], str(c["type"]), bool(c["nullable"])) for c in inspector.get_columns(t))
            for t in sorted(inspector.get_table_names())
        }
        indexes = {t: sorted(i["name"] or "" for i in inspector.get_indexes(t)) for t in schema}
    finally:
        engine.dispose()
    return {
        "revision": migrate.current(url),
        "schema": schema,
        "indexes": indexes,
        "tables": read_tables(url),
    }


# ----------------------------------------------------------------------------- making a fixture


def generate(revision: str, *, commit: str | None = None) -> Path:
    """Make the fixture of ``revision`` with the code of ``commit`` (default: its era's last commit)."""
    commit = commit or era_commit(revision)
    with tempfile.TemporaryDirectory(prefix=f"fabloop-era-{revision}-") as tmp:
        era = Path(tmp) / "tree"
        era.mkdir()
        archive = subprocess.run(
            ["git", "archive", "--format=tar", commit, *ARCHIVE_PATHS],
            cwd=ROOT,
            check=True,
            capture_output=True,
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(era)], input=archive, check=True)
        shutil.copy(POPULATE, era / POPULATE.name)
        db, meta_path = Path(tmp) / "lab.db", Path(tmp) / "meta.json"
        env = {**os.environ, "PYTHONPATH": str(era), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        env.pop("FABLOOP_DATABASE_URL", None)
        subprocess.run(
            [sys.executable, str(era / POPULATE.name), str(db), str(meta_path)], cwd=era, env=env, check=True
        )
        url = f"sqlite:///{db}"
        from service import migrate

        at = migrate.current(url)
        if at != revision:
            raise RuntimeError(f"the code of {commit[:12]} migrated to {at}, not {revision}")
        document = {
            "format": FORMAT,
            "revision": revision,
            "commit": commit,
            "made_by": "tests/upgrade_fixtures.py (tests/upgrade_populate.py run on the code of `commit`)",
            "meta": json.loads(meta_path.read_text()),
            "tables": read_tables(url),
        }
    FIXTURES.mkdir(parents=True, exist_ok=True)
    out = fixture_path(revision)
    out.write_text(json.dumps(document, indent=1, sort_keys=True) + "\n")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "revisions", nargs="*", help="Revisions to make (default: every one without a fixture)."
    )
    parser.add_argument("--commit", help="Populate with this commit's code instead of the revision's era.")
    parser.add_argument("--force", action="store_true", help="Overwrite an existing fixture.")
    args = parser.parse_args(argv)
    wanted = args.revisions or [r for r in revisions() if not fixture_path(r).exists()]
    for revision in wanted:
        if revision not in revisions():
            parser.error(f"unknown revision {revision!r}; known: {', '.join(revisions())}")
        if fixture_path(revision).exists() and not args.force:
            parser.error(f"{fixture_path(revision)} exists; --force to remake it")
        commit = args.commit or era_commit(revision)
        print(f"{revision}: populating with the code of {commit[:12]}", flush=True)
        path = generate(revision, commit=commit)
        print(f"{revision}: wrote {path.relative_to(ROOT)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
