"""The sim pass of a mixed-fidelity campaign (issue 15, item 3), on SQLite and PostgreSQL: a campaign's
``sim_trials_per_robot`` gives each robot a bounded simulated budget that sim workers run before the
stand, which then counts only physical trials against ``trials_per_robot`` (docs/runbook.md, "A
mixed-fidelity campaign")."""

from __future__ import annotations

from typing import Any

import pytest
import sqlalchemy as sa
from import_documents import every_row
from service_helpers import Api, small_campaign, trial_body

from service import migrate

#: A stand's provenance (a ``command`` or ``manual`` evaluator's trials).
REAL = {"kind": "real", "station": "stand-1"}


def _campaign(api: Api, **overrides: Any) -> dict[str, Any]:
    """K = 3 robots, 2 simulated then 3 physical trials each, the stand being a ``command`` driver."""
    body = small_campaign(
        name="pass",
        evaluators=["sim", "command"],
        results_fidelity="physical",
        trials_per_robot=3,
        n_init_controllers=1,
        sim_trials_per_robot=2,
    )
    r = api.post("/api/v1/campaigns", body | overrides)
    assert r.status_code == 201, r.text
    return dict(r.json())


def _claim(api: Api, campaign_id: int, evaluator: str, **extra: Any) -> Any:
    body = {"worker_name": f"rig-{evaluator}", "campaign_id": campaign_id, "evaluator": evaluator} | extra
    return api.post("/api/v1/claims", body, role="worker")


def _grant(api: Api, campaign_id: int, evaluator: str, **extra: Any) -> dict[str, Any]:
    r = _claim(api, campaign_id, evaluator, **extra)
    assert r.status_code == 201, r.text
    return dict(r.json())


def _post(api: Api, grant: dict[str, Any], index: int, reward: float, *, real: bool = False) -> Any:
    body = trial_body(grant, index, reward, u=0.1 * index)
    if real:
        body["provenance"] = REAL
    return api.post(f"/api/v1/claims/{grant['claim_id']}/trials", body, role="worker")


def _complete(api: Api, grant: dict[str, Any]) -> Any:
    return api.post(f"/api/v1/claims/{grant['claim_id']}/complete", {"epoch": grant["epoch"]}, role="worker")


def _sim_pass(api: Api, grant: dict[str, Any], rewards: tuple[float, ...] = (5.0, 7.0)) -> dict[str, Any]:
    for i, reward in enumerate(rewards):
        assert _post(api, grant, len(grant["trials"]) + i, reward).status_code == 201
    r = _complete(api, grant)
    assert r.status_code == 200, r.text
    return dict(r.json())


# ----------------------------------------------------------------------------- the setting


def test_the_sim_pass_budget_is_shown_everywhere_and_defaults_to_none(api: Api) -> None:
    c = _campaign(api)
    assert c["sim_trials_per_robot"] == 2 and c["trials_per_robot"] == 3
    assert api.get(f"/api/v1/campaigns/{c['id']}").json()["sim_trials_per_robot"] == 2
    grant = _grant(api, c["id"], "sim")
    assert grant["campaign"]["sim_trials_per_robot"] == 2 and grant["sim_pass"] is True
    stand = _grant(api, c["id"], "command")
    assert stand["sim_pass"] is False
    # left out it is 0, whatever the evaluators
    plain = api.post("/api/v1/campaigns", small_campaign(name="plain")).json()
    assert plain["sim_trials_per_robot"] == 0


