"""ServiceClient against the in-memory fake *and* the real server (the same tests on both): status codes
become typed errors; pagination; retries. Tests that need an answer no real server gives (a malformed
body, a timeout) use a mock transport."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from real_service import RealService
from worker_fakes import FakeService

from service.schemas import TrialPhase, TrialReport
from workers.client import (
    LeaseLost,
    NotFound,
    ProtocolError,
    RequestRejected,
    ServerUnavailable,
    ServiceClient,
    Unauthorized,
)
from workers.retry import call_with_retry

CTRL = [20.0, 0.5, 0.1, 0.1, 0.05, 0.05, 0.8, 0.8]

Service = FakeService | RealService


@pytest.fixture(params=["fake", "real"])
def service(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Service]:
    """The in-memory fake, or the real app on a fresh SQLite database; robot 1 ready."""
    svc: Service = FakeService() if request.param == "fake" else RealService(tmp_path)
    try:
        svc.add_robot(1, [1.0, 1.1, 0.9])
        yield svc
    finally:
        if isinstance(svc, RealService):
            svc.close()


def _report(
    epoch: int, index: int = 0, reward: float = 0.5, trial_id: uuid.UUID | None = None
) -> TrialReport:
    return TrialReport(
        epoch=epoch,
        trial_id=trial_id or uuid.uuid4(),
        index=index,
        controller=CTRL,
        reward=reward,
        phase=TrialPhase.INIT,
    )


def test_claim_grant_and_nothing_ready(service: Service, client: ServiceClient) -> None:
    grant = client.claim(worker_name="w")
    assert grant is not None and grant.robot.id == 1 and grant.epoch == 1
    assert grant.heartbeat_s == pytest.approx(service.lease_s / 3)
    assert client.claim(worker_name="w") is None  # 204


def test_status_codes_become_typed_errors(service: Service, client: ServiceClient) -> None:
    grant = client.claim()
    assert grant is not None
    with pytest.raises(LeaseLost) as err:
        client.heartbeat(grant.claim_id, grant.epoch + 5)
    assert err.value.status == 409 and err.value.code == "stale_epoch"
    with pytest.raises(NotFound):
        client.heartbeat(999, 1)
    with pytest.raises(Unauthorized):
        ServiceClient(service.client(), token="wrong").claim()
    service.go_down(60)
    with pytest.raises(ServerUnavailable) as down:
        client.claim()
    assert down.value.status == 503
    service.down_as_connect_error = True
    with pytest.raises(ServerUnavailable) as refused:
        client.claim()
    assert refused.value.status is None


def test_other_4xx_and_bad_bodies() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/heartbeat"):
            return httpx.Response(422, json={"code": "validation_error", "message": "epoch must be >= 1"})
        return httpx.Response(201, json={"unexpected": True})

    c = ServiceClient(httpx.Client(transport=httpx.MockTransport(handler), base_url="http://x"), token="t")
    with pytest.raises(RequestRejected) as rejected:
        c.heartbeat(1, 1)
    assert rejected.value.code == "validation_error" and "epoch" in rejected.value.message
    with pytest.raises(ProtocolError):
        c.claim()


def test_a_policy_409_is_a_rejection_not_a_lost_lease(tmp_path: Path) -> None:
    """A campaign that does not admit the worker's evaluator answers 409 ``evaluator_not_admitted``: the
    request itself is wrong (never retried, the worker stops), unlike a lease's 409s."""
    real = RealService(tmp_path)
    try:
        real.add_robot(1, [1.0, 1.1, 0.9])  # its campaign admits every kind
        c = ServiceClient(real.client(), token=real.token, timeout_s=2.0)
        grant = c.claim(worker_name="stand-1", evaluator="command")
        assert grant is not None and grant.campaign.evaluators == ["sim", "manual", "command"]
    finally:
        real.close()

    def handler(request: httpx.Request) -> httpx.Response:
        body = {"code": "evaluator_not_admitted", "message": "campaign 1 admits manual, command evaluators"}
        return httpx.Response(409, json=body)

    c = ServiceClient(httpx.Client(transport=httpx.MockTransport(handler), base_url="http://x"), token="t")
    with pytest.raises(RequestRejected) as rejected:
        c.claim(campaign_id=1, evaluator="sim")
    assert rejected.value.status == 409 and "admits manual" in rejected.value.message
    assert not isinstance(rejected.value, LeaseLost)


@pytest.mark.parametrize("code", ["sim_budget_spent", "physical_budget_spent"])
def test_a_spent_budget_is_a_rejection_not_a_lost_lease(code: str) -> None:
    """A campaign with a sim pass refuses a trial past its fidelity's budget: the claim still holds, so
    the worker gives the robot back (a rejection), rather than dropping it as lost."""

    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(409, json={"code": code, "message": "robot 1 already has its 2 trials"})

    c = ServiceClient(httpx.Client(transport=httpx.MockTransport(handler), base_url="http://x"), token="t")
    with pytest.raises(RequestRejected) as rejected:
        c.post_trial(1, _report(1))
    assert rejected.value.code == code and not isinstance(rejected.value, LeaseLost)


def test_timeouts_are_server_unavailable() -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("slow", request=request)

    c = ServiceClient(httpx.Client(transport=httpx.MockTransport(handler), base_url="http://x"), token="t")
    with pytest.raises(ServerUnavailable, match="timed out"):
        c.claim()


