"""The worker loop against the in-memory service: budget, resume, lease loss, outages, sharing, shutdown."""

from __future__ import annotations

import threading
import time

import pytest
from worker_fakes import FakeEvaluator, FakeService, make_settings, robot_run

from workers.client import ServiceClient
from workers.evaluators import EvaluationFailed, TrialSpec
from workers.loop import EXIT_FATAL, RobotOutcome, RobotRun, SlotStats, StopSignal, Worker

CTRL = [20.0, 0.5, 0.1, 0.1, 0.05, 0.05, 0.8, 0.8]


def _run_one(
    service: FakeService,
    client: ServiceClient,
    evaluator: FakeEvaluator,
    *,
    stop: StopSignal | None = None,
    **settings: object,
) -> tuple[RobotOutcome, SlotStats]:
    grant = client.claim(worker_name="w")
    assert grant is not None
    stats = SlotStats()
    with robot_run(client, grant, evaluator, stop=stop, stats=stats, **settings) as run:
        return run.run(), stats


def test_a_robot_is_tuned_to_its_budget_and_completed(service: FakeService, client: ServiceClient) -> None:
    outcome, stats = _run_one(service, client, FakeEvaluator())
    assert outcome is RobotOutcome.COMPLETED
    trials = service.robot_trials(1)
    assert [t["index"] for t in trials] == list(range(service.trials_per_robot))
    assert [t["phase"] for t in trials] == ["init"] * service.n_init + ["bo"] * (
        service.trials_per_robot - service.n_init
    )
    assert all(t["provenance"]["config_hash"] == "fake" for t in trials)
    assert service.robots[1].status == "done" and stats.trials_posted == service.trials_per_robot
    assert service.count("POST", "/complete", 200) == 1


def test_resume_tells_posted_trials_and_repeats_none(service: FakeService, client: ServiceClient) -> None:
    service.add_trial(1, 0, CTRL, 0.2)
    service.add_trial(1, 1, [10.0, 0.0, 0.2, 0.2, 0.1, 0.1, 0.6, 0.6], 0.4)
    evaluator = FakeEvaluator()
    outcome, stats = _run_one(service, client, evaluator)
    assert outcome is RobotOutcome.COMPLETED
    assert [t.index for t in evaluator.calls] == [2, 3]  # the budget counts the posted ones
    assert [t["index"] for t in service.robot_trials(1)] == [0, 1, 2, 3]
    assert stats.trials_posted == 2
    # Both posted trials were in the random phase (n_init = 2), so the resumed ones come from the model.
    assert [t["phase"] for t in service.robot_trials(1)][2:] == ["bo", "bo"]


def test_a_robot_already_at_its_budget_is_just_completed(service: FakeService, client: ServiceClient) -> None:
    for i in range(service.trials_per_robot):
        service.add_trial(1, i, CTRL, 0.1 * i)
    evaluator = FakeEvaluator()
    outcome, _ = _run_one(service, client, evaluator)
    assert outcome is RobotOutcome.COMPLETED and not evaluator.calls


def test_lease_stolen_mid_robot_stops_without_further_posts(
    service: FakeService, client: ServiceClient
) -> None:
    def before(trial: TrialSpec) -> None:
        if trial.index == 1:
            service.steal(1)  # another worker holds the robot now

    outcome, _ = _run_one(service, client, FakeEvaluator(before=before, delay_s=0.05))
    assert outcome is RobotOutcome.LEASE_LOST
    assert [t["index"] for t in service.robot_trials(1)] == [0]
    assert service.count("POST", "/trials", 409) == 1  # the finished trial's one attempt, not retried
    assert service.count("POST", "/complete") == 0 and service.count("POST", "/release") == 0


