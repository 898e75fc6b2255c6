"""Mixed-fidelity campaigns (issue 15, item 1), on SQLite and PostgreSQL: every trial keeps its fidelity
(``simulated`` for provenance ``sim``, ``physical`` for ``real``) on every read path, and a campaign's
``results_fidelity`` decides which trials its bests, its planning and its reports use."""

from __future__ import annotations

import csv
import io
from typing import Any

import pytest
import sqlalchemy as sa
from import_documents import every_row
from service_helpers import Api, small_campaign, trial_body

from service import migrate, repository

#: A stand's provenance (a ``command`` or ``manual`` evaluator's trials).
REAL = {"kind": "real", "station": "stand-1", "operator": "ana"}


def _campaign(api: Api, **overrides: Any) -> dict[str, Any]:
    """A campaign admitting sim and a stand (``results_fidelity`` its default unless given)."""
    body = small_campaign(name="mixed", evaluators=["sim", "command"]) | overrides
    if "results_fidelity" not in overrides:
        body.pop("results_fidelity")
    r = api.post("/api/v1/campaigns", body)
    assert r.status_code == 201, r.text
    return dict(r.json())


def _claim(api: Api, campaign_id: int, evaluator: str) -> dict[str, Any]:
    body = {"worker_name": f"rig-{evaluator}", "campaign_id": campaign_id, "evaluator": evaluator}
    r = api.post("/api/v1/claims", body, role="worker")
    assert r.status_code == 201, r.text
    return dict(r.json())


def _post(
    api: Api, grant: dict[str, Any], index: int, reward: float, *, real: bool = False
) -> dict[str, Any]:
    body = trial_body(grant, index, reward)
    if real:
        body["provenance"] = REAL
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", body, role="worker")
    assert r.status_code == 201, r.text
    return dict(r.json())


def _complete(api: Api, grant: dict[str, Any]) -> Any:
    return api.post(f"/api/v1/claims/{grant['claim_id']}/complete", {"epoch": grant["epoch"]}, role="worker")