@pytest.mark.parametrize(
    ("overrides", "code", "message"),
    [
        # a sim pass needs sim, a physical evaluator and physical results
        ({"evaluators": ["command"]}, "sim_pass_not_applicable", "admits command with results_fidelity"),
        ({"evaluators": ["sim"], "results_fidelity": "any"}, "sim_pass_not_applicable", "needs a campaign"),
        ({"results_fidelity": "any"}, "sim_pass_not_applicable", "results_fidelity 'any'"),
        ({"sim_trials_per_robot": -1}, "greater_than_equal", "greater than or equal to 0"),
        ({"sim_trials_per_robot": 10_001}, "less_than_equal", "less than or equal to 10000"),
        ({"sim_trials_per_robot": "2"}, "value_error", "must be a JSON number, got str"),
        ({"sim_trials_per_robot": 1.5}, "int_from_float", "fractional part"),
    ],
)
def test_a_bad_sim_pass_budget_is_refused_and_writes_nothing(
    api: Api, overrides: dict[str, Any], code: str, message: str
) -> None:
    before = every_row(api)
    body = small_campaign(
        name="bad", evaluators=["sim", "command"], results_fidelity="physical", sim_trials_per_robot=2
    )
    r = api.post("/api/v1/campaigns", body | overrides)
    assert r.status_code == 422, r.text
    assert r.json()["code"] == code and message in r.json()["message"], r.text
    assert every_row(api) == before
    # 0 is valid on any campaign
    ok = api.post("/api/v1/campaigns", body | overrides | {"sim_trials_per_robot": 0, "name": "ok"})
    assert ok.status_code == 201, ok.text


# ----------------------------------------------------------------------------- claims and budgets


def test_a_sim_worker_claims_only_robots_whose_sim_pass_is_to_run(api: Api) -> None:
    c = _campaign(api)
    passes = [_grant(api, c["id"], "sim") for _ in range(3)]
    assert len({g["robot"]["id"] for g in passes}) == 3 and all(g["sim_pass"] for g in passes)
    for g in passes[:2]:
        robot = _sim_pass(api, g)
        assert robot["status"] == "ready" and robot["best_reward"] is None and robot["attempts"] == 0
    # two passes done and one held: nothing for a sim worker (not even a done pass again)
    assert _claim(api, c["id"], "sim").status_code == 204
    _sim_pass(api, passes[2], rewards=(1.0,))  # a pass completed short: the rest is still to run
    again = _grant(api, c["id"], "sim")
    assert again["robot"]["id"] == passes[2]["robot"]["id"] and len(again["trials"]) == 1
    assert _post(api, again, 1, 2.0).status_code == 201
    assert _complete(api, again).status_code == 200
    assert _claim(api, c["id"], "sim").status_code == 204
    events = [e["kind"] for e in api.get(f"/api/v1/campaigns/{c['id']}/export").json()["events"]]
    assert events.count("sim_pass_done") == 4


def test_a_sim_worker_stops_at_the_sim_budget(api: Api) -> None:
    c = _campaign(api)
    g = _grant(api, c["id"], "sim")
    assert _post(api, g, 0, 1.0).status_code == 201
    last = trial_body(g, 1, 1.0)
    url = f"/api/v1/claims/{g['claim_id']}/trials"
    assert api.post(url, last, role="worker").status_code == 201
    # the last trial of the pass retried (its answer lost): the stored row, not a spent budget
    again = api.post(url, last, role="worker")
    assert again.status_code == 200 and again.json()["trial_id"] == last["trial_id"], again.text
    before = every_row(api)
    r = _post(api, g, 2, 1.0)
    assert r.status_code == 409 and r.json()["code"] == "sim_budget_spent", r.text
    assert r.json()["detail"] == {"fidelity": "simulated", "sim_trials_per_robot": 2, "count": 2}
    # the index is bounded by both budgets together
    r = _post(api, g, 5, 1.0)
    assert r.status_code == 409 and r.json()["code"] == "trial_index_out_of_budget", r.text
    assert r.json()["detail"] == {"index": 5, "trials_per_robot": 3, "sim_trials_per_robot": 2}
    assert every_row(api) == before
    assert _complete(api, g).status_code == 200


