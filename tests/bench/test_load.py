"""``fabloop bench load``: a 5-worker, 3-second run on SQLite (the JSON's shape, every route exercised,
no 5xx) and its refusals of bad options."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from fabloop.bench.load import ROUTES


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_smoke_run_exercises_every_route_without_errors() -> None:
    from fabloop.cli import app

    # A robot is held for 5 trials of 0.2-0.3 s, longer than a heartbeat period (lease 1.5 s / 3), so
    # each worker heartbeats and completes at least once in 3 s.
    args = ["bench", "load", "--workers", "5", "--seconds", "3", "--db", "sqlite", "--json"]
    args += ["--trial-interval", "0.2", "0.3", "--lease", "1.5", "--trials-per-robot", "5"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["benchmark"] == "load" and r["db"] == "sqlite" and r["workers"] == 5
    assert set(r["routes"]) == set(ROUTES)
    for route in ("claim", "heartbeat", "trials", "complete"):
        s = r["routes"][route]
        assert s["count"] >= 1, (route, s)
        assert set(s) >= {"count", "per_s", "p50_ms", "p99_ms", "max_ms", "errors"}
        assert s["p50_ms"] <= s["p99_ms"] <= s["max_ms"]
    assert r["errors"] == 0 and r["server_5xx"] == 0 and "error" not in r, r
    assert r["robots_completed"] >= 5 and r["trials_acknowledged"] >= 25
    assert r["not_exercised"] in ([], ["release"])
    assert "server_log_tail" not in r


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--db", "mysql"], "--db is sqlite or postgresql"),
        (["--trial-interval", "5", "2"], "0 < min <= max"),
        (["--trial-interval", "0", "2"], "0 < min <= max"),
        (["--workers", "0"], "--workers"),
        (["--seconds", "0.1"], "--seconds"),
    ],
)
def test_bad_options_are_refused_before_anything_starts(option: list[str], message: str) -> None:
    from fabloop.cli import app

    res = CliRunner().invoke(app, ["bench", "load", *option])
    assert res.exit_code == 2, res.output
    assert message in res.output
