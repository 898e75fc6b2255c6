"""Real ``fabloop serve`` and ``fabloop worker`` processes over HTTP: campaigns, kill -9, SIGSTOP, restarts.

Timers follow the test values of docs/reliability.md §1: lease L = 2 s, reaper S = 0.5 s, reclaim bound L + S + 1 s.
Episodes are 40 control steps (``--sim-steps 40``) so a trial takes about 0.1 s of simulation.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from harness import STAND_DRIVER as DRIVER
from harness import Deployment, WorkerProc, as_epoch_s, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

LEASE_S = 2.0
REAPER_S = 0.5
RECLAIM_BOUND_S = LEASE_S + REAPER_S + 1.0
SIM_STEPS = 40


def _posted_by_robot(worker: WorkerProc) -> dict[int, int]:
    counts: dict[int, int] = {}
    for e in worker.posted():
        counts[e["robot_id"]] = counts.get(e["robot_id"], 0) + 1
    return counts


def _assert_robots_fully_tuned(d: Deployment, campaign_id: int, trials_per_robot: int) -> None:
    rows = d.trial_rows(campaign_id)
    by_robot: dict[int, list[int]] = {}
    for r in rows:
        by_robot.setdefault(int(r["robot_id"]), []).append(int(r["index"]))
    for robot_id, indices in by_robot.items():
        assert sorted(indices) == list(range(trials_per_robot)), (
            f"robot {robot_id}: indices {sorted(indices)}"
        )
    for wafer in d.wafers(campaign_id):
        for robot in wafer["robots"]:
            assert robot["status"] == "done", robot
            assert robot["n_trials"] == trials_per_robot


def _stop_all(workers: list[WorkerProc]) -> list[int | None]:
    return [w.stop(timeout_s=20) for w in workers]


# ------------------------------------------------------------------------------------------------ campaign


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_small_campaign_completes_with_two_workers(tmp_path: Path, backend: str) -> None:
    from optimizer import Space, UcbSettings, propose_wafer
    from service.planning import wafer_rng
    from sim.config import SimConfig

    with Deployment(tmp_path, backend=backend, reaper_interval_s=REAPER_S) as d:
        campaign = d.create_campaign(wafer_capacity=3, wafer_budget=2, trials_per_robot=5, lease_s=LEASE_S)
        started = time.monotonic()
        workers = [d.start_worker("w1"), d.start_worker("w2")]
        done = d.wait_campaign_complete(campaign["id"], timeout_s=120)
        duration = time.monotonic() - started
        codes = _stop_all(workers)
        print(
            f"\n[{backend}] small campaign 2 wafers x 3 robots x 5 trials, 2 workers: {duration:.1f} s "
            f"(including worker start-up)"
        )

        assert codes == [0, 0]
        assert done["counts"]["trials"] == 30 and done["best"] is not None
        report = d.ledger(campaign["id"])
        print(f"[{backend}] ledger: {report.summary()}")
        assert report.ok and report.acked == 30, report
        _assert_robots_fully_tuned(d, campaign["id"], 5)
        assert {e["worker"] for w in workers for e in w.posted()} == {"w1", "w2"}  # both took part

        trials = d.trials(campaign["id"])
        expected_hash = SimConfig(n_control_steps=SIM_STEPS).config_hash()
        assert all(
            t["provenance"]["kind"] == "sim" and t["provenance"]["config_hash"] == expected_hash
            for t in trials
        )

        # Wafer 1 came from the batch BO: it is exactly what propose_wafer gives on wafer 0's results
        # (morphology, best reward). Where the morphology model sees signal in them that is not the
        # data-free initial design; where it sees none (short episodes barely move the robots), the
        # optimizer proposes a space-filling batch on purpose (docs/robust-search.md), which is then the
        # same as the data-free draw of that wafer's stream, and must not repeat wafer 0.
        wafers = d.wafers(campaign["id"])
        assert [w["index"] for w in wafers] == [0, 1]
        space = Space.from_dicts(
            [{k: p[k] for k in ("name", "low", "high", "unit")} for p in campaign["morphology_space"]]
        )
        robots0 = sorted(wafers[0]["robots"], key=lambda r: r["id"])
        X_done = np.array([r["morphology"] for r in robots0])
        y_done = np.array([r["best_reward"] for r in robots0])
        common = dict(
            space=space, K=3, init_design=campaign["init_design"], ucb=UcbSettings.from_dict(campaign["ucb"])
        )
        bo = propose_wafer(X_done=X_done, y_done=y_done, rng=wafer_rng(campaign["seed"], 1), **common)
        blind = propose_wafer(X_done=None, y_done=None, rng=wafer_rng(campaign["seed"], 1), **common)
        got = np.array([r["morphology"] for r in sorted(wafers[1]["robots"], key=lambda r: r["slot"])])
        np.testing.assert_allclose(got, bo, atol=1e-6)
        if np.allclose(bo, blind, atol=1e-9):  # the no-signal fallback
            assert np.min(np.abs(got[:, None, :] - X_done[None, :, :]).max(axis=2)) > 1e-3
        else:
            assert not np.allclose(got, blind, atol=1e-3)
        events = d.sql(
            "SELECT kind, wafer_id FROM event WHERE campaign_id = :c ORDER BY id", c=campaign["id"]
        )
        kinds = [(e["kind"], e["wafer_id"]) for e in events]
        assert kinds.index(("wafer_completed", wafers[0]["id"])) < kinds.index(
            ("wafer_proposed", wafers[1]["id"])
        )


# ------------------------------------------------------------------------------------------------ kill -9


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_kill9_worker_mid_robot_is_reclaimed_with_nothing_lost(tmp_path: Path, backend: str) -> None:
    budget = 20
    with Deployment(tmp_path, backend=backend, reaper_interval_s=REAPER_S) as d:
        campaign = d.create_campaign(
            wafer_capacity=2, wafer_budget=1, trials_per_robot=budget, lease_s=LEASE_S
        )
        victim = d.start_worker("victim", "--concurrency", "2")
        wait_for(
            lambda: len(victim.events("claimed")) == 2, timeout_s=40, what="the victim to claim both robots"
        )
        rescuer = d.start_worker("rescuer", "--concurrency", "2")
        wait_for(lambda: rescuer.events("worker_started"), timeout_s=40, what="the rescuer to start")
        wait_for(
            lambda: len(_posted_by_robot(victim)) == 2 and min(_posted_by_robot(victim).values()) >= 2,
            timeout_s=40,
            what="the victim to post 2 trials on each robot",
        )
        killed_at = victim.kill()
        victim_posted = _posted_by_robot(victim)
        assert max(victim_posted.values()) < budget, (
            "the victim finished before it was killed; raise the budget"
        )

        d.wait_campaign_complete(campaign["id"], timeout_s=90)
        assert _stop_all([rescuer]) == [0]

        reclaims = []
        for robot_id in victim_posted:
            claims = d.claim_rows(robot_id)
            assert len(claims) == 2, claims
            assert claims[0]["worker"].startswith("victim") and claims[0]["status"] == "expired"
            assert claims[1]["worker"].startswith("rescuer") and claims[1]["epoch"] > claims[0]["epoch"]
            reclaims.append(as_epoch_s(claims[1]["claimed_at"]) - killed_at)
        print(
            f"\n[{backend}] kill -9 mid-robot: victim had posted {sorted(victim_posted.values())} trials; "
            f"reclaimed after {', '.join(f'{r:.2f}' for r in reclaims)} s (bound L+S+1 = {RECLAIM_BOUND_S} s)"
        )
        assert all(0 < r <= RECLAIM_BOUND_S for r in reclaims), reclaims

        report = d.ledger(campaign["id"])
        print(f"[{backend}] ledger: {report.summary()}")
        assert report.ok, report
        assert report.acked >= sum(victim_posted.values())
        _assert_robots_fully_tuned(d, campaign["id"], budget)
        # The rescuer resumed: it never re-ran an index the victim had stored. What the victim stored is
        # read from the database: a post in flight at the kill can be stored without its acknowledgement
        # reaching the victim's log (the ledger allows it as in-flight).
        victim_acked = {(e["robot_id"], e["index"]) for e in victim.posted()}
        victim_stored = {
            (r["robot_id"], r["index"]) for r in d.trial_rows() if r["worker"].startswith("victim")
        }
        rescuer_slots = {(e["robot_id"], e["index"]) for e in rescuer.posted()}
        assert victim_acked <= victim_stored and len(victim_stored) - len(victim_acked) <= 2
        assert not victim_stored & rescuer_slots
        assert len(victim_stored) + len(rescuer_slots) == 2 * budget


# ------------------------------------------------------------------------------------------------ SIGSTOP


def test_sigstopped_zombie_gets_409_changes_nothing_and_recovers(tmp_path: Path) -> None:
    with Deployment(tmp_path, reaper_interval_s=REAPER_S) as d:
        campaign = d.create_campaign(wafer_capacity=1, wafer_budget=1, trials_per_robot=30, lease_s=LEASE_S)
        zombie = d.start_worker("zombie")
        wait_for(lambda: zombie.events("claimed"), timeout_s=40, what="the zombie to claim")
        rescuer = d.start_worker("rescuer")
        wait_for(lambda: rescuer.events("worker_started"), timeout_s=40, what="the rescuer to start")
        wait_for(lambda: len(zombie.posted()) >= 2, timeout_s=30, what="the zombie to post")
        old_claim = zombie.events("claimed")[0].data["claim_id"]
        stopped_at = zombie.signal(signal.SIGSTOP)
        time.sleep(2 * LEASE_S + REAPER_S)  # well past its lease: the rescuer has re-claimed by now
        rows_before = {r["trial_id"] for r in d.trial_rows() if r["claim_id"] == old_claim}
        resumed_at = zombie.signal(signal.SIGCONT)
        assert len(d.claim_rows()) >= 2, "the robot was not re-claimed during the pause"

        wait_for(
            lambda: zombie.events("lease_lost"), timeout_s=10, what="the zombie to see its lease is lost"
        )
        d.wait_campaign_complete(campaign["id"], timeout_s=90)
        time.sleep(0.5)
        assert zombie.alive(), "the zombie crashed after SIGCONT:\n" + zombie.log_text()[-2000:]

        lost = zombie.events("lease_lost")[0].data
        assert lost["claim_id"] == old_claim and "409" in lost["reason"]
        # An ack the zombie logs after SIGCONT may be of a post the server stored before the pause (the
        # answer arrived, or the line was written, only after it resumed, as on a loaded machine); no
        # write of the old claim may be stored after the pause.
        late_acks = [e for e in zombie.posted() if e["claim_id"] == old_claim and e["ts"] > resumed_at]
        stored_before = {str(uuid.UUID(str(t))) for t in rows_before}
        assert {e["trial_id"] for e in late_acks} <= stored_before, (late_acks, stored_before)
        rows_after = {r["trial_id"] for r in d.trial_rows() if r["claim_id"] == old_claim}
        assert rows_after == rows_before  # its late writes changed nothing
        rejected = zombie.events("trial_rejected")
        print(
            f"\nSIGSTOP {resumed_at - stopped_at:.1f} s: zombie's late posts rejected: {len(rejected)}, "
            f"lease loss seen {lost['ts'] - resumed_at:.2f} s after SIGCONT ({lost['reason'][:60]})"
        )
        assert all(e.data["status"] == 409 for e in rejected)

        report = d.ledger(campaign["id"])
        assert report.ok, report
        _assert_robots_fully_tuned(d, campaign["id"], 30)
        assert not zombie.events("robot_crashed") and not zombie.events("worker_crashed")
        assert _stop_all([zombie, rescuer]) == [0, 0]


# ------------------------------------------------------------------------------------------------ restarts


def test_server_restart_mid_run_workers_reconnect(tmp_path: Path) -> None:
    lease_s = 30.0  # longer than the restart (a few s, more on a loaded box): leases must survive it (R5)
    with Deployment(tmp_path, reaper_interval_s=REAPER_S) as d:
        campaign = d.create_campaign(wafer_capacity=3, wafer_budget=2, trials_per_robot=5, lease_s=lease_s)
        workers = [d.start_worker("w1"), d.start_worker("w2")]
        wait_for(lambda: len(d.trial_rows()) >= 4, timeout_s=60, what="trials before the restart")
        restart_started = time.time()
        killed_at, healthy_at = d.restart_server(down_s=1.0)
        downtime = healthy_at - killed_at
        back_at = time.time()
        d.wait_campaign_complete(campaign["id"], timeout_s=90)
        codes = _stop_all(workers)

        outages = [
            e for w in workers for e in w.events() if e.event in ("server_unavailable", "heartbeat_failed")
        ]
        first_after = min(e["ts"] for w in workers for e in w.posted() if e["ts"] > back_at)
        print(
            f"\nserver kill -9 + restart: down {downtime:.1f} s; workers hit {len(outages)} failed requests; "
            f"first trial acknowledged {first_after - back_at:.2f} s after the server was back"
        )
        assert codes == [0, 0]
        assert outages, "the workers never noticed the outage"
        assert first_after - back_at <= 30
        assert downtime < lease_s
        claims = d.claim_rows()
        assert not [c for c in claims if c["status"] == "expired"], (
            "a lease was reaped although the outage < L"
        )
        assert not [e for w in workers for e in w.events("lease_lost")]
        report = d.ledger(campaign["id"])
        assert report.ok and report.acked == 30, report
        _assert_robots_fully_tuned(d, campaign["id"], 5)
        assert restart_started < back_at


def test_sigterm_posts_the_current_trial_and_releases(tmp_path: Path) -> None:
    with Deployment(tmp_path, reaper_interval_s=REAPER_S) as d:
        campaign = d.create_campaign(wafer_capacity=1, wafer_budget=1, trials_per_robot=40, lease_s=LEASE_S)
        worker = d.start_worker("w1")
        wait_for(lambda: len(worker.posted()) >= 3, timeout_s=40, what="trials")
        worker.signal(signal.SIGTERM)
        assert worker.wait(timeout_s=20) == 0
        claims = d.claim_rows()
        assert len(claims) == 1 and claims[0]["status"] == "released", claims
        report = d.ledger(campaign["id"])
        assert report.ok, report
        posting = {e.data["trial_id"] for e in worker.events("trial_posting")}
        posted = {e["trial_id"] for e in worker.posted()}
        assert posting == posted  # the trial running at SIGTERM was finished and posted, none dropped
        robot = d.wafers(campaign["id"])[0]["robots"][0]
        assert robot["status"] == "ready" and robot["n_trials"] == len(posted) < 40
        assert worker.events("released")


# ------------------------------------------------------------------------------------------------ evaluators


def test_command_evaluator_process(tmp_path: Path) -> None:
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    with Deployment(tmp_path, reaper_interval_s=REAPER_S) as d:
        campaign = d.create_campaign(
            wafer_capacity=1, wafer_budget=1, trials_per_robot=3, n_init_controllers=1, lease_s=LEASE_S
        )
        broken = d.create_campaign(wafer_capacity=1, wafer_budget=1, trials_per_robot=3, lease_s=LEASE_S)
        bad = d.start_worker(
            "bad",
            "--evaluator",
            "command",
            "--command",
            f"{sys.executable} {driver} fail",
            "--once",
            "--campaign",
            str(broken["id"]),
        )
        good = d.start_worker(
            "good",
            "--evaluator",
            "command",
            "--command",
            f"{sys.executable} {driver} ok",
            "--station",
            "stand-9",
            "--operator",
            "ana",
            "--once",
            "--campaign",
            str(campaign["id"]),
        )
        assert bad.wait(timeout_s=60) == 0
        failure = bad.events("evaluation_failed")
        assert (
            failure
            and "status 4" in failure[0].data["error"]
            and "motor driver not found" in failure[0].data["error"]
        )
        assert not d.trial_rows(broken["id"])
        broken_claims = [c for c in d.claim_rows() if c["worker"] == "bad"]
        assert len(broken_claims) == 1 and broken_claims[0]["status"] == "released"
        assert d.wafers(broken["id"])[0]["robots"][0]["status"] == "ready"  # offered again

        assert good.wait(timeout_s=60) == 0
        trials = d.trials(campaign["id"])
        assert len(trials) == 3
        for t in trials:
            controller = dict(
                zip([p["name"] for p in campaign["controller_space"]], t["controller"], strict=True)
            )
            assert t["reward"] == pytest.approx(controller["amp_vert"] + controller["gain_left"], abs=1e-5)
            assert t["metrics"]["dx"] == pytest.approx(controller["amp_vert"])
            assert t["provenance"]["kind"] == "real" and t["provenance"]["station"] == "stand-9"
            assert t["provenance"]["operator"] == "ana"
        assert d.campaign(campaign["id"])["status"] == "complete"


def test_manual_evaluator_driven_through_stdin(tmp_path: Path) -> None:
    with Deployment(tmp_path, reaper_interval_s=REAPER_S) as d:
        campaign = d.create_campaign(
            wafer_capacity=1, wafer_budget=1, trials_per_robot=2, n_init_controllers=1, lease_s=LEASE_S
        )
        worker = d.start_worker(
            "stand",
            "--evaluator",
            "manual",
            "--station",
            "stand-1",
            "--operator",
            "bo",
            "--once",
            stdin=subprocess.PIPE,
        )
        assert worker.popen is not None and worker.popen.stdin is not None
        # trial 1: a typo, then 0.5 m forward and 0.1 m drift; trial 2: 0.7 m, no drift typed. Each is
        # confirmed (Enter) and then sent (Enter).
        worker.popen.stdin.write(b"half a metre\n0.5\n0.1\n\n\n0.7\n\n\n\n")
        worker.popen.stdin.close()
        assert worker.wait(timeout_s=60) == 0
        out = (tmp_path / "stand.out").read_text()
        assert "trial 1 of 2" in out and "trial 2 of 2" in out and "stand stand-1" in out
        assert "cpg_freq" in out and "rad/s" in out and "not a number" in out
        trials = sorted(d.trials(campaign["id"]), key=lambda t: t["index"])
        assert [t["reward"] for t in trials] == pytest.approx([0.5 - 0.01, 0.7])
        for t in trials:
            assert t["provenance"]["kind"] == "real"
            assert t["provenance"]["station"] == "stand-1" and t["provenance"]["operator"] == "bo"
        assert d.campaign(campaign["id"])["status"] == "complete"


def test_a_failing_driver_ends_in_needs_attention_without_spinning(tmp_path: Path) -> None:
    """Issue 12 item 2: a driver that always fails costs the robot ``max_failures`` claims, then the
    robot needs attention; the worker backs off between failures (longer each time) and a sim worker
    never touches the command-only campaign."""
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    with Deployment(tmp_path, reaper_interval_s=REAPER_S) as d:
        campaign = d.create_campaign(
            wafer_capacity=1,
            wafer_budget=1,
            trials_per_robot=3,
            lease_s=LEASE_S,
            evaluators=["command"],
            max_failures=3,
        )
        sim = d.start_worker("sim")
        bad = d.start_worker(
            "bad",
            "--evaluator",
            "command",
            "--command",
            f"{sys.executable} {driver} fail",
            "--campaign",
            str(campaign["id"]),
        )
        robot = wait_for(
            lambda: (r := d.wafers(campaign["id"])[0]["robots"][0])["status"] == "needs_attention" and r,
            timeout_s=60,
            what="the robot to need attention",
        )
        assert robot["failures"] == 3 and robot["n_trials"] == 0
        d.wait_campaign_complete(campaign["id"], timeout_s=30)  # its only wafer ended
        bad.stop(timeout_s=30)
        sim.stop(timeout_s=30)
        claims = d.claim_rows(robot["id"])
        assert len(claims) == 3 and {c["worker"] for c in claims} == {"bad"}  # no spinning, no sim worker
        assert all(c["status"] == "released" for c in claims)
        waits = [e.data["wait_s"] for e in bad.events("backing_off")]
        assert len(waits) == 3 and waits == sorted(waits) and waits[0] < waits[-1] <= 1.0  # capped
        failures = bad.events("evaluation_failed")
        assert len(failures) == 3 and "status 4" in failures[0].data["error"]
