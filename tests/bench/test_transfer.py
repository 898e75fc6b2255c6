"""``fabloop bench transfer``: both arms run on the same robots (and, with ``--wafers``, the same first
wafer), the figures add up, and a campaign plans its wafers from measured physical bests only."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fabloop.bench.transfer import BEST_AFTER, _robot_figures
from fabloop.bench.transfer_campaign import CampaignSizes, run_campaign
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


# ----------------------------------------------------------------------------- campaigns (--wafers N)


def _fake_evaluators():
    """An analytic stand-in: the physical reward peaks at the middle of both boxes; the simulator's is
    far larger everywhere, so any simulated reward reaching the morphology model would show."""
    from optimizer import PAPER_CONTROLLER_SPACE, PAPER_MORPHOLOGY_SPACE

    def physical(m, x):
        um, ux = PAPER_MORPHOLOGY_SPACE.to_unit(m), PAPER_CONTROLLER_SPACE.to_unit(x)
        return float(10 - np.sum((ux - 0.5) ** 2) - 3 * np.sum((um - 0.5) ** 2))

    def simulate(m, x):
        return 1000.0 + physical(m, x)

    return simulate, physical


def test_campaigns_share_the_first_wafer_and_plan_from_measured_physical_bests() -> None:
    from optimizer import PAPER_MORPHOLOGY_SPACE, propose_wafer

    simulate, physical = _fake_evaluators()
    sizes = CampaignSizes(wafers=2, wafer_size=2, physical=3, simulated=3)

    def noise(rng):
        return float(0.1 * rng.standard_normal())

    runs = {
        arm: run_campaign(arm, sizes, seed=3, simulate=simulate, physical=physical, noise=noise)
        for arm in ("sim_prior", "physical_only")
    }
    first = [[r["morphology"] for r in runs[a]["wafers"][0]] for a in runs]
    assert first[0] == first[1]  # one initial design for both arms
    for run in runs.values():
        robots = run["wafers"][0]
        assert all(len(r["measured"]) == len(r["true"]) == 3 for r in robots)
        assert all(r["measured"] != r["true"] for r in robots)  # the noise is in what the search sees
        # The second wafer is what the morphology model proposes from the first wafer's measured
        # physical bests, nothing simulated (1000 + ... would change the proposal).
        expected = propose_wafer(
            space=PAPER_MORPHOLOGY_SPACE,
            X_done=np.asarray([r["morphology"] for r in robots]),
            y_done=np.asarray([max(r["measured"]) for r in robots]),
            K=2,
            rng=np.random.default_rng([3, 11, 1]),
        )
        assert np.allclose([r["morphology"] for r in run["wafers"][1]], expected)
        every = [max(r["true"]) for w in run["wafers"] for r in w]
        assert run["best_after_wafer"] == [max(every[:2]), max(every)]
    assert all("sim_best" in r and r["sim_best"] > 990 for r in runs["sim_prior"]["wafers"][0])
    assert all("sim_best" not in r for r in runs["physical_only"]["wafers"][0])
    with pytest.raises(ValueError, match="arm is one of"):
        run_campaign("both", sizes, seed=0, simulate=simulate, physical=physical, noise=noise)


def test_quick_campaign_run_reports_the_campaigns_best_per_wafer(tmp_path) -> None:
    res = CliRunner().invoke(
        app, ["bench", "transfer", "--preset", "quick", "--wafers", "2", "--json", "--out", str(tmp_path)]
    )
    assert res.exit_code == 0, res.output
    r = json.loads(res.stdout)
    assert (r["benchmark"], r["wafers"], r["wafer_size"], r["physical"]) == ("transfer-campaign", 2, 2, 4)
    (task,) = r["tasks"]
    for arm in ("sim_prior", "physical_only"):
        best = r["summary"]["moderate"][arm]["best_after_wafer"]
        assert len(best) == 2 and best[0] <= best[1]  # a running best
        assert [len(w) for w in task["campaigns"][arm]["wafers"]] == [2, 2]
    assert "| moderate | sim prior |" in (tmp_path / "table.md").read_text()
    assert (tmp_path / "campaign_best.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
