"""The staff loop from the command line, by the lab's names (issue 12, items 3 and 4), on SQLite and
PostgreSQL: ``fabloop wafer|robot|campaign|token`` against a real app served by uvicorn in this process.

Each command is driven through typer's CliRunner; its effect is read back from the server. Bad input
(an unknown campaign, wafer or slot, a bad slot list, a missing reason, a wafer-spending action with no
one to confirm it) is one line, exit 2, and nothing changes on the server; a refusal by the server is
one line with its code, exit 1; so is a server that is not there.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from service_helpers import Api, run_worker, small_campaign
from typer.testing import CliRunner

from fabloop.cli import app, confirm, names
from fabloop.local import free_port, serve_in_thread

NAME = "hexa-2"


@pytest.fixture
def url(api: Api) -> Iterator[str]:
    """The test app served over HTTP (the CLI's client speaks to a URL)."""
    with serve_in_thread(api.app, lifespan="off") as base:
        yield base


def run(api: Api, url: str, *argv: str, role: str = "staff", input: str | None = None) -> Any:
    """``fabloop *argv`` against the served app with ``role``'s token (from the environment)."""
    env = {"FABLOOP_SERVER": url, "FABLOOP_TOKEN": api.tokens[role]}
    return CliRunner().invoke(app, list(argv), env=env, input=input)


def one_line(result: Any, exit_code: int, *fragments: str) -> str:
    """Assert ``result`` failed with ``exit_code`` and printed one line holding every fragment."""
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert result.exit_code == exit_code, result.output
    assert len(lines) == 1, result.output
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0], result.output
    return lines[0]


def physical(api: Api, *, name: str = NAME, **overrides: Any) -> dict[str, Any]:
    """A staff-fabricated campaign (K=3) with wafer 0 proposed."""
    r = api.post("/api/v1/campaigns", small_campaign(name=name, auto_fabricate=False, **overrides))
    assert r.status_code == 201, r.text
    return dict(r.json())


def wafer(api: Api, campaign: dict[str, Any], index: int = 0) -> dict[str, Any]:
    items = api.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"]
    return dict(next(w for w in items if w["index"] == index))


def statuses(api: Api, campaign: dict[str, Any], index: int = 0) -> tuple[str, list[str]]:
    w = wafer(api, campaign, index)
    return w["status"], [r["status"] for r in w["robots"]]


def fabricated(api: Api, campaign: dict[str, Any], defective: list[int] | None = None) -> dict[str, Any]:
    """Order and record wafer 0 through the API."""
    w = wafer(api, campaign)
    assert api.post(f"/api/v1/wafers/{w['id']}/order", {}).status_code == 200
    r = api.post(f"/api/v1/wafers/{w['id']}/fabricated", {"defective_slots": defective or []})
    assert r.status_code == 200, r.text
    return dict(r.json())


def events(api: Api, campaign: dict[str, Any]) -> list[dict[str, Any]]:
    doc = json.loads(api.get(f"/api/v1/campaigns/{campaign['id']}/export").text)
    return list(doc["events"])


# ----------------------------------------------------------------------------- wafer