def test_the_stand_counts_physical_trials_only_and_prefers_pre_tuned_robots(api: Api) -> None:
    c = _campaign(api)
    oldest, second = _grant(api, c["id"], "sim"), _grant(api, c["id"], "sim")
    assert oldest["robot"]["id"] < second["robot"]["id"]
    r = api.post(f"/api/v1/claims/{oldest['claim_id']}/release", {"epoch": oldest["epoch"]}, role="worker")
    assert r.status_code == 200 and r.json()["status"] == "ready", r.text
    _sim_pass(api, second)
    # the stand gets the pre-tuned robot first, though it is not the oldest ready one
    stand = _grant(api, c["id"], "command")
    assert stand["robot"]["id"] == second["robot"]["id"]
    assert [t["fidelity"] for t in stand["trials"]] == ["simulated", "simulated"]
    for i in range(3):  # 3 physical trials, at indices after the simulated ones
        assert _post(api, stand, 2 + i, 1.0 + i, real=True).status_code == 201
    before = every_row(api)
    r = _post(api, stand, 5, 9.0, real=True)  # indices 0 to 4: both budgets together
    assert r.status_code == 409 and r.json()["code"] == "trial_index_out_of_budget", r.text
    assert every_row(api) == before
    robot = _complete(api, stand).json()
    assert robot["status"] == "done" and robot["best_reward"] == 3.0 and robot["n_trials"] == 5


def test_the_physical_budget_is_spent_by_physical_trials_alone(api: Api) -> None:
    c = _campaign(api, trials_per_robot=2, n_init_controllers=1, sim_trials_per_robot=3)
    stand = _grant(api, c["id"], "command")  # no sim worker yet: the stand is never blocked
    assert stand["sim_pass"] is False
    for i in range(2):
        assert _post(api, stand, i, 1.0, real=True).status_code == 201
    before = every_row(api)
    r = _post(api, stand, 2, 1.0, real=True)
    assert r.status_code == 409 and r.json()["code"] == "physical_budget_spent", r.text
    assert r.json()["detail"] == {"fidelity": "physical", "trials_per_robot": 2, "count": 2}
    assert every_row(api) == before
    # the robot the stand has started is no sim pass any more
    others = [_grant(api, c["id"], "sim") for _ in range(2)]
    assert stand["robot"]["id"] not in {g["robot"]["id"] for g in others}
    assert _claim(api, c["id"], "sim").status_code == 204


def test_a_stand_with_no_sim_worker_takes_any_ready_robot(api: Api) -> None:
    c = _campaign(api)
    stands = [_grant(api, c["id"], "command", worker_name=f"stand-{k}") for k in range(3)]
    assert len({g["robot"]["id"] for g in stands}) == 3
    assert _claim(api, c["id"], "sim").status_code == 204  # every robot is on a stand


def test_completing_a_sim_pass_is_fenced_and_idempotent(api: Api) -> None:
    c = _campaign(api)
    g = _grant(api, c["id"], "sim")
    r = _complete(api, g)
    assert r.status_code == 409 and r.json()["code"] == "no_trials", r.text  # nothing run: release it
    assert _post(api, g, 0, 1.0).status_code == 201
    stale = api.post(f"/api/v1/claims/{g['claim_id']}/complete", {"epoch": g["epoch"] + 1}, role="worker")
    assert stale.status_code == 409 and stale.json()["code"] == "stale_epoch"
    first = _complete(api, g)
    assert first.status_code == 200 and first.json()["status"] == "ready"
    repeat = _complete(api, g)  # the worker lost the answer: the robot as it is, nothing changed
    assert repeat.status_code == 200 and repeat.json() == first.json()
    # the claim is over: a late trial of it is refused
    r = _post(api, g, 1, 1.0)
    assert r.status_code == 409 and r.json()["code"] == "claim_not_active", r.text
    # the next claim of the robot has a new epoch
    stand = _grant(api, c["id"], "command")
    assert stand["robot"]["id"] == g["robot"]["id"] and stand["epoch"] == g["epoch"] + 1


