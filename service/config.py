"""Server settings, read from the environment (prefix ``FABLOOP_``) at the edge only.

Every setting is also a keyword of :class:`Settings`, so tests and the CLI build one explicitly and pass
it to :func:`service.main.create_app`.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import metadata

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Configuration of one server process.

    Attributes:
        database_url: SQLAlchemy URL; ``sqlite:///fabloop.db`` (embedded) or ``postgresql+psycopg://...``.
        reaper_enabled: Run the lease reaper thread in this process.
        reaper_interval_s: Reaper period S; keep it at most a quarter of the shortest campaign lease.
        planner_enabled: Run the planner thread (proposes the next wafers) in this process.
        planner_interval_s: Period of the planner's sweep of the database; a wafer that ends in this
            process wakes it at once, so the period bounds how soon another replica's wafer is planned.
        body_max_bytes: Request bodies above this size get 413.
        page_max: Largest ``limit`` a list route accepts.
        sqlite_busy_timeout_ms: SQLite ``busy_timeout`` (at least 5000).
        db_retries: Attempts of a transaction that hit a PostgreSQL serialization failure or deadlock.
        pool_size: Connections kept by the PostgreSQL pool.
        json_max_depth: Deepest JSON nesting a request body may have.
        max_active_claims: Active claims one worker token may hold at once (a machine with more test
            stands or worker slots than this needs a higher cap, or a token per machine group); a claim
            beyond it is answered 429 ``claim_cap_reached`` with ``Retry-After``. On PostgreSQL the count
            is of committed claims, so simultaneous claims of one token can pass it by the number in
            flight (a token row lock made it exact but deadlocked under 16 concurrent claimers).
        rate_limit_per_s: Requests per second one token may send to this process (a token bucket,
            ``service.ratelimit``; ``0``: no limit); beyond it 429 ``rate_limited`` with ``Retry-After``.
            Per process: with N replicas a token may send N times this. A worker sends about
            ``concurrency * 3 / lease_s`` heartbeats plus one post per trial per second (under 2/s with
            60 s leases and 16 claims; about 25/s at the cap of 16 claims with the tests' 2 s leases), so
            the default is far above any normal worker or CLI. Dashboard sessions are not limited.
        rate_limit_burst: Requests a token may send at once after a quiet spell (the bucket's size).
        rate_limit_hold_s: How long the server holds a ``rate_limited`` refusal before sending it (at
            most its ``Retry-After``; ``0``: at once), so a flooding client's connections wait rather
            than send again at once (a well-behaved client waits ``Retry-After`` anyway).
        rate_limit_in_flight: Requests of one token (one resolved in the last second) this process
            runs at once; the others wait their turn (``0``: no cap). A worker's requests rarely
            overlap (about 25/s of ~10 ms each at the cap of 16 claims with 2 s leases), so one at a
            time costs it little, and a flood's admitted writes then reach the database one at a time:
            never a second one queued on SQLite's single writer in front of other tokens' writes
            (``fabloop bench flood``, 30 s phases: another token's p99 rose 2.2-2.4x with 4 in flight,
            2.3-3.1x with 2, 1.2-1.4x with 1; docs/results/benchmarks/README.md).
        claim_abandon_limit: Claims a token may abandon (release without a trial, or let lapse) within
            ``claim_abandon_window_s`` before its claims are throttled (``0``: never throttled).
        claim_abandon_window_s: The window over which abandons are counted.
        claim_throttle_base_s: A throttled token's first wait after its latest abandon; it doubles with
            each abandon beyond the limit, up to ``claim_throttle_max_s``. While throttled a token holds
            at most one claim at a time (429 ``claim_throttled`` with ``Retry-After``).
        claim_throttle_max_s: The longest such wait.
    """

    model_config = SettingsConfigDict(env_prefix="FABLOOP_", extra="ignore")

    database_url: SecretStr = SecretStr("sqlite:///fabloop.db")
    reaper_enabled: bool = True
    reaper_interval_s: float = Field(default=2.0, gt=0, le=3600)
    planner_enabled: bool = True
    planner_interval_s: float = Field(default=2.0, gt=0, le=3600)
    body_max_bytes: int = Field(default=1024 * 1024, ge=1024, le=256 * 1024 * 1024)
    page_max: int = Field(default=1000, ge=1, le=100_000)
    sqlite_busy_timeout_ms: int = Field(default=10_000, ge=5000, le=600_000)
    db_retries: int = Field(default=3, ge=1, le=10)
    pool_size: int = Field(default=10, ge=1, le=200)
    json_max_depth: int = Field(default=32, ge=4, le=1000)
    max_active_claims: int = Field(default=16, ge=1, le=10_000)
    rate_limit_per_s: float = Field(default=50.0, ge=0, le=1_000_000)
    rate_limit_burst: int = Field(default=100, ge=1, le=1_000_000)
    rate_limit_hold_s: float = Field(default=1.0, ge=0, le=60)
    rate_limit_in_flight: int = Field(default=1, ge=0, le=10_000)
    claim_abandon_limit: int = Field(default=10, ge=0, le=1_000_000)
    claim_abandon_window_s: float = Field(default=3600.0, gt=0, le=7 * 86400)
    claim_throttle_base_s: float = Field(default=10.0, gt=0, le=86400)
    claim_throttle_max_s: float = Field(default=600.0, gt=0, le=86400)

    @field_validator("database_url")
    @classmethod
    def _known_backend(cls, v: SecretStr) -> SecretStr:
        url = v.get_secret_value()
        if not (url.startswith("sqlite") or url.startswith("postgresql")):
            raise ValueError("database_url must be a sqlite:// or postgresql+psycopg:// URL")
        return v

    @property
    def url(self) -> str:
        """The database URL in clear (never log it)."""
        return self.database_url.get_secret_value()

    @property
    def is_sqlite(self) -> bool:
        """Whether the database is SQLite."""
        return self.url.startswith("sqlite")


def code_version() -> str:
    """The installed fabloop version (stored with each campaign and in exports)."""
    try:
        return metadata.version("fabloop")
    except metadata.PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "unknown"


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Return the process-wide settings read from the environment (cached)."""
    return Settings()
