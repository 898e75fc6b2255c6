"""Alembic environment: target metadata from ``service.models``, URL from ``service.config``.

A caller may hand over an open connection in ``config.attributes["connection"]`` (``service.migrate``
does, to run under a PostgreSQL advisory lock); otherwise the URL is ``config.attributes["url"]``, then
``sqlalchemy.url`` in the ini, then ``FABLOOP_DATABASE_URL``. SQLite uses batch mode.

Every upgrade is one transaction, so a migration that fails leaves the database as it was, every
revision of the run included: PostgreSQL has transactional DDL; on SQLite (whose DDL is transactional
too, but which pysqlite would run outside any transaction) the connection issues ``BEGIN IMMEDIATE``
itself and Alembic is told the DDL is transactional. While migrating, SQLite's foreign keys are off
(a batch-mode table rebuild drops the old table, and with them on the drop would cascade into, or null,
the rows that point at it), and ``PRAGMA foreign_key_check`` must find nothing before the commit.
"""

from __future__ import annotations

from typing import Any

from alembic import context
from sqlalchemy import create_engine, event, pool

from service.config import get_settings
from service.models import Base

config = context.config
target_metadata = Base.metadata


def _url() -> str:
    return (
        config.attributes.get("url")
        or config.get_main_option("sqlalchemy.url")
        or get_settings().database_url.get_secret_value()
    )


def _configure(connection=None, url: str | None = None) -> None:
    dialect = connection.dialect.name if connection is not None else url.split(":", 1)[0].split("+", 1)[0]
    context.configure(
        connection=connection,
        url=url,
        target_metadata=target_metadata,
        render_as_batch=dialect == "sqlite",
        compare_type=True,
        literal_binds=connection is None,
        transactional_ddl=True,
    )


def _sqlite_engine(url: str) -> Any:
    """A SQLite engine whose transactions are real ones (DDL included), with foreign keys off."""
    engine = create_engine(url, poolclass=pool.NullPool)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        dbapi_connection.isolation_level = None  # pysqlite: no implicit BEGIN / COMMIT around DDL
        dbapi_connection.execute("PRAGMA foreign_keys=OFF")  # outside a transaction, or it is a no-op

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


def _check_foreign_keys(conn: Any) -> None:
    broken = conn.exec_driver_sql("PRAGMA foreign_key_check").fetchall()
    if broken:
        shown = ", ".join(f"{row[0]} rowid {row[1]} -> {row[2]}" for row in broken[:10])
        raise RuntimeError(f"the migration left {len(broken)} rows whose foreign key points nowhere: {shown}")


def run_migrations_offline() -> None:
    """Emit SQL to stdout (``alembic upgrade head --sql``)."""
    _configure(url=_url())
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Apply migrations on a live connection."""
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection=connection)
        with context.begin_transaction():
            context.run_migrations()
        return  # the caller commits its connection
    url = _url()
    sqlite = url.startswith("sqlite")
    engine = _sqlite_engine(url) if sqlite else create_engine(url, poolclass=pool.NullPool)
    with engine.connect() as conn:
        _configure(connection=conn)
        with context.begin_transaction():
            context.run_migrations()
            if sqlite:
                _check_foreign_keys(conn)
    engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