def test_heartbeat_409_cancels_the_running_trial(service: FakeService, client: ServiceClient) -> None:
    service.lease_s = 0.6  # heartbeat every 0.2 s

    def before(trial: TrialSpec) -> None:
        if trial.index == 1:
            threading.Timer(0.1, service.steal, args=(1,)).start()

    started = time.monotonic()
    outcome, _ = _run_one(service, client, FakeEvaluator(before=before, delay_s=3.0, slow_index=1))
    assert outcome is RobotOutcome.LEASE_LOST
    assert time.monotonic() - started < 2.0  # trial 1 would take 3 s; the 409 cut it short
    assert service.count("POST", "/heartbeat", 409) == 1
    assert [t["index"] for t in service.robot_trials(1)] == [0]


def test_heartbeats_keep_a_slow_trial_leased(service: FakeService, client: ServiceClient) -> None:
    service.lease_s = 0.6
    service.trials_per_robot = 2
    outcome, _ = _run_one(service, client, FakeEvaluator(delay_s=1.0))  # each trial lasts > the lease
    assert outcome is RobotOutcome.COMPLETED
    assert service.count("POST", "/heartbeat", 200) >= 6


def test_a_server_outage_is_ridden_out(service: FakeService, client: ServiceClient) -> None:
    def before(trial: TrialSpec) -> None:
        if trial.index == 1:
            service.go_down(1.0)  # shorter than the lease: the claim survives

    service.down_as_connect_error = True
    outcome, _ = _run_one(service, client, FakeEvaluator(before=before), backoff_max_s=0.2)
    assert outcome is RobotOutcome.COMPLETED
    assert [t["index"] for t in service.robot_trials(1)] == list(range(service.trials_per_robot))
    assert any(status == 0 for _, path, status in service.requests if path.endswith("/trials"))


def test_an_outage_longer_than_the_lease_loses_the_robot_cleanly(
    service: FakeService, client: ServiceClient
) -> None:
    service.lease_s = 0.6

    def before(trial: TrialSpec) -> None:
        if trial.index == 1:
            service.go_down(1.5)

    outcome, _ = _run_one(service, client, FakeEvaluator(before=before), backoff_max_s=0.2)
    assert outcome is RobotOutcome.LEASE_LOST
    assert [t["index"] for t in service.robot_trials(1)] == [0]
    assert service.robots[1].status == "ready"  # reaped: another worker may take it


def test_contextual_robot_takes_in_sibling_trials(service: FakeService, client: ServiceClient) -> None:
    service.contextual = True
    service.strategy = "hpc-bbo-contextual"
    service.trials_per_robot = 6
    service.add_robot(2, [0.8, 0.8, 0.8])
    service.robots[2].status = "claimed"  # a sibling tuned elsewhere
    for i in range(4):
        service.add_trial(2, i, CTRL, 0.1 * i)
    grant = client.claim()
    assert grant is not None and grant.robot.id == 1

    seen: list[int] = []

    def before(trial: TrialSpec) -> None:
        seen.append(run_ref["run"].__dict__["_cursor"] or 0)
        if trial.index == 0:
            service.add_trial(2, 4, CTRL, 0.9)  # the sibling posts while robot 1 is tuned

    run_ref: dict[str, RobotRun] = {}
    with robot_run(client, grant, FakeEvaluator(before=before), sync_every=2) as run:
        run_ref["run"] = run
        assert run.run() is RobotOutcome.COMPLETED
    trials = service.robot_trials(1)
    # With 4 sibling trials told at claim, robot 1 skips the random phase entirely.
    assert [t["phase"] for t in trials] == ["bo"] * 6
    assert seen[0] == 4 and max(seen) > 4  # the cursor moved past the sibling's later trial


def test_graceful_stop_posts_the_current_trial_then_releases(
    service: FakeService, client: ServiceClient
) -> None:
    stop = StopSignal(5.0)

    def before(trial: TrialSpec) -> None:
        if trial.index == 1:
            stop.request("test")

    outcome, _ = _run_one(service, client, FakeEvaluator(before=before, delay_s=0.1), stop=stop)
    assert outcome is RobotOutcome.RELEASED
    assert [t["index"] for t in service.robot_trials(1)] == [0, 1]  # trial 1 finished and was posted
    assert service.robots[1].status == "ready"


