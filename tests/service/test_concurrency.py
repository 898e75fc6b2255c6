"""Concurrency against a real uvicorn server: 16 claimers, racing completions, the reaper thread."""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from service_helpers import Api, add_tokens, make_settings, small_campaign, trial_body, tune_robot
from sqlalchemy import func, select

from fabloop.local import serve_in_thread
from service.clock import FakeClock
from service.main import create_app
from service.models import Claim, ControllerTrial, Event, Robot, Wafer


@contextmanager
def live_server(db_url: str, **settings: Any) -> Iterator[tuple[str, Any, dict[str, str]]]:
    """Serve the app with uvicorn in a thread (with its planner thread); yield (base URL, app, tokens)."""
    app = create_app(make_settings(db_url, **({"planner_enabled": True} | settings)))
    tokens = add_tokens(app)
    with serve_in_thread(app) as base:
        yield base, app, tokens


def _run_threads(n: int, target: Any) -> list[Any]:
    results: list[Any] = [None] * n
    errors: list[BaseException] = []

    def run(i: int) -> None:
        try:
            results[i] = target(i)
        except BaseException as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors[0]
    return results


def test_16_concurrent_claimers_claim_every_robot_exactly_once(db_url: str) -> None:
    with live_server(db_url) as (base, app, tokens):
        app.state.ctx.settings.max_active_claims = 60  # two tokens claim all 60 robots (not a cap test)
        staff = {"Authorization": f"Bearer {tokens['staff']}"}
        with httpx.Client(base_url=base, headers=staff, timeout=30) as c:
            for i in range(3):
                r = c.post(
                    "/api/v1/campaigns", json=small_campaign(name=f"c{i}", wafer_capacity=20, lease_s=600)
                )
                assert r.status_code == 201, r.text

        def claimer(i: int) -> list[int]:
            got = []
            token = tokens["worker"] if i % 2 else tokens["worker_b"]
            with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=30) as c:
                while True:
                    r = c.post("/api/v1/claims", json={"worker_name": f"w{i}"})
                    if r.status_code == 204:
                        return got
                    assert r.status_code == 201, r.text
                    got.append(r.json()["robot"]["id"])

        results = _run_threads(16, claimer)
        claimed = Counter(rid for ids in results for rid in ids)
        assert len(claimed) == 60 and set(claimed.values()) == {1}
        db = app.state.ctx.db
        per_robot = db.read(
            lambda s: s.execute(select(Claim.robot_id, func.count()).group_by(Claim.robot_id)).all()
        )
        assert len(per_robot) == 60 and all(n == 1 for _, n in per_robot)
        assert db.read(lambda s: s.scalar(select(func.count()).where(Robot.status == "claimed"))) == 60


def test_concurrent_workers_finish_a_campaign_and_each_wafer_is_proposed_once(db_url: str) -> None:
    with live_server(db_url) as (base, app, tokens):
        staff = {"Authorization": f"Bearer {tokens['staff']}"}
        with httpx.Client(base_url=base, headers=staff, timeout=30) as c:
            cid = c.post(
                "/api/v1/campaigns", json=small_campaign(wafer_capacity=4, wafer_budget=3, lease_s=600)
            ).json()["id"]

        def worker(i: int) -> int:
            token = tokens["worker"] if i % 2 else tokens["worker_b"]
            done = 0
            with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=60) as c:
                idle_until = time.monotonic() + 30
                while time.monotonic() < idle_until:
                    if c.get(f"/api/v1/campaigns/{cid}").json()["status"] == "complete":
                        return done
                    r = c.post("/api/v1/claims", json={"worker_name": f"w{i}"})
                    if r.status_code == 204:
                        time.sleep(0.05)  # the next wafer is being proposed
                        continue
                    g = r.json()
                    for k in range(2):
                        t = c.post(
                            f"/api/v1/claims/{g['claim_id']}/trials", json=trial_body(g, k, float(k + i))
                        )
                        assert t.status_code == 201, t.text
                    assert (
                        c.post(
                            f"/api/v1/claims/{g['claim_id']}/complete", json={"epoch": g["epoch"]}
                        ).status_code
                        == 200
                    )
                    done += 1
            raise AssertionError("campaign did not complete")

        results = _run_threads(8, worker)
        assert sum(results) == 12
        db = app.state.ctx.db
        indices = db.read(lambda s: s.scalars(select(Wafer.index).where(Wafer.campaign_id == cid)).all())
        assert sorted(indices) == [0, 1, 2]
        robots = db.read(lambda s: s.scalars(select(Robot).where(Robot.campaign_id == cid)).all())
        assert len(robots) == 12 and all(r.status == "done" and r.attempts == 1 for r in robots)


def test_reaper_thread_reclaims_within_lease_plus_interval(db_url: str) -> None:
    """L = 2 s, S = 0.5 s: an abandoned claim is ready again within L + S + 1 s."""
    app = create_app(make_settings(db_url, reaper_enabled=True, reaper_interval_s=0.5))
    with TestClient(app) as client:
        tokens = add_tokens(app)
        h = {"Authorization": f"Bearer {tokens['worker']}"}
        client.post(
            "/api/v1/campaigns", json=small_campaign(), headers={"Authorization": f"Bearer {tokens['staff']}"}
        )
        # The lease starts somewhere inside the claim request: the lower bound is measured from before
        # it was sent, the upper bound from after its answer (a slow answer must not shift either).
        sent = time.monotonic()
        g = client.post("/api/v1/claims", json={}, headers=h).json()
        t0 = time.monotonic()
        while True:
            robot = client.get(f"/api/v1/robots/{g['robot']['id']}", headers=h).json()
            if robot["status"] == "ready":
                break
            assert time.monotonic() - t0 < 2.0 + 0.5 + 1.0 + 0.5, "not reclaimed in time"
            time.sleep(0.05)
        ready = time.monotonic()
        assert ready - sent + 0.1 >= 2.0, ready - sent  # never before the lease lapsed
        assert ready - t0 <= 3.5, ready - t0  # within L + S + 1 s of the lease's start
        r = client.post(f"/api/v1/claims/{g['claim_id']}/heartbeat", json={"epoch": g["epoch"]}, headers=h)
        assert r.status_code == 409 and r.json()["code"] == "claim_not_active"


