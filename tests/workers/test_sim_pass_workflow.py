"""The sim-to-real workflow end to end (issue 15, item 3): real ``fabloop serve`` and ``fabloop worker``
processes on a mixed campaign with a sim pass (docs/runbook.md, "A mixed-fidelity campaign").

A sim worker pre-tunes each robot of a fabricated wafer (``sim_trials_per_robot`` simulated trials),
completing its sim pass gives the robot back, and a ``command`` stand worker then tunes it with the
physical budget, starting from what the model knows: the first physical trial of a pre-tuned robot is
its best simulated controller (``simulated_starts``, docs/algorithm.md §9). On the second wafer both
workers run at once: the sim worker pre-tunes robots while the stand tests the others.

Every wait is for a state (bounded); nothing sleeps for a fixed time.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest
from harness import STAND_DRIVER, Deployment, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

SIM_BUDGET = 2
PHYSICAL_BUDGET = 3
K = 3


def _sim_passes_done(d: Deployment, campaign_id: int) -> int:
    return len(d.sql("SELECT id FROM event WHERE kind = 'sim_pass_done' AND campaign_id = :c", c=campaign_id))


def test_a_mixed_campaign_with_a_sim_worker_and_a_stand(tmp_path: Path) -> None:
    driver = tmp_path / "driver.py"
    driver.write_text(STAND_DRIVER)
    with Deployment(tmp_path, reaper_interval_s=0.5) as d:
        campaign = d.create_campaign(
            name="sim-to-real",
            auto_fabricate=True,
            wafer_capacity=K,
            wafer_budget=2,
            trials_per_robot=PHYSICAL_BUDGET,
            n_init_controllers=1,
            evaluators=["sim", "command"],
            results_fidelity="physical",
            sim_trials_per_robot=SIM_BUDGET,
            lease_s=10.0,
        )
        cid = campaign["id"]
        assert campaign["sim_trials_per_robot"] == SIM_BUDGET
        sim = d.start_worker("sim-1", "--campaign", str(cid))
        # wafer 0: the sim passes first, so that the stand starts every robot from its sim pass
        wait_for(lambda: _sim_passes_done(d, cid) == K, timeout_s=120, what="wafer 0's sim passes")
        stand = d.start_worker(
            "stand-1",
            "--evaluator",
            "command",
            "--command",
            f"{sys.executable} {driver} ok",
            "--campaign",
            str(cid),
        )
        done = d.wait_campaign_complete(cid, timeout_s=180)
        stand.stop(timeout_s=30)
        sim.stop(timeout_s=30)

        # -- every robot: at most the sim budget simulated, exactly the physical budget physical --------
        rows = d.sql(
            'SELECT t.robot_id, t."index", t.provenance_kind, t.controller, t.reward, t.worker, r.status '
            "FROM controller_trial t JOIN robot r ON r.id = t.robot_id WHERE t.campaign_id = :c "
            'ORDER BY t.robot_id, t."index"',
            c=cid,
        )
        by_robot: dict[int, list[dict[str, Any]]] = defaultdict(list)
        for row in rows:
            if isinstance(row["controller"], str):  # SQLite hands JSON columns back as text here
                row["controller"] = json.loads(row["controller"])
            by_robot[row["robot_id"]].append(row)
        robots = [r for w in d.wafers(cid) for r in w["robots"]]
        assert len(robots) == 2 * K and all(r["status"] == "done" for r in robots)
        for robot in robots:
            trials = by_robot[robot["id"]]
            simulated = [t for t in trials if t["provenance_kind"] == "sim"]
            physical = [t for t in trials if t["provenance_kind"] == "real"]
            assert len(simulated) <= SIM_BUDGET and len(physical) == PHYSICAL_BUDGET, robot
            assert {t["worker"] for t in simulated} <= {"sim-1"} and {t["worker"] for t in physical} == {
                "stand-1"
            }
            assert [t["index"] for t in trials] == list(range(len(trials)))  # one index space, no gap
            # the robot's best is its physical best (results_fidelity physical)
            assert robot["best_reward"] is not None
            assert robot["best_reward_any"] == pytest.approx(max(t["reward"] for t in physical))
            # a pre-tuned robot's sim pass came before the stand, and the stand started from it
            if len(simulated) == SIM_BUDGET and trials[0]["provenance_kind"] == "sim":
                assert [t["provenance_kind"] for t in trials[:SIM_BUDGET]] == ["sim"] * SIM_BUDGET
                best_sim = max(simulated, key=lambda t: (t["reward"], -t["index"]))
                assert physical[0]["controller"] == pytest.approx(best_sim["controller"], rel=1e-9, abs=1e-9)
        wafer0 = [r for w in d.wafers(cid) if w["index"] == 0 for r in w["robots"]]
        assert all(len([t for t in by_robot[r["id"]] if t["provenance_kind"] == "sim"]) == 2 for r in wafer0)
        assert done["best"]["reward"] == max(r["best_reward"] for r in robots)

        # -- the workers: the sim passes were successes, never a lost lease ------------------------------
        sim_done = [e.data for e in sim.events("completed")]
        assert sim_done and all(e["sim_pass"] is True for e in sim_done)
        assert not sim.events("trial_rejected") and not stand.events("trial_rejected")
        (stopped,) = sim.events("worker_stopped")
        assert stopped.data["robots"]["lease_lost"] == 0 and stopped.data["exit_code"] == 0
        assert stopped.data["robots"]["completed"] == len(sim_done)
        (stopped,) = stand.events("worker_stopped")
        assert stopped.data["robots"]["lease_lost"] == 0 and stopped.data["robots"]["completed"] == 2 * K
        # the claims: one sim-pass claim per pre-tuned robot, completed; one stand claim per robot
        claims = d.sql("SELECT worker, status, sim_pass FROM claim WHERE campaign_id = :c", c=cid)
        assert all(c["status"] == "completed" for c in claims), claims
        assert {bool(c["sim_pass"]) for c in claims if c["worker"] == "sim-1"} == {True}
        assert len([c for c in claims if c["worker"] == "stand-1"]) == 2 * K
        assert d.ledger(cid).ok