def test_abort_abandons_the_current_trial_unposted(service: FakeService, client: ServiceClient) -> None:
    stop = StopSignal(5.0)

    def before(trial: TrialSpec) -> None:
        if trial.index == 1:
            threading.Timer(0.1, stop.request, args=("first",)).start()
            threading.Timer(0.2, stop.request, args=("second",)).start()

    started = time.monotonic()
    outcome, _ = _run_one(service, client, FakeEvaluator(before=before, delay_s=3.0, slow_index=1), stop=stop)
    assert outcome is RobotOutcome.RELEASED
    assert time.monotonic() - started < 2.0
    assert [t["index"] for t in service.robot_trials(1)] == [0]
    assert service.robots[1].status == "ready"


def test_a_failed_evaluation_releases_the_robot(service: FakeService, client: ServiceClient) -> None:
    def before(trial: TrialSpec) -> None:
        if trial.index == 1:
            raise EvaluationFailed("driver crashed")

    outcome, _ = _run_one(service, client, FakeEvaluator(before=before))
    assert outcome is RobotOutcome.EVALUATION_FAILED
    assert service.robots[1].status == "ready" and len(service.robot_trials(1)) == 1


def test_worker_slots_share_the_robots(service: FakeService) -> None:
    for rid in (2, 3, 4):
        service.add_robot(rid, [0.9, 1.0, 1.2])
    settings = make_settings(concurrency=2, once=False)
    client = ServiceClient(service.client(), token=service.token)
    worker = Worker(client, settings, lambda: FakeEvaluator(delay_s=0.02))

    def stop_when_done() -> None:
        while any(r.status != "done" for r in service.robots.values()):
            time.sleep(0.05)
        worker.stop.request("all done")

    threading.Thread(target=stop_when_done, daemon=True).start()
    assert worker.run() == 0
    assert all(len(service.robot_trials(r)) == service.trials_per_robot for r in service.robots)
    names = {c.worker for c in service.claims.values()}
    assert names == {"test-worker/0", "test-worker/1"}
    assert worker.summary()["robots"]["completed"] == 4  # type: ignore[index]


@pytest.mark.parametrize("route", ["/claims", "/complete"])
def test_a_lost_answer_to_claim_or_complete_costs_nothing(service: FakeService, route: str) -> None:
    """The worker retries with the same request: one claim, the robot done, counted completed."""
    service.lose_route, service.lose_answers = route, 1
    worker = Worker(
        ServiceClient(service.client(), token=service.token), make_settings(once=True), FakeEvaluator
    )
    assert worker.run() == 0
    assert service.count("POST", route) == 2 and service.n_claims() == 1
    assert service.robots[1].status == "done" and len(service.robot_trials(1)) == service.trials_per_robot
    assert worker.summary()["robots"]["completed"] == 1  # type: ignore[index]


def test_once_exits_when_nothing_is_ready(service: FakeService) -> None:
    worker = Worker(
        ServiceClient(service.client(), token=service.token), make_settings(once=True), FakeEvaluator
    )
    assert worker.run() == 0
    assert worker.run() == 0  # the only robot is done: nothing to claim, exits at once
    assert worker.summary()["claims"] == 1


def test_bad_token_is_fatal(service: FakeService) -> None:
    worker = Worker(ServiceClient(service.client(), token="nope"), make_settings(), FakeEvaluator)
    assert worker.run() == EXIT_FATAL


@pytest.mark.parametrize("concurrency", [1])
def test_evaluators_are_made_per_slot_and_closed(service: FakeService, concurrency: int) -> None:
    made: list[FakeEvaluator] = []

    def factory() -> FakeEvaluator:
        made.append(FakeEvaluator())
        return made[-1]

    Worker(ServiceClient(service.client(), token=service.token), make_settings(once=True), factory).run()
    assert len(made) == concurrency and all(e.closed for e in made)
