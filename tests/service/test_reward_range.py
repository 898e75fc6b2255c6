"""One accepted range for every reward and metric (``|x| <= REWARD_BOUND``), on SQLite and PostgreSQL.

The bound itself is accepted and stored exactly; a value just beyond it (and the finite values the
database's CHECK refuses, 1e308 to 1.8e308, which used to answer 500 ``database_error``) is refused 422
with the validation code and writes nothing, on every route that takes a reward or a metric: the worker
trial post, the staff manual trial, the dashboard's manual trial form, imports and Table I. Rewards of
±REWARD_BOUND then reach the optimizer (the next wafer's planning and a worker's controller search),
whose proposals stay finite.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from typing import Any

import numpy as np
from service_helpers import Api, controller_for, small_campaign, trial_body
from sqlalchemy import func, select

from service.models import Claim, ControllerTrial, Event, Robot
from service.schemas import REWARD_BOUND, ClaimGranted, TrialPublic, optimizer_space
from workers.controller_search import RobotTuner

B = REWARD_BOUND
#: Finite values outside the range, each with the code of its 422.
BEYOND = [
    (math.nextafter(B, math.inf), "less_than_equal"),
    (-math.nextafter(B, math.inf), "greater_than_equal"),
    (1e308, "less_than_equal"),
    (-1e308, "greater_than_equal"),
    (1.5e308, "less_than_equal"),
    (-1.7976931348623157e308, "greater_than_equal"),
]


def _rows(api: Api) -> dict[str, Any]:
    """What a refused request must leave unchanged."""

    def q(s: Any) -> dict[str, Any]:
        robots = s.execute(select(Robot.id, Robot.n_trials, Robot.best_reward, Robot.best_reward_any)).all()
        return {
            "trials": s.scalar(select(func.count()).select_from(ControllerTrial)),
            "events": s.scalar(select(func.count()).select_from(Event)),
            "claims": s.scalar(select(func.count()).select_from(Claim)),
            "robots": sorted(tuple(r) for r in robots),
        }

    return api.ctx.db.read(q)


def _refused(r: Any, code: str, where: str) -> None:
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["code"] == code and body["message"].startswith(where), body


def _stored(api: Api, robot_id: int) -> list[tuple[float, dict[str, float]]]:
    """The robot's trials as stored: (reward, metrics) in index order."""
    items = api.get(f"/api/v1/robots/{robot_id}/trials").json()["items"]
    return [(t["reward"], t["metrics"]) for t in items]


def _fabricated_robot(api: Api) -> tuple[dict[str, Any], int]:
    """A campaign fabricated by hand (no worker claims its robots) and its first robot's id."""
    c = api.post("/api/v1/campaigns", small_campaign(auto_fabricate=False)).json()
    wafer = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][0]
    api.post(f"/api/v1/wafers/{wafer['id']}/order")
    api.post(f"/api/v1/wafers/{wafer['id']}/fabricated")
    return c, wafer["robots"][0]["id"]


def _claim(api: Api, campaign_id: int) -> dict[str, Any]:
    r = api.post("/api/v1/claims", {"campaign_id": campaign_id}, role="worker")
    assert r.status_code == 201, r.text
    return r.json()


def _post_trial(api: Api, g: dict[str, Any], index: int, reward: float, **fields: Any) -> Any:
    body = trial_body(g, index, reward, phase="init" if index == 0 else "bo") | fields
    return api.post(f"/api/v1/claims/{g['claim_id']}/trials", body, role="worker")


def test_worker_trials_accept_the_bound_and_refuse_beyond_it(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign()).json()
    g = _claim(api, c["id"])
    before = _rows(api)
    for value, code in BEYOND:
        _refused(_post_trial(api, g, 0, value), code, "body.reward: ")
        _refused(_post_trial(api, g, 0, 1.0, metrics={"dx": value}), code, "body.metrics.dx: ")
    assert _rows(api) == before
    r0 = _post_trial(api, g, 0, B, metrics={"dx": -B, "dy": B})
    r1 = _post_trial(api, g, 1, -B, metrics={"dx": B})
    assert (r0.status_code, r1.status_code) == (201, 201), (r0.text, r1.text)
    assert (r0.json()["reward"], r0.json()["metrics"]) == (B, {"dx": -B, "dy": B})
    assert r1.json()["reward"] == -B
    assert _stored(api, g["robot"]["id"]) == [(B, {"dx": -B, "dy": B}), (-B, {"dx": B})]
    r = api.post(f"/api/v1/claims/{g['claim_id']}/complete", {"epoch": g["epoch"]}, role="worker")
    assert r.status_code == 200 and (r.json()["best_reward"], r.json()["best_reward_any"]) == (-B, B), r.text


def test_staff_manual_trials_accept_the_bound_and_refuse_beyond_it(api: Api) -> None:
    c, robot_id = _fabricated_robot(api)
    url = f"/api/v1/robots/{robot_id}/trials"
    body = {"controller": controller_for(c, 0.3), "reward": 1.0, "operator": "A. Liao"}
    before = _rows(api)
    for value, code in BEYOND:
        _refused(api.post(url, body | {"reward": value}), code, "body.reward: ")
        _refused(api.post(url, body | {"metrics": {"dx": value}}), code, "body.metrics.dx: ")
    assert _rows(api) == before
    for value in (B, -B):
        r = api.post(url, body | {"reward": value, "metrics": {"dx": -value}})
        assert r.status_code == 201 and r.json()["reward"] == value, r.text
    assert _stored(api, robot_id) == [(B, {"dx": -B}), (-B, {"dx": B})]


