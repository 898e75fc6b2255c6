"""A 409 that refuses a request while the claim still holds gives the robot back at once; only the
lease's own 409s (stale epoch, lapsed, ended) drop it (workers/client.py)."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from real_service import RealService
from worker_fakes import FakeEvaluator, robot_run

from fabloop.local import create_tokens
from workers.client import LeaseLost, RequestRejected, ServiceClient
from workers.evaluators import TrialSpec
from workers.loop import RobotOutcome

CTRL = [20.0, 0.5, 0.1, 0.1, 0.05, 0.05, 0.8, 0.8]


@pytest.mark.parametrize(
    ("code", "lost"),
    [
        ("stale_epoch", True),
        ("lease_expired", True),
        ("claim_not_active", True),
        ("claim_request_ended", True),
        ("campaign_closed", True),
        (None, True),  # an older server's 409 without a code
        ("trial_index_taken", False),
        ("trial_budget_spent", False),
        ("trial_index_out_of_budget", False),
        ("idempotency_conflict", False),
        ("no_physical_trials", False),
        ("evaluator_not_admitted", False),
    ],
)
def test_only_the_leases_409s_are_a_lost_lease(code: str | None, lost: bool) -> None:
    def handler(request: httpx.Request) -> httpx.Response:
        body = {"message": "refused"} | ({"code": code} if code else {})
        return httpx.Response(409, json=body)

    c = ServiceClient(httpx.Client(transport=httpx.MockTransport(handler), base_url="http://x"), token="t")
    with pytest.raises(LeaseLost if lost else RequestRejected) as err:
        c.complete(1, 1)
    assert err.value.status == 409 and err.value.code == code
    assert isinstance(err.value, LeaseLost) is lost


def test_a_taken_trial_index_releases_the_robot_instead_of_letting_its_lease_lapse(tmp_path: Path) -> None:
    """An admin's override trial takes the index the worker was about to post: the worker's post is
    refused (409 ``trial_index_taken``) while its claim still holds, so it releases the robot with the
    reason (ready again, the next claim resumes from the stored trials) rather than stopping silently
    and leaving the robot claimed for a lease, which would cost one of its attempts."""
    real = RealService(tmp_path)
    try:
        real.add_robot(1, [1.0, 1.1, 0.9])
        admin = create_tokens(real.db_url, {"admin": ("admin", "admin")}, now=real.clock.now())["admin"]
        client = ServiceClient(real.client(), token=real.token, timeout_s=2.0)
        grant = client.claim(worker_name="w")
        assert grant is not None

        def before(trial: TrialSpec) -> None:
            if trial.index != 1:
                return
            body = {
                "trial_id": "00000000-0000-4000-8000-000000000001",
                "epoch": grant.epoch,
                "index": 1,
                "controller": CTRL,
                "reward": 0.5,
                "phase": "init",
                "provenance": {"kind": "sim", "config_hash": "admin"},
            }
            headers = {"Authorization": f"Bearer {admin}", "X-Fabloop-Override": "a rerun on stand 2"}
            with real.client() as c:
                r = c.post(f"/api/v1/claims/{grant.claim_id}/trials", json=body, headers=headers)
            assert r.status_code == 201, r.text

        with robot_run(client, grant, FakeEvaluator(before=before)) as run:
            outcome = run.run()
        assert outcome is RobotOutcome.RELEASED
        assert real.count("POST", "/trials", 409) == 1  # refused once, not retried
        assert real.count("POST", "/release", 200) == 1
        assert real.robot_status(1) == "ready"
        assert [t.index for t in real.trials] == [0, 1]
        regrant = client.claim(worker_name="w")
        assert regrant is not None and [t.index for t in regrant.trials] == [0, 1]
        assert regrant.epoch == grant.epoch + 1
        # Released with a trial made: no attempt is counted (a lapsed lease would have cost one).
        assert regrant.robot.attempts == grant.robot.attempts
    finally:
        real.close()