def _sim_pass_then_stand(api: Api, campaign_id: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """A stand's driver first runs the simulator on a robot (two trials of provenance ``sim``, reward
    100; completing then is refused, so the stand releases it), then the stand's two physical trials (1
    and 2) and its complete; returns the stand's second grant and the completed robot. (A sim *worker*
    may not claim here: the campaign counts physical trials only and has no sim pass.)"""
    sim = _claim(api, campaign_id, "command")
    assert sim["campaign"]["results_fidelity"] == "physical"
    for i in range(2):
        assert _post(api, sim, i, 100.0)["fidelity"] == "simulated"
    before = every_row(api)
    r = _complete(api, sim)
    assert r.status_code == 409 and r.json()["code"] == "no_physical_trials", r.text
    assert f"robot {sim['robot']['id']} has no physical trial" in r.json()["message"]
    assert r.json()["detail"] == {"results_fidelity": "physical", "n_trials": 2, "simulated": 2}
    assert every_row(api) == before  # refused: nothing written
    r = api.post(
        f"/api/v1/claims/{sim['claim_id']}/release",
        {"epoch": sim["epoch"], "reason": "simulated first"},
        role="worker",
    )
    assert r.status_code == 200 and r.json()["best_reward_any"] is None, r.text
    stand = _claim(api, campaign_id, "command")
    assert stand["robot"]["id"] == sim["robot"]["id"]
    assert [t["fidelity"] for t in stand["trials"]] == ["simulated", "simulated"]  # the grant's trials
    for i, reward in ((2, 1.0), (3, 2.0)):
        assert _post(api, stand, i, reward, real=True)["fidelity"] == "physical"
    r = _complete(api, stand)
    assert r.status_code == 200, r.text
    return stand, dict(r.json())


def test_a_sim_worker_is_not_given_robots_it_could_never_complete(api: Api) -> None:
    """A campaign that counts physical trials only and has no sim pass: a sim worker's trials would
    spend each robot's budget and its complete would be refused (``no_physical_trials``), robot after
    robot. Named, the claim is refused (409 ``evaluator_not_admitted``, saying why; nothing written);
    unnamed, that campaign is skipped (204, no claim). A stand still claims."""
    c = _campaign(api)
    assert c["results_fidelity"] == "physical" and c["sim_trials_per_robot"] == 0
    before = every_row(api)
    body = {"worker_name": "rig-sim", "campaign_id": c["id"], "evaluator": "sim"}
    r = api.post("/api/v1/claims", body, role="worker")
    assert r.status_code == 409 and r.json()["code"] == "evaluator_not_admitted", r.text
    assert "counts physical trials only and has no sim pass" in r.json()["message"]
    assert r.json()["detail"]["results_fidelity"] == "physical"
    assert every_row(api) == before
    r = api.post("/api/v1/claims", {"worker_name": "rig-sim", "evaluator": "sim"}, role="worker")
    assert r.status_code == 204, r.text  # the poll is seen (the worker's row), no claim is made
    assert every_row(api)["claim"] == before["claim"] and every_row(api)["robot"] == before["robot"]
    assert _claim(api, c["id"], "command")["campaign"]["id"] == c["id"]


def test_a_physical_campaign_counts_physical_trials_only_and_shows_every_fidelity(api: Api) -> None:
    c = _campaign(api)
    assert c["results_fidelity"] == "physical"
    stand, robot = _sim_pass_then_stand(api, c["id"])
    # the simulated 100 is neither the robot's best nor its best of all, nor the campaign's best
    assert robot["best_reward"] == robot["best_reward_any"] == 2.0 and robot["n_trials"] == 4
    best_trial = api.get(f"/api/v1/robots/{robot['id']}/trials").json()["items"][3]
    assert robot["best_trial_id"] == best_trial["trial_id"] and best_trial["fidelity"] == "physical"
    view = api.get(f"/api/v1/campaigns/{c['id']}").json()
    assert view["best"]["robot_id"] == robot["id"] and view["best"]["reward"] == 2.0
    X, y = api.ctx.db.read(lambda s: repository.done_observations(s, c["id"]))
    assert y == [2.0] and X == [stand["robot"]["morphology"]]  # what the wafer planning is fitted on

    # every read path: the campaign's and the robot's trial lists, the export's JSON and CSV
    fidelities = ["simulated", "simulated", "physical", "physical"]
    items = api.get(f"/api/v1/campaigns/{c['id']}/trials").json()["items"]
    assert [t["fidelity"] for t in items] == fidelities
    items = api.get(f"/api/v1/robots/{robot['id']}/trials").json()["items"]
    assert [(t["fidelity"], t["provenance"]["kind"]) for t in items] == list(
        zip(fidelities, ["sim", "sim", "real", "real"], strict=True)
    )
    doc = api.get(f"/api/v1/campaigns/{c['id']}/export").json()
    assert doc["campaign"]["results_fidelity"] == "physical"
    (exported,) = [r for w in doc["wafers"] for r in w["robots"] if r["trials"]]
    assert [t["fidelity"] for t in exported["trials"]] == fidelities
    r = api.get(f"/api/v1/campaigns/{c['id']}/export", params={"format": "csv", "level": "trials"})
    assert r.status_code == 200, r.text
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert [(row["provenance"], row["fidelity"]) for row in rows] == [
        ("sim", "simulated"),
        ("sim", "simulated"),
        ("real", "physical"),
        ("real", "physical"),
    ]

    # export -> import keeps every trial's fidelity, the setting and the physical best
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 201, r.text
    imported = r.json()
    assert imported["results_fidelity"] == "physical" and imported["best"]["reward"] == 2.0
    again = api.get(f"/api/v1/campaigns/{imported['id']}/export").json()
    assert again["campaign"]["results_fidelity"] == "physical"
    (robot_again,) = [r for w in again["wafers"] for r in w["robots"] if r["trials"]]
    assert [t["fidelity"] for t in robot_again["trials"]] == fidelities
    assert robot_again["best_reward"] == robot_again["best_reward_any"] == 2.0


def test_results_fidelity_any_counts_every_trial_as_before(api: Api) -> None:
    c = _campaign(api, results_fidelity="any")
    assert c["results_fidelity"] == "any"
    sim = _claim(api, c["id"], "sim")
    assert sim["campaign"]["results_fidelity"] == "any"
    _post(api, sim, 0, 100.0)
    _post(api, sim, 1, 3.0)
    r = _complete(api, sim)  # a simulated pass alone completes the robot
    assert r.status_code == 200, r.text
    assert r.json()["best_reward"] == r.json()["best_reward_any"] == 100.0
    _X, y = api.ctx.db.read(lambda s: repository.done_observations(s, c["id"]))
    assert y == [100.0]
    assert api.get(f"/api/v1/campaigns/{c['id']}").json()["best"]["reward"] == 100.0
    # a sim-only campaign's default is ``any`` (unchanged behaviour)
    body = small_campaign(name="sim only", evaluators=["sim"])
    body.pop("results_fidelity")
    assert api.post("/api/v1/campaigns", body).json()["results_fidelity"] == "any"


@pytest.mark.parametrize(
    ("overrides", "code", "message"),
    [
        ({"results_fidelity": "simulated"}, "literal_error", "Input should be 'physical' or 'any'"),
        ({"results_fidelity": None, "evaluators": ["sim"]}, None, None),  # null: the default, accepted
        (
            {"results_fidelity": "physical", "evaluators": ["sim"]},
            "value_error",
            "results_fidelity 'physical' needs a physical evaluator (manual or command)",
        ),
        ({"results_fidelity": 1}, "literal_error", "Input should be 'physical' or 'any'"),
    ],
)
def test_a_bad_results_fidelity_is_refused(
    api: Api, overrides: dict[str, Any], code: str | None, message: str | None
) -> None:
    before = every_row(api)
    r = api.post("/api/v1/campaigns", small_campaign(name="bad") | overrides)
    if code is None:
        assert r.status_code == 201 and r.json()["results_fidelity"] == "any", r.text
        return
    assert r.status_code == 422 and r.json()["code"] == code, r.text
    assert message in r.json()["message"]
    assert every_row(api) == before


def test_refusals_of_trials_and_imports_write_nothing(api: Api) -> None:
    # a physical-only campaign refuses a simulated trial (and a client cannot state a fidelity)
    c = _campaign(api, evaluators=["command"])
    assert c["results_fidelity"] == "physical"
    grant = _claim(api, c["id"], "command")
    before = every_row(api)
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", trial_body(grant, 0, 1.0), role="worker")
    assert r.status_code == 409 and r.json()["code"] == "evaluator_not_admitted", r.text
    body = trial_body(grant, 0, 1.0) | {"provenance": REAL, "fidelity": "simulated"}
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", body, role="worker")
    assert r.status_code == 422 and r.json()["code"] == "extra_forbidden", r.text
    body["provenance"] = {"kind": "laser"}  # no such provenance, so no such fidelity
    body.pop("fidelity")
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", body, role="worker")
    assert r.status_code == 422 and r.json()["code"] == "literal_error", r.text
    assert every_row(api) == before

    # an import whose trial's fidelity contradicts its provenance, or whose physical campaign has a done
    # robot without a physical trial, or that asks ``physical`` of a sim-only campaign
    mixed = _campaign(api, name="mixed 2")
    _sim_pass_then_stand(api, mixed["id"])
    doc = api.get(f"/api/v1/campaigns/{mixed['id']}/export").json()
    before = every_row(api)
    (robot,) = [r for w in doc["wafers"] for r in w["robots"] if r["trials"]]
    robot["trials"][0]["fidelity"] = "physical"
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 422 and r.json()["code"] == "import_invalid", r.text
    assert "fidelity 'physical', but a trial of provenance 'sim' is 'simulated'" in r.json()["message"]
    robot["trials"] = robot["trials"][:2]  # the simulated pass only
    robot["trials"][0]["fidelity"] = "simulated"
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 422 and "done but has no physical trial" in r.json()["message"], r.text
    doc["campaign"] |= {"results_fidelity": "physical", "evaluators": ["sim"]}
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 422 and "needs a physical evaluator" in r.json()["message"], r.text
    assert every_row(api) == before


def test_an_export_made_before_results_fidelities_imports_as_it_counted(api: Api) -> None:
    """An older export has no ``results_fidelity`` and no trial ``fidelity``: a campaign admitting sim
    imports as ``any`` (its simulated trials counted), one admitting only stands as ``physical``."""
    c = _campaign(api, results_fidelity="any")
    sim = _claim(api, c["id"], "sim")
    _post(api, sim, 0, 100.0)
    assert _complete(api, sim).status_code == 200
    doc = api.get(f"/api/v1/campaigns/{c['id']}/export").json()
    del doc["campaign"]["results_fidelity"]
    for w in doc["wafers"]:
        for r in w["robots"]:
            for t in r["trials"]:
                del t["fidelity"]
    r = api.post("/api/v1/campaigns/import", doc)
    assert r.status_code == 201, r.text
    assert r.json()["results_fidelity"] == "any" and r.json()["best"]["reward"] == 100.0
    trials = api.get(f"/api/v1/campaigns/{r.json()['id']}/trials").json()["items"]
    assert [t["fidelity"] for t in trials] == ["simulated"]


def test_the_migration_keeps_what_every_old_campaign_counted(tmp_path: Any) -> None:
    """0007's backfill: ``any`` for a campaign that admits sim (before it, every trial counted), and
    ``physical`` for one that admits only physical kinds (the same results: it has no simulated trial)."""
    url = f"sqlite:///{tmp_path / 'lab.db'}"
    migrate.upgrade(url, "0006_fabrication_settings")
    engine = sa.create_engine(url)
    row = {
        "strategy": "hpc-bbo",
        "status": "active",
        "morphology_space": [],
        "controller_space": [],
        "ucb": {},
        "wafer_capacity": 1,
        "wafer_budget": 1,
        "trials_per_robot": 1,
        "n_init_controllers": 0,
        "init_design": "sobol",
        "seed": 0,
        "auto_fabricate": False,
        "lease_s": 60.0,
        "max_attempts": 3,
        "max_failures": 3,
        "nominal_dimensions_mm": {},
        "fabrication_precision_mm": 0.01,
        "notes": "",
        "code_version": "",
        "created_at": "2026-12-16 00:00:00",
    }
    json = {"morphology_space", "controller_space", "ucb", "nominal_dimensions_mm", "evaluators"}
    campaign = sa.table(
        "campaign", *(sa.column(k, sa.JSON() if k in json else None) for k in [*row, "name", "evaluators"])
    )
    kinds = {
        "every": ["sim", "manual", "command"],
        "sim": ["sim"],
        "mixed": ["sim", "command"],
        "stand": ["manual"],
    }
    with engine.begin() as conn:
        for name, evaluators in kinds.items():
            conn.execute(campaign.insert().values(**row, name=name, evaluators=evaluators))
    migrate.upgrade(url)
    with engine.connect() as conn:
        got = dict(conn.execute(sa.text("SELECT name, results_fidelity FROM campaign")).all())
    engine.dispose()
    assert got == {"every": "any", "sim": "any", "mixed": "any", "stand": "physical"}
    migrate.check(url)