def test_the_dashboard_form_accepts_the_bound_and_refuses_beyond_it(api: Api) -> None:
    c, robot_id = _fabricated_robot(api)
    assert api.client.post("/dashboard/login", json={"token": api.tokens["staff"]}).status_code == 200
    csrf = re.search(r'<meta name="csrf-token" content="([^"]+)">', api.client.get("/dashboard/").text)
    assert csrf

    def post(reward: str) -> Any:
        form = {
            "reward": reward,
            "operator": "A. Liao",
            "controller": " ".join(map(str, controller_for(c, 0.3))),
        }
        return api.client.post(
            f"/dashboard/api/campaigns/{c['id']}/wafers/0/robots/0/trials",  # the lab's names: robot 0·0
            json=form,
            headers={"X-CSRF-Token": csrf.group(1)},
        )

    before = _rows(api)
    for value, _ in BEYOND:
        r = post(repr(value))
        _refused(r, "form_invalid", "reward: ")
        assert str(int(B)) in r.json()["message"]
    assert _rows(api) == before
    for value in ("1e12", "-1e12"):
        r = post(value)
        assert r.status_code == 200 and "recorded" in r.json()["message"], r.text
    assert _stored(api, robot_id) == [(B, {}), (-B, {})]


def _mutated(doc: dict[str, Any], path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    out = json.loads(json.dumps(doc))
    node = out
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return out


def test_imports_accept_the_bound_and_refuse_beyond_it(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign()).json()
    g = _claim(api, c["id"])
    assert _post_trial(api, g, 0, B, metrics={"dx": -B}).status_code == 201
    assert (
        api.post(f"/api/v1/claims/{g['claim_id']}/complete", {"epoch": 1}, role="worker").status_code == 200
    )
    doc = api.get(f"/api/v1/campaigns/{c['id']}/export").json()
    robot = next(i for i, r in enumerate(doc["wafers"][0]["robots"]) if r["trials"])
    at = ("wafers", 0, "robots", robot)
    assert doc["wafers"][0]["robots"][robot]["best_reward"] == B
    before = _rows(api)
    for value, code in BEYOND:
        for path in (
            (*at, "trials", 0, "reward"),
            (*at, "trials", 0, "metrics", "dx"),
            (*at, "best_reward"),
            (*at, "best_reward_any"),
        ):
            r = api.post("/api/v1/campaigns/import", _mutated(doc, path, value))
            assert r.status_code == 422 and r.json()["code"] == code, (path, value, r.text)
    assert _rows(api) == before
    r = api.post("/api/v1/campaigns/import", _mutated(doc, (*at, "trials", 0, "reward"), -B))
    assert r.status_code == 201, r.text


def test_table_one_accepts_the_bound_and_refuses_beyond_it(api: Api) -> None:
    c = api.post("/api/v1/campaigns", small_campaign()).json()
    ids = [r["id"] for r in api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][0]["robots"][:2]]
    url = f"/api/v1/campaigns/{c['id']}/cross-evaluation"
    table = [[B, -B], [-B, B]]
    r = api.client.put(url, json={"robot_ids": ids, "rewards": table}, headers=api.h("staff"))
    assert r.status_code == 200 and r.json()["rewards"] == table, r.text
    for value, code in BEYOND:
        bad = {"robot_ids": ids, "rewards": [[value, 1.0], [1.0, 1.0]]}
        _refused(api.client.put(url, json=bad, headers=api.h("staff")), code, "body.rewards.0.0: ")
    assert api.get(url).json()["rewards"] == table


def test_the_optimizer_stays_finite_on_rewards_at_the_bound(api: Api) -> None:
    """Trials of ±REWARD_BOUND, posted through the API, drive the next wafer's proposal (the server's
    planner) and a worker's contextual controller search; every proposal is finite and in its space."""
    c = api.post(
        "/api/v1/campaigns",
        small_campaign(wafer_capacity=3, trials_per_robot=3, n_init_controllers=1, wafer_budget=2),
    ).json()
    rewards = [[B, -B, B], [-B, -B, -B], [0.5, B, -B]]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # an overflow on the way fails the test
        for k, ys in enumerate(rewards):
            g = _claim(api, c["id"])
            for i, y in enumerate(ys):
                r = _post_trial(api, g, i, y, metrics={"dx": y}, controller=controller_for(c, (k + i) / 9))
                assert r.status_code == 201, r.text
            assert (
                api.post(f"/api/v1/claims/{g['claim_id']}/complete", {"epoch": 1}, role="worker").status_code
                == 200
            )
        assert api.plan() == 1  # the next wafer, fitted on best rewards (B, -B, B)
        wafers = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"]
        assert [w["status"] for w in wafers] == ["complete", "fabricated"]
        space = optimizer_space(c["morphology_space"])
        X = np.asarray([r["morphology"] for r in wafers[1]["robots"]], dtype=float)
        assert X.shape == (3, space.dim) and np.isfinite(X).all()
        space.validate(X)

        grant = _claim(api, c["id"])
        tuner = RobotTuner(ClaimGranted.model_validate(grant))
        shared = api.get(f"/api/v1/campaigns/{c['id']}/trials").json()["items"]
        assert tuner.tell_shared(TrialPublic.model_validate(t) for t in shared) == 9
        for i, y in enumerate([B, -B]):
            controller, _ = tuner.ask()
            r = _post_trial(api, grant, i, y, controller=controller)
            assert r.status_code == 201, r.text
            tuner.tell_own([TrialPublic.model_validate(r.json())])
        for _ in range(3):
            controller, phase = tuner.ask()
            assert phase.value == "bo" and np.isfinite(controller).all()
            tuner.controller_space.validate(np.asarray(controller))
