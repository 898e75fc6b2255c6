"""Smoke test of ``fabloop bench service``: it starts a real server, measures, and prints one JSON object."""

from __future__ import annotations

import json

import pg
import pytest
from typer.testing import CliRunner

from fabloop.cli import app


@pytest.mark.parametrize(
    ("db", "grow_to"),
    [("sqlite", 0), ("postgres", 3000)],  # PostgreSQL also runs the COPY growth path, a little
)
def test_bench_service_runs_and_reports(db: str, grow_to: int) -> None:
    if db == "postgres":
        pg.require_pg()
    args = ["bench", "service", "--json", "--seconds", "1", "--clients", "2", "--grow-to", str(grow_to)]
    result = CliRunner().invoke(app, [*args, "--db", db])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["db"] == ("sqlite" if db == "sqlite" else "postgresql")
    assert report["errors"] == 0
    for phase in ("posts", "claims"):
        assert report[phase]["count"] > 0 and report[phase]["p50_ms"] > 0
        assert report[phase]["p99_ms"] >= report[phase]["p50_ms"]
    sizes = [g["trials"] for g in report["growth"]]
    assert len(sizes) == (1 if grow_to == 0 else 2)
    if grow_to:
        assert sizes[-1] >= grow_to and "growth_ratio_p50" in report
    assert set(report["met"]) >= {"posts_per_s", "p99_ms"}
