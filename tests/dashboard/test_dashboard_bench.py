"""``fabloop bench dashboard`` on a small campaign: one JSON object with the figures."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from fabloop.cli import app


def test_bench_dashboard_json_on_a_small_campaign() -> None:
    args = [
        "bench",
        "dashboard",
        "--json",
        "--wafers",
        "3",
        "--robots",
        "3",
        "--trials",
        "4",
        "--requests",
        "2",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["campaign"] == {"wafers": 3, "robots_per_wafer": 3, "trials_per_robot": 4, "trials": 36}
    for key in ("page", "data", "data_shared", "poll_304"):
        assert out[key]["n"] == 2 and out[key]["p50_ms"] > 0
    assert out["target_ms"] == 300.0 and isinstance(out["meets_target"], bool)
    assert out["data_bytes"] > 1000 and out["gp_fit_s"] > 0
