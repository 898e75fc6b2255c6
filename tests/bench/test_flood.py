"""``fabloop bench flood``: a 1-second run on SQLite (the JSON's shape, both phases, the flooder's
answers counted, no victim errors). The figures themselves are not asserted (docs/results/benchmarks)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_smoke_run_measures_both_phases() -> None:
    from fabloop.cli import app

    args = ["bench", "flood", "--seconds", "1", "--victims", "1", "--flood-threads", "2", "--json"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["db"] == "sqlite" and r["victims"] == 1 and r["server_processes"] == 1
    for phase in ("alone", "flood"):
        a = r[phase]["all"]
        assert a["count"] >= 1 and a["errors"] == {}, (phase, a)
        assert {"claim", "trials"} <= set(r[phase]["routes"])
    assert sum(r["flooder"]["answers"].values()) >= 1
    assert set(r["flooder"]["answers"]) <= {"200", "429"}
    assert isinstance(r["met"], bool) and "server_log_tail" not in r