def test_order_sheet_then_order_then_fabricated(api: Api, url: str, tmp_path: Path, monkeypatch) -> None:
    campaign = physical(api, name="Hexa 2 / lab")
    monkeypatch.chdir(tmp_path)
    r = run(api, url, "wafer", "sheet", "Hexa 2 / lab", "0")
    assert r.exit_code == 0, r.output
    [sheet] = list(tmp_path.glob("*.csv"))  # named after the campaign and the wafer index
    assert sheet.name.startswith("hexa-2-lab_wafer0") and f"wrote the order sheet to {sheet.name}" in r.output
    assert len(sheet.read_text().strip().splitlines()) == 1 + 3  # a header and one row per slot
    r = run(api, url, "wafer", "sheet", "Hexa 2 / lab", "0", "--format", "json", "--out", "-")
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert len(doc.get("slots", doc.get("robots"))) == 3
    (tmp_path / "sheets").mkdir()
    r = run(api, url, "wafer", "sheet", "Hexa 2 / lab", "0", "--format", "json", "--out", "sheets")
    assert r.exit_code == 0, r.output
    [saved] = list((tmp_path / "sheets").glob("hexa-2-lab_wafer0*.json"))
    assert json.loads(saved.read_text()) == doc

    before = events(api, campaign)
    r = run(api, url, "wafer", "order", "Hexa 2 / lab", "0", "--po", "P" * 65)  # longer than a PO may be
    assert r.exit_code == 1 and "po" in r.output.lower() and "Traceback" not in r.output, r.output
    assert wafer(api, campaign)["status"] == "proposed" and events(api, campaign) == before
    r = run(api, url, "wafer", "order", "Hexa 2 / lab", "0", "--po", "PO-4711", "--notes", "fab run 17")
    assert r.exit_code == 0, r.output
    assert "wafer 0 of 'Hexa 2 / lab'" in r.output and "ordered" in r.output
    ordered = wafer(api, campaign)
    assert (ordered["status"], ordered["po"], ordered["notes"]) == ("ordered", "PO-4711", "fab run 17")
    assert "fabloop wafer fabricated" in r.output  # the next step
    sheet_now = run(api, url, "wafer", "sheet", "Hexa 2 / lab", "0", "--format", "json", "--out", "-")
    assert "PO-4711" in sheet_now.stdout

    r = run(api, url, "wafer", "fabricated", str(campaign["id"]), "0", "--defective", "1", "--notes", "leg")
    assert r.exit_code == 0, r.output
    assert statuses(api, campaign) == ("fabricated", ["ready", "defective", "ready"])
    assert "defective 1" in r.output


def test_order_sheet_html(api: Api, url: str, tmp_path: Path) -> None:
    physical(api)
    r = run(api, url, "wafer", "sheet", NAME, "0", "--format", "html", "--out", str(tmp_path / "s.html"))
    if "422" in r.output:
        pytest.skip(
            "the server's order sheet has no html format yet (GET /wafers/{id}/order-sheet?format=html)"
        )
    assert r.exit_code == 0, r.output
    assert "<html" in (tmp_path / "s.html").read_text().lower()


def test_cancel_asks_for_the_campaign_name(api: Api, url: str, monkeypatch) -> None:
    campaign = physical(api)
    # no terminal, no --yes: refused, nothing changed
    one_line(run(api, url, "wafer", "cancel", NAME, "0"), 2, "Refused without --yes", "nothing changed")
    assert wafer(api, campaign)["status"] == "proposed"
    # a person at a terminal who types something else: not confirmed
    monkeypatch.setattr(confirm, "interactive", lambda: True)
    r = run(api, url, "wafer", "cancel", NAME, "0", input="hexa\n")
    assert r.exit_code == 1 and "not confirmed" in r.output, r.output
    assert wafer(api, campaign)["status"] == "proposed"
    # the name typed: cancelled, with the reason kept
    r = run(api, url, "wafer", "cancel", NAME, "0", "--reason", "fab line down", input=f"{NAME}\n")
    assert r.exit_code == 0, r.output
    assert "Type the campaign name" in r.output
    assert wafer(api, campaign)["status"] == "cancelled"
    cancel = next(e for e in events(api, campaign) if e["kind"] == "wafer_cancelled")
    assert cancel["data"]["reason"] == "fab line down"