def test_post_is_idempotent_across_a_lost_answer(service: Service, client: ServiceClient) -> None:
    grant = client.claim()
    assert grant is not None
    report = _report(grant.epoch)
    service.lose_answers = 2  # stored, but the answer never arrives (twice)
    stored = call_with_retry(
        lambda: client.post_trial(grant.claim_id, report), what="post", backoff_max_s=0.05
    )
    assert stored.trial_id == report.trial_id
    assert len(service.trials) == 1  # three attempts, one row
    assert service.count("POST", "/trials") == 3
    # The same key with a different payload is refused (409, never stored; the claim still holds, so it
    # is a rejection: the worker gives the robot back rather than dropping it as a lost lease).
    changed = report.model_copy(update={"reward": 9.0})
    with pytest.raises(RequestRejected) as conflict:
        client.post_trial(grant.claim_id, changed)
    assert conflict.value.status == 409 and conflict.value.code == "idempotency_conflict"
    assert len(service.trials) == 1


def test_claim_is_idempotent_across_a_lost_answer(service: Service, client: ServiceClient) -> None:
    """The claim was made but its answer lost: the retry (same request id) gets it; no robot is stranded."""
    service.lose_route, service.lose_answers = "/claims", 2
    request_id = uuid.uuid4()
    grant = call_with_retry(lambda: client.claim(request_id=request_id), what="claim", backoff_max_s=0.05)
    assert grant is not None and grant.robot.id == 1
    assert service.count("POST", "/claims") == 3 and service.n_claims() == 1
    assert client.heartbeat(grant.claim_id, grant.epoch).claim_id == grant.claim_id  # the lease is ours


def test_complete_and_release_are_idempotent_across_a_lost_answer(
    service: Service, client: ServiceClient
) -> None:
    grant = client.claim(request_id=uuid.uuid4())
    assert grant is not None
    client.post_trial(grant.claim_id, _report(grant.epoch))
    service.lose_route, service.lose_answers = "/complete", 1
    robot = call_with_retry(
        lambda: client.complete(grant.claim_id, grant.epoch), what="complete", backoff_max_s=0.05
    )
    assert robot["status"] == "done" and service.robot_status(1) == "done"  # counted completed, once
    assert service.count("POST", "/complete") == 2
    service.add_robot(2)
    grant = client.claim(request_id=uuid.uuid4())
    assert grant is not None and grant.robot.id == 2
    service.lose_route, service.lose_answers = "/release", 1
    robot = call_with_retry(
        lambda: client.release(grant.claim_id, grant.epoch, reason="stand busy"),
        what="release",
        backoff_max_s=0.05,
    )
    assert robot["status"] == "ready" and service.robot_status(2) == "ready"


def test_409_is_never_retried(service: Service, client: ServiceClient) -> None:
    grant = client.claim()
    assert grant is not None
    service.steal(1)
    with pytest.raises(LeaseLost):
        call_with_retry(
            lambda: client.post_trial(grant.claim_id, _report(grant.epoch)), what="post", backoff_max_s=0.05
        )
    assert service.count("POST", "/trials") == 1 and not service.trials


def test_retry_carries_on_when_the_server_returns(service: Service, client: ServiceClient) -> None:
    service.go_down(0.6)
    grant = call_with_retry(lambda: client.claim(), what="claim", backoff_max_s=0.1)
    assert grant is not None
    assert service.count("POST", "/claims", 503) >= 2


def test_retry_stops_at_its_deadline(service: Service, client: ServiceClient) -> None:
    service.go_down(60)
    with pytest.raises(ServerUnavailable):
        call_with_retry(lambda: client.claim(), what="claim", backoff_max_s=0.05, deadline_s=0.3)


def test_campaign_trials_follow_the_cursor(service: Service, client: ServiceClient) -> None:
    service.add_robot(2)
    for i in range(7):
        service.add_trial(2, i, CTRL, float(i))
    page = client.campaign_trials(1, limit=3)
    assert len(page.items) == 3 and page.next_cursor is not None
    every = list(client.iter_campaign_trials(1, limit=3))
    assert [t.index for t in every] == list(range(7))
    later = list(client.iter_campaign_trials(1, after=every[4].id, limit=3))
    assert [t.index for t in later] == [5, 6]


def test_retry_waits_at_least_the_servers_retry_after(monkeypatch: pytest.MonkeyPatch) -> None:
    """A 429 claim cap's Retry-After is a floor under the jittered backoff (no hammering a capped server)."""
    import workers.retry as retry

    answers = iter([429, 429, 204])

    def handler(request: httpx.Request) -> httpx.Response:
        status = next(answers)
        if status == 429:
            return httpx.Response(
                429, headers={"Retry-After": "3"}, json={"code": "claim_cap_reached", "message": "cap"}
            )
        return httpx.Response(204)

    slept: list[float] = []
    monkeypatch.setattr(retry.time, "sleep", slept.append)
    c = ServiceClient(httpx.Client(transport=httpx.MockTransport(handler), base_url="http://x"), token="t")
    assert call_with_retry(lambda: c.claim(), what="claim", backoff_max_s=0.05) is None
    assert slept and len(slept) == 2 and all(s >= 3.0 for s in slept), slept
