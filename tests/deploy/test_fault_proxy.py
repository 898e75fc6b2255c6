"""Real ``fabloop serve`` and ``fabloop worker`` processes with a fault-injecting proxy between them.

The workers' ``--server`` is a :class:`fault_proxy.FaultProxy` in front of the server. The faults are
scripted by route and occurrence (lost answers to claim, trial post, heartbeat, complete and release;
a dropped trial post; a delayed trial post), never random, and each test asserts that every scripted
fault happened. What must hold (docs/reliability.md §4): every acknowledged trial stored exactly once,
no robot stranded by a lost claim answer (one claim per robot, none lapsed, attempts not burnt), a
robot whose complete answer was lost counted completed by the worker, a lost release answer still a
release, and the campaign completes.

Lease 3 s (requests of a claim time out at lease/2 = 1.5 s, heartbeats every 1 s), reaper 0.5 s,
40-step episodes.
"""

from __future__ import annotations

import signal
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from fault_proxy import FaultProxy
from harness import Deployment, ServerProc, WorkerProc, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]

LEASE_S = 6.0  # long enough that a loaded machine does not lapse a lease the test says is held
REAPER_S = 0.5
#: Below the per-request timeout (lease/2) and above the heartbeat period (lease/3): the robot is held
#: through at least one heartbeat while the post waits, and the post is still answered.
DELAY_S = 2.5
BACKENDS = ["sqlite", "postgresql"]


def _start_worker(d: Deployment, proxy: FaultProxy, name: str) -> WorkerProc:
    # start_worker only reads ``server.url``: the worker's --server is the proxy.
    via_proxy: ServerProc = proxy  # type: ignore[assignment]
    return d.start_worker(name, server=via_proxy)


@contextmanager
def _proxied(tmp_path: Path, backend: str, **campaign: Any) -> Iterator[tuple[Deployment, dict, FaultProxy]]:
    """A deployment, a campaign (lease :data:`LEASE_S`) and a proxy in front of the server."""
    with Deployment(tmp_path, backend=backend, reaper_interval_s=REAPER_S) as d:
        assert d.server is not None
        created = d.create_campaign(lease_s=LEASE_S, **campaign)
        with FaultProxy(d.server.url) as proxy:
            yield d, created, proxy


def _events(workers: list[WorkerProc], name: str) -> list[dict]:
    return [e.data for w in workers for e in w.events(name)]


def _assert_no_stranded_robot(d: Deployment, campaign_id: int) -> None:
    """Every robot done and fully tuned, claimed once, by a claim that completed (none lapsed or open)."""
    robots = [r for w in d.wafers(campaign_id) for r in w["robots"]]
    claims = [c for r in robots for c in d.claim_rows(r["id"])]
    per_robot = Counter(int(c["robot_id"]) for c in claims)
    assert all(r["status"] == "done" for r in robots), [(r["id"], r["status"]) for r in robots]
    assert all(per_robot[r["id"]] == 1 for r in robots), per_robot
    assert {c["status"] for c in claims} == {"completed"}, claims
    assert all(r["attempts"] <= 1 for r in robots), [(r["id"], r["attempts"]) for r in robots]


#: Fault schedules: the rules, and the fewest lost answers each route must have had (exact for "first").
SCHEDULES: dict[str, tuple[list[tuple[str, str, dict[str, Any]]], dict[str, int], bool]] = {
    # The first answer of each route lost (and a later one), a dropped and a delayed trial post.
    "first": (
        [
            ("claim", "lose_answer", {"nth": [1, 3]}),
            ("trial", "lose_answer", {"nth": [1, 9]}),
            ("trial", "delay", {"nth": [2], "delay_s": DELAY_S}),
            ("trial", "drop_request", {"nth": [5]}),
            ("heartbeat", "lose_answer", {"nth": [1]}),
            ("complete", "lose_answer", {"nth": [1, 4]}),
        ],
        {"claim": 2, "trial": 2, "heartbeat": 1, "complete": 2},
        True,
    ),
    # Every 3rd answer of claim, trial post and complete lost, every 7th trial post dropped (6 claims,
    # 30 trials and 6 completes at least: 2, 10 and 2 lost answers at least).
    "every": (
        [
            ("claim", "lose_answer", {"every": 3}),
            ("trial", "lose_answer", {"every": 3}),
            ("trial", "drop_request", {"every": 7}),
            ("trial", "delay", {"nth": [2], "delay_s": DELAY_S}),
            ("heartbeat", "lose_answer", {"nth": [1]}),
            ("complete", "lose_answer", {"every": 3}),
        ],
        {"claim": 2, "trial": 10, "heartbeat": 1, "complete": 2},
        False,
    ),
}