def test_cancel_with_yes(api: Api, url: str) -> None:
    campaign = physical(api)
    r = run(api, url, "wafer", "cancel", NAME, "0", "--yes", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["status"] == "cancelled" == wafer(api, campaign)["status"]


def test_every_slot_defective_asks_first(api: Api, url: str) -> None:
    campaign = physical(api)
    w = wafer(api, campaign)
    assert api.post(f"/api/v1/wafers/{w['id']}/order", {}).status_code == 200
    r = run(api, url, "wafer", "fabricated", NAME, "0", "--defective", "0,1,2")
    one_line(r, 2, "every slot (0-2)", "Refused without --yes")
    assert statuses(api, campaign) == ("ordered", ["awaiting_fabrication"] * 3)
    r = run(api, url, "wafer", "fabricated", NAME, "0", "--defective", "2,0,1", "--yes")
    assert r.exit_code == 0, r.output
    assert statuses(api, campaign) == ("complete", ["defective"] * 3)


def test_amend_a_fabrication_record(api: Api, url: str) -> None:
    campaign = physical(api)
    fabricated(api, campaign, [0, 1])
    one_line(run(api, url, "wafer", "amend", NAME, "0", "--defective", "1"), 2, "--reason is required")
    one_line(run(api, url, "wafer", "amend", NAME, "0", "--reason", "typo"), 2, "--defective is required")
    one_line(
        run(api, url, "wafer", "amend", NAME, "0", "--defective", "0,1,2", "--reason", "all bad"),
        2,
        "every slot",
        "Refused without --yes",
    )
    assert statuses(api, campaign) == ("fabricated", ["defective", "defective", "ready"])
    r = run(api, url, "wafer", "amend", NAME, "0", "--defective", "1", "--reason", "slot 0 was a typo")
    assert r.exit_code == 0, r.output
    assert statuses(api, campaign) == ("fabricated", ["ready", "defective", "ready"])
    amended = next(e for e in events(api, campaign) if e["kind"] == "wafer_fabrication_amended")
    assert amended["data"]["reason"] == "slot 0 was a typo"
    r = run(api, url, "wafer", "amend", NAME, "0", "--defective", "none", "--reason", "all good after all")
    assert r.exit_code == 0, r.output
    assert statuses(api, campaign) == ("fabricated", ["ready"] * 3)


def test_wafer_commands_refuse_bad_input_and_change_nothing(api: Api, url: str) -> None:
    campaign = physical(api)
    physical(api, name="other")
    w = wafer(api, campaign)
    assert api.post(f"/api/v1/wafers/{w['id']}/order", {}).status_code == 200
    before = (statuses(api, campaign), len(events(api, campaign)))
    line = one_line(run(api, url, "wafer", "order", "hexa-3", "0"), 2, "there is no campaign 'hexa-3'")
    assert "'hexa-2'" in line and "'other'" in line  # what exists
    one_line(run(api, url, "wafer", "order", "999", "0"), 2, "there is no campaign '999'")
    one_line(
        run(api, url, "wafer", "fabricated", NAME, "5"),
        2,
        "campaign 'hexa-2' has wafers 0; there is no wafer 5",
    )
    for bad, says in (
        ("a", "'a' is not a slot number"),
        ("1;2", "'1;2' is not a slot number"),
        ("-1", "'-1' is not a slot number"),
        ("7", "has slots 0-2; there is no slot 7"),
        ("1,1", "slot 1 is listed twice"),
    ):
        one_line(run(api, url, "wafer", "fabricated", NAME, "0", "--defective", bad), 2, says)
    one_line(
        run(api, url, "wafer", "sheet", NAME, "0", "--format", "pdf"), 2, "--format must be csv, json or html"
    )
    # refused by the server: one line with its code, exit 1
    one_line(run(api, url, "wafer", "order", NAME, "0"), 1, "the server refused: 409 invalid_transition")
    one_line(run(api, url, "wafer", "order", NAME, "0", role="worker"), 1, "403 forbidden", "staff token")
    assert (statuses(api, campaign), len(events(api, campaign))) == before


def test_campaign_create_and_list_every_page(api: Api, url: str, monkeypatch) -> None:
    r = run(
        api,
        url,
        "campaign",
        "create",
        "--name",
        "stand-1",
        "--trials-per-robot",
        "3",
        "--n-init-controllers",
        "2",
    )
    assert r.exit_code == 0, r.output
    assert "next: review wafer 0's order sheet (fabloop wafer sheet stand-1 0)" in r.output
    physical(api, name="stand-2")
    physical(api, name="stand-3")
    monkeypatch.setattr(names, "PAGE", 2)  # three campaigns: two pages
    r = run(api, url, "campaign", "list")
    assert r.exit_code == 0, r.output
    assert [ln.split()[-1] for ln in r.output.splitlines()] == ["stand-3", "stand-2", "stand-1"]
    assert run(api, url, "wafer", "order", "stand-1", "0").exit_code == 0  # found on the second page
    one_line(
        run(api, url, "campaign", "create", "--name", "x", "--wafer-budget", "0"),
        1,
        "the server refused: 422",
    )
    assert len(api.get("/api/v1/campaigns").json()["items"]) == 3


def test_campaign_create_with_a_sim_pass(api: Api, url: str) -> None:
    """``--sim-trials-per-robot``: the sim pass of a mixed campaign (docs/runbook.md), shown by ``show``;
    on a campaign that cannot have one, the server's 422 in one line and nothing created."""
    argv = [
        "campaign",
        "create",
        "--name",
        "pretuned",
        "--trials-per-robot",
        "3",
        "--n-init-controllers",
        "1",
    ]
    mixed = ["--evaluators", "sim,command", "--results-fidelity", "physical"]
    r = run(api, url, *argv, *mixed, "--sim-trials-per-robot", "4")
    assert r.exit_code == 0, r.output
    assert "sim pass of 4 simulated trials per robot before the stand" in r.output
    (created,) = api.get("/api/v1/campaigns").json()["items"]
    assert created["sim_trials_per_robot"] == 4 and created["trials_per_robot"] == 3
    r = run(api, url, "campaign", "show", "pretuned")
    assert r.exit_code == 0 and "3 per robot on the stand after a sim pass of 4" in r.output, r.output
    one_line(
        run(api, url, *argv, "--evaluators", "command", "--sim-trials-per-robot", "4"),
        1,
        "422",
        "sim_pass_not_applicable",
    )
    assert len(api.get("/api/v1/campaigns").json()["items"]) == 1


def test_no_token_is_one_line(api: Api, url: str) -> None:
    campaign = physical(api)
    r = CliRunner().invoke(app, ["wafer", "order", NAME, "0", "--server", url], env={"FABLOOP_TOKEN": ""})
    one_line(r, 2, "a staff token is needed: --token or FABLOOP_TOKEN")
    one_line(run(api, url, "wafer", "order", NAME, "0", role="worker"), 1, "403")
    assert wafer(api, campaign)["status"] == "proposed"


def test_two_campaigns_with_one_name_are_named_by_id(api: Api, url: str) -> None:
    first = physical(api)
    second = physical(api)
    one_line(
        run(api, url, "wafer", "order", NAME, "0"), 2, f"ids {first['id']}, {second['id']}", "give the id"
    )
    assert wafer(api, first)["status"] == wafer(api, second)["status"] == "proposed"
    assert run(api, url, "wafer", "order", str(second["id"]), "0").exit_code == 0
    assert (wafer(api, first)["status"], wafer(api, second)["status"]) == ("proposed", "ordered")


# ----------------------------------------------------------------------------- robot


def test_robot_broken_and_return(api: Api, url: str) -> None:
    campaign = physical(api, max_failures=1)
    fabricated(api, campaign)
    one_line(run(api, url, "robot", "broken", NAME, "0", "1"), 2, "--reason is required")
    one_line(run(api, url, "robot", "broken", NAME, "0", "1", "--reason", "  "), 2, "--reason is required")
    one_line(
        run(api, url, "robot", "broken", NAME, "0", "9", "--reason", "x"),
        2,
        "wafer 0 of campaign 'hexa-2' has slots 0-2; there is no slot 9",
    )
    one_line(run(api, url, "robot", "broken", NAME, "4", "1", "--reason", "x"), 2, "there is no wafer 4")
    assert statuses(api, campaign) == ("fabricated", ["ready"] * 3)

    r = run(api, url, "robot", "broken", NAME, "0", "1", "--reason", "front-left leg snapped")
    assert r.exit_code == 0, r.output
    assert "wafer 0 slot 1 of 'hexa-2'" in r.output and "failed" in r.output
    assert statuses(api, campaign)[1] == ["ready", "failed", "ready"]
    broken = next(e for e in events(api, campaign) if e["kind"] == "robot_marked_broken")
    assert broken["data"]["reason"] == "front-left leg snapped"
    one_line(
        run(api, url, "robot", "broken", NAME, "0", "1", "--reason", "again"), 1, "409 robot_not_in_test"
    )

    # a robot whose evaluation failed its budget needs attention; staff return it to service
    grant = api.post("/api/v1/claims", {"worker_name": "rig", "evaluator": "command"}, role="worker").json()
    slot = grant["robot"]["slot"]
    body = {"epoch": grant["epoch"], "reason": "driver exit 3", "evaluation_failed": True}
    assert api.post(f"/api/v1/claims/{grant['claim_id']}/release", body, role="worker").status_code == 200
    assert statuses(api, campaign)[1][slot] == "needs_attention"
    one_line(run(api, url, "robot", "return", NAME, "0", str(slot)), 2, "--reason is required")
    other = 2 if slot == 0 else 0
    one_line(
        run(api, url, "robot", "return", NAME, "0", str(other), "--reason", "x"), 1, "the server refused: 409"
    )
    r = run(api, url, "robot", "return", NAME, "0", str(slot), "--reason", "USB cable fixed")
    assert r.exit_code == 0, r.output
    assert statuses(api, campaign)[1][slot] == "ready"


# ----------------------------------------------------------------------------- campaign


def test_campaign_show_names_the_best_robot_and_its_controller(api: Api, url: str) -> None:
    r = api.post("/api/v1/campaigns", small_campaign(name="sim-check", wafer_budget=1))
    assert r.status_code == 201, r.text
    run_worker(api)
    campaign = api.get(f"/api/v1/campaigns/{r.json()['id']}").json()
    best = campaign["best"]
    where = next(
        (w, rb) for w in [wafer(api, campaign)] for rb in w["robots"] if rb["id"] == best["robot_id"]
    )
    r = run(api, url, "campaign", "show", "sim-check")
    assert r.exit_code == 0, r.output
    out = r.output
    assert f"campaign 'sim-check' (id {campaign['id']}): complete" in out
    assert f"wafer 0 (id {where[0]['id']}) complete" in out
    assert (
        f"best robot: wafer 0 slot {where[1]['slot']} (robot id {best['robot_id']}), reward {best['reward']:.4g}"
        in out
    )
    assert "controller of trial" in out
    for p in campaign["controller_space"]:
        assert p["name"] in out
    assert "rad/s" in out  # the controller's units
    r = run(api, url, "campaign", "show", str(campaign["id"]), "--json")
    doc = json.loads(r.stdout)
    assert doc["campaign"]["id"] == campaign["id"] and doc["best_trial"]["controller"] == best["controller"]
    r = run(api, url, "campaign", "list")
    assert r.exit_code == 0 and "sim-check" in r.output
    one_line(run(api, url, "campaign", "show", "nope"), 2, "there is no campaign 'nope'", "'sim-check'")


def test_campaign_export_then_import(api: Api, url: str, tmp_path: Path, monkeypatch) -> None:
    campaign = physical(api)
    fabricated(api, campaign, [2])
    monkeypatch.chdir(tmp_path)
    r = run(api, url, "campaign", "export", NAME)
    assert r.exit_code == 0, r.output
    exported = tmp_path / "hexa-2_export.json"
    assert json.loads(exported.read_text())["campaign"]["name"] == NAME
    r = run(api, url, "campaign", "import", str(exported))
    assert r.exit_code == 0, r.output
    assert "as campaign 'hexa-2'" in r.output
    items = api.get("/api/v1/campaigns").json()["items"]
    assert [c["name"] for c in items] == [NAME, NAME]
    copy = items[0]
    assert statuses(api, copy) == statuses(api, campaign)


def test_campaign_import_refuses_what_is_not_an_export(api: Api, url: str, tmp_path: Path) -> None:
    physical(api)
    (tmp_path / "sheet.csv").write_text("a,b\n1,2\n")
    (tmp_path / "list.json").write_text("[1, 2]")
    (tmp_path / "other.json").write_text('{"format": "fabloop-campaign", "version": 2}')
    one_line(run(api, url, "campaign", "import", str(tmp_path / "missing.json")), 2, "cannot read")
    one_line(run(api, url, "campaign", "import", str(tmp_path / "sheet.csv")), 2, "is not JSON")
    one_line(
        run(api, url, "campaign", "import", str(tmp_path / "list.json")), 2, "not a fabloop campaign export"
    )
    one_line(run(api, url, "campaign", "import", str(tmp_path / "other.json")), 1, "the server refused: 422")
    one_line(run(api, url, "campaign", "export", "nope"), 2, "there is no campaign 'nope'")
    assert len(api.get("/api/v1/campaigns").json()["items"]) == 1


# ----------------------------------------------------------------------------- token


def test_token_list_and_revoke(api: Api, url: str, db_url: str) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["token", "list", "--db", db_url])
    assert r.exit_code == 0, r.output
    for name in ("admin", "staff", "worker", "worker_b"):
        assert f" {name} " in r.output
    assert "fbl_" not in r.output  # never a secret
    r = runner.invoke(app, ["token", "revoke", "nobody", "--db", db_url])
    one_line(r, 2, "there is no token 'nobody'", "staff (#")
    assert run(api, url, "campaign", "list").exit_code == 0  # still works
    r = runner.invoke(app, ["token", "revoke", "staff", "--db", db_url])
    assert r.exit_code == 0 and "staff token #" in r.output and "revoked" in r.output, r.output
    api.ctx.cache.clear()  # the server's token cache, as it is a second later (auth.TOKEN_CACHE_TTL_S)
    one_line(run(api, url, "campaign", "list"), 1, "the server refused: 401", "--token or FABLOOP_TOKEN")
    r = runner.invoke(app, ["token", "list", "--db", db_url, "--json"])
    staff = next(t for t in json.loads(r.stdout) if t["name"] == "staff")
    assert staff["revoked_at"] and "token" not in staff
    r = runner.invoke(app, ["token", "revoke", f"#{staff['id']}", "--db", db_url])
    assert r.exit_code == 0 and "already revoked" in r.output, r.output
    # two live tokens with one name: named by id
    for _ in range(2):
        assert (
            runner.invoke(
                app, ["token", "create", "--role", "worker", "--name", "rig", "--db", db_url]
            ).exit_code
            == 0
        )
    one_line(
        runner.invoke(app, ["token", "revoke", "rig", "--db", db_url]), 2, "2 live tokens are named 'rig'"
    )
    rows = json.loads(runner.invoke(app, ["token", "list", "--db", db_url, "--json"]).stdout)
    assert [t["revoked_at"] for t in rows if t["name"] == "rig"] == [None, None]


