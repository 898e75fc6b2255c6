"""``fabloop bench transfer --preset quick``: both arms run on the same robots, and the figures add up."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from fabloop.bench.transfer import BEST_AFTER, _robot_figures
from fabloop.cli import app


def test_quick_preset_runs_both_arms_and_writes_its_files(tmp_path) -> None:
    res = CliRunner().invoke(
        app, ["bench", "transfer", "--preset", "quick", "--json", "--out", str(tmp_path)]
    )
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert r["realities"] == ["moderate"] and r["physical"] == 4 and r["simulated"] == 4
    (task,) = r["tasks"]
    (robot,) = task["robots"]
    prior, alone = robot["arms"]["sim_prior"], robot["arms"]["physical_only"]
    assert len(prior["true"]) == len(alone["true"]) == 4
    assert prior["true"] != alone["true"]  # two searches, two streams
    assert set(r["summary"]["moderate"]) >= {"sim_prior", "physical_only"}
    assert json.loads((tmp_path / "summary.json").read_text())["preset"] == "quick"
    assert "| moderate | sim prior |" in (tmp_path / "table.md").read_text()


def test_robot_figures_count_experiments_to_90pct_of_the_best_known() -> None:
    robot = {
        "arms": {
            "sim_prior": {"true": [9.0, 1.0, 10.0] + [0.0] * 17, "correlation": 0.8},
            "physical_only": {"true": [1.0, 2.0, 3.0] + [5.0] * 17, "correlation": None},
        }
    }
    f = _robot_figures(robot, 20)
    assert f["sim_prior"]["to_90pct"] == 1 and f["physical_only"]["to_90pct"] == 21  # 9 >= 0.9 * 10; never
    assert [f["physical_only"][f"best_after_{k}"] for k in BEST_AFTER] == [5.0, 5.0, 5.0]
    assert f["sim_prior"]["best"] == 10.0
    none = _robot_figures({"arms": {a: {"true": [-1.0] * 20} for a in ("sim_prior", "physical_only")}}, 20)
    assert none["sim_prior"]["to_90pct"] is None  # no positive best: no 90 % figure