def test_a_wafer_completes_once_every_robot_has_had_its_stand(api: Api) -> None:
    c = _campaign(api, wafer_capacity=2, wafer_budget=1)
    for _ in range(2):
        _sim_pass(api, _grant(api, c["id"], "sim"))
    wafer = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][0]
    assert wafer["status"] == "testing"
    for _ in range(2):
        stand = _grant(api, c["id"], "command")
        for i in range(3):
            assert _post(api, stand, 2 + i, float(i), real=True).status_code == 201
        assert _complete(api, stand).status_code == 200
    wafer = api.get(f"/api/v1/campaigns/{c['id']}/wafers").json()["items"][0]
    assert wafer["status"] == "complete"
    assert api.get(f"/api/v1/campaigns/{c['id']}").json()["best"]["reward"] == 2.0


# ----------------------------------------------------------------------------- export, import, migration


def test_an_export_with_a_sim_pass_imports_and_a_bad_one_is_refused(api: Api) -> None:
    c = _campaign(api)
    _sim_pass(api, _grant(api, c["id"], "sim"))
    doc = api.get(f"/api/v1/campaigns/{c['id']}/export").json()
    assert doc["campaign"]["sim_trials_per_robot"] == 2
    assert [cl["sim_pass"] for cl in doc["claims"]] == [True]
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 201 and r.json()["sim_trials_per_robot"] == 2, r.text
    again = api.get(f"/api/v1/campaigns/{r.json()['id']}/export").json()
    assert [cl["sim_pass"] for cl in again["claims"]] == [True]

    before = every_row(api)
    bad = {**doc, "campaign": {**doc["campaign"], "sim_trials_per_robot": 1}}  # 2 simulated worker trials
    r = api.post("/api/v1/campaigns/import", bad)
    assert r.status_code == 422 and r.json()["code"] == "import_invalid", r.text
    assert "2 simulated worker trials, past the campaign's sim_trials_per_robot (1)" in r.json()["message"]
    bad = {**doc, "campaign": {**doc["campaign"], "results_fidelity": "any"}}
    r = api.post("/api/v1/campaigns/import", bad)
    assert r.status_code == 422 and "sim_trials_per_robot (2) needs a campaign" in r.json()["message"], r.text
    bad = {**doc, "campaign": {**doc["campaign"], "sim_trials_per_robot": 0}}
    r = api.post("/api/v1/campaigns/import", bad)
    assert r.status_code == 422 and "marked sim_pass, but the campaign has no sim pass" in r.json()["message"]
    assert every_row(api) == before
    # an export made before sim passes has neither field: no sim pass
    old = {**doc, "campaign": {k: v for k, v in doc["campaign"].items() if k != "sim_trials_per_robot"}}
    old["claims"] = [{k: v for k, v in cl.items() if k != "sim_pass"} for cl in doc["claims"]]
    r = api.post("/api/v1/campaigns/import", old)
    assert r.status_code == 201 and r.json()["sim_trials_per_robot"] == 0, r.text


def test_the_migration_gives_old_campaigns_and_claims_no_sim_pass(tmp_path: Any) -> None:
    url = f"sqlite:///{tmp_path / 'lab.db'}"
    migrate.upgrade(url, "0007_results_fidelity")
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        conn.execute(
            sa.text(
                "INSERT INTO campaign (name, strategy, status, morphology_space, controller_space, ucb, "
                "wafer_capacity, wafer_budget, trials_per_robot, n_init_controllers, init_design, seed, "
                "auto_fabricate, lease_s, max_attempts, evaluators, max_failures, nominal_dimensions_mm, "
                "fabrication_precision_mm, results_fidelity, notes, code_version, created_at) VALUES "
                "('old', 'hpc-bbo', 'active', '[]', '[]', '{}', 1, 1, 3, 0, 'sobol', 0, 0, 60.0, 3, "
                "'[\"sim\", \"command\"]', 3, '{}', 0.01, 'physical', '', '', '2026-12-16 00:00:00')"
            )
        )
    migrate.upgrade(url)
    with engine.connect() as conn:
        got = conn.execute(sa.text("SELECT name, sim_trials_per_robot FROM campaign")).all()
    engine.dispose()
    assert [tuple(r) for r in got] == [("old", 0)]
    migrate.check(url)