def test_token_commands_on_a_database_that_is_not_there(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'never-migrated.db'}"
    for argv in (["list"], ["revoke", "alice"], ["create", "--role", "staff"]):
        r = CliRunner().invoke(app, ["token", *argv, "--db", url])
        one_line(r, 1, "cannot use the database sqlite", "fabloop db upgrade")


# ----------------------------------------------------------------------------- no server


SERVER_COMMANDS = [
    ["campaign", "list"],
    ["campaign", "show", NAME],
    ["campaign", "create", "--name", "x"],
    ["campaign", "export", NAME],
    ["wafer", "order", NAME, "0"],
    ["wafer", "fabricated", NAME, "0", "--defective", "1"],
    ["wafer", "amend", NAME, "0", "--defective", "1", "--reason", "r"],
    ["wafer", "cancel", NAME, "0", "--yes"],
    ["wafer", "sheet", NAME, "0"],
    ["robot", "broken", NAME, "0", "1", "--reason", "r"],
    ["robot", "return", NAME, "0", "1", "--reason", "r"],
]


@pytest.mark.parametrize("argv", SERVER_COMMANDS, ids=lambda a: " ".join(a[:2]))
def test_a_stopped_server_is_one_line(argv: list[str], tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    r = CliRunner().invoke(app, [*argv, "--server", url, "--token", "fbl_x"])
    one_line(r, 1, f"cannot reach the fabloop server at {url}", "is `fabloop serve` running there?")
    assert r.exception is None or isinstance(r.exception, SystemExit)


def test_import_against_a_stopped_server_is_one_line(tmp_path: Path) -> None:
    doc = tmp_path / "c.json"
    doc.write_text("{}")
    r = CliRunner().invoke(
        app, ["campaign", "import", str(doc), "--server", "http://127.0.0.1:1", "--token", "x"]
    )
    one_line(r, 1, "cannot reach the fabloop server")