@pytest.mark.parametrize("schedule", sorted(SCHEDULES))
@pytest.mark.parametrize("backend", BACKENDS)
def test_lost_answers_on_every_route_leave_nothing_lost_or_stranded(
    tmp_path: Path, backend: str, schedule: str
) -> None:
    rules, least, exact = SCHEDULES[schedule]
    with _proxied(tmp_path, backend, wafer_capacity=3, wafer_budget=2, trials_per_robot=5) as (
        d,
        campaign,
        proxy,
    ):
        for route, fault, how in rules:
            proxy.inject(route, fault, **how)
        workers = [_start_worker(d, proxy, "w1"), _start_worker(d, proxy, "w2")]
        done = d.wait_campaign_complete(campaign["id"], timeout_s=90)
        codes = [w.stop(timeout_s=20) for w in workers]
        injected = proxy.injected
        print(
            f"\n[{backend}/{schedule}] faults: " + ", ".join(f"{i.route}#{i.n} {i.fault}" for i in injected)
        )

        # Every scripted fault happened, the lost answers after the server had answered 2xx.
        lost = Counter(i.route for i in injected if i.fault == "lose_answer" and i.status is not None)
        assert all(i.status is None or i.status < 300 for i in injected), injected
        if exact:
            assert lost == least, lost
        assert all(lost[route] >= n for route, n in least.items()), lost
        assert {(i.route, i.fault) for i in injected} >= {("trial", "delay"), ("trial", "drop_request")}

        assert codes == [0, 0]
        assert done["counts"]["trials"] == 30
        report = d.ledger(campaign["id"])
        print(f"[{backend}/{schedule}] ledger: {report.summary()}")
        assert report.ok and report.acked == 30, report
        _assert_no_stranded_robot(d, campaign["id"])
        # The worker counts each robot completed (a lost complete answer is not a lost lease).
        assert len(_events(workers, "completed")) == 6
        assert not _events(workers, "lease_lost") and not _events(workers, "claim_request_ended")


@pytest.mark.parametrize("backend", BACKENDS)
def test_lost_release_answer_is_still_a_release(tmp_path: Path, backend: str) -> None:
    with _proxied(tmp_path, backend, wafer_capacity=2, wafer_budget=1, trials_per_robot=5) as (
        d,
        campaign,
        proxy,
    ):
        # The 2nd trial post waits, so the worker holds its robot when it is told to stop; the
        # release it then sends is answered, and the answer lost.
        proxy.inject("trial", "delay", nth=[2], delay_s=DELAY_S)
        proxy.inject("release", "lose_answer", nth=[1])
        w1 = _start_worker(d, proxy, "w1")
        wait_for(
            lambda: any(i.fault == "delay" for i in proxy.injected),
            timeout_s=60,
            what="the delayed trial post",
        )
        w1.signal(signal.SIGTERM)
        assert w1.wait(timeout_s=30) == 0
        released = w1.events("released")
        assert len(released) == 1, w1.log_text()[-3000:]
        assert not w1.events("release_refused") and not w1.events("release_failed")
        assert proxy.injected_count("release", "lose_answer") == 1
        robot_id = released[0].data["robot_id"]
        (claim,) = d.claim_rows(robot_id)
        assert claim["status"] == "released"
        robot = next(r for w in d.wafers(campaign["id"]) for r in w["robots"] if r["id"] == robot_id)
        assert robot["status"] == "ready" and robot["attempts"] == 0, robot

        # Another worker finishes the campaign; nothing the first one had acknowledged is lost.
        w2 = _start_worker(d, proxy, "w2")
        d.wait_campaign_complete(campaign["id"], timeout_s=60)
        assert w2.stop(timeout_s=20) == 0
        report = d.ledger(campaign["id"])
        print(f"\n[{backend}] ledger: {report.summary()}")
        assert report.ok and report.acked == 10, report
        assert not d.sql("SELECT id FROM claim WHERE status = 'active'")