@pytest.mark.parametrize("n", [2])
def test_two_apps_on_one_database_reap_each_claim_once(db_url: str, n: int) -> None:
    """Two replicas' reapers racing on the same lapsed claims: each claim expires exactly once."""
    from service import claims as claim_cases
    from service.clock import FakeClock

    clock = FakeClock()
    apps = [create_app(make_settings(db_url), clock=clock) for _ in range(n)]
    tokens = add_tokens(apps[0])
    with TestClient(apps[0]) as client:
        client.post(
            "/api/v1/campaigns",
            json=small_campaign(wafer_capacity=10),
            headers={"Authorization": f"Bearer {tokens['staff']}"},
        )
        for _ in range(10):
            client.post("/api/v1/claims", json={}, headers={"Authorization": f"Bearer {tokens['worker']}"})
        clock.advance(5)
        reaped = _run_threads(n, lambda i: claim_cases.reap_expired(apps[i].state.ctx))
        assert sum(reaped) == 10
        db = apps[0].state.ctx.db
        assert db.read(lambda s: s.scalar(select(func.count()).where(Claim.status == "expired"))) == 10
        assert db.read(lambda s: s.scalar(select(func.count()).where(Robot.status == "ready"))) == 10
    for app in apps[1:]:
        app.state.ctx.db.dispose()


@pytest.mark.parametrize("n", [3])
def test_replicas_planners_propose_each_wafer_once(db_url: str, n: int) -> None:
    """Three replicas' planners racing on a campaign whose wafer just ended: one wafer is proposed."""
    apps = [create_app(make_settings(db_url)) for _ in range(n)]
    tokens = add_tokens(apps[0])
    with TestClient(apps[0]) as client:
        api = Api(client=client, app=apps[0], clock=FakeClock(), tokens=tokens)  # system clock in the app
        cid = api.post("/api/v1/campaigns", small_campaign(wafer_capacity=2, wafer_budget=3)).json()["id"]
        for _ in range(2):
            tune_robot(api, api.post("/api/v1/claims", {}, role="worker").json())
        proposed = _run_threads(n, lambda i: apps[i].state.planner.run_once())
        assert sum(proposed) == 1
        proposed = _run_threads(n, lambda i: apps[i].state.planner.run_once())
        assert sum(proposed) == 0  # wafer 1 is open: nothing to plan
        db = apps[0].state.ctx.db
        indices = db.read(lambda s: s.scalars(select(Wafer.index).where(Wafer.campaign_id == cid)).all())
        assert sorted(indices) == [0, 1]
        events = db.read(
            lambda s: s.scalar(
                select(func.count()).where(Event.campaign_id == cid, Event.kind == "wafer_proposed")
            )
        )
        assert events == 2
    for app in apps[1:]:
        app.state.ctx.db.dispose()


def test_racing_retries_of_one_trial_store_it_once(db_url: str) -> None:
    """8 connections post the same trial at once (a client's retries racing its first try), then 8 post
    different trials at one index: one row each time, the others answered 200 (retry) or 409."""
    with live_server(db_url) as (base, app, tokens):
        staff = {"Authorization": f"Bearer {tokens['staff']}"}
        worker = {"Authorization": f"Bearer {tokens['worker']}"}
        with httpx.Client(base_url=base, headers=staff, timeout=30) as c:
            assert c.post("/api/v1/campaigns", json=small_campaign(lease_s=600)).status_code == 201
        with httpx.Client(base_url=base, headers=worker, timeout=30) as c:
            g = c.post("/api/v1/claims", json={}).json()
        barrier = threading.Barrier(8)

        def post(body: dict[str, Any]) -> tuple[int, Any]:
            with httpx.Client(base_url=base, headers=worker, timeout=30) as c:
                barrier.wait()
                r = c.post(f"/api/v1/claims/{g['claim_id']}/trials", json=body)
                return r.status_code, r.json()

        same = trial_body(g, 0, 1.5)
        first = _run_threads(8, lambda i: post(same))
        assert sorted(code for code, _ in first) == [200] * 7 + [201], first
        assert len({body["id"] for _, body in first}) == 1
        others = _run_threads(8, lambda i: post(trial_body(g, 1, 2.0 + i)))
        assert sorted(code for code, _ in others) == [201] + [409] * 7, others
        assert {body["code"] for code, body in others if code == 409} == {"trial_index_taken"}
        winner = next(body for code, body in others if code == 201)

        robot_id = g["robot"]["id"]

        def stored(s: Any) -> tuple[int, int, float]:
            n = s.scalar(
                select(func.count()).select_from(ControllerTrial).where(ControllerTrial.robot_id == robot_id)
            )
            robot = s.get(Robot, robot_id)
            return n, robot.n_trials, robot.best_reward_any

        assert app.state.ctx.db.read(stored) == (2, 2, winner["reward"])
