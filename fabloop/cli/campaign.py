"""``fabloop campaign``: campaigns on a running server (HTTP, staff token), named as the lab names them.

``create``, ``list``, ``show`` (ids, counts, wafers by index, the best robot and its controller),
``export`` (the JSON document ``import`` reads back as a new campaign). Staff workflow: docs/runbook.md.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

import typer

from fabloop.cli import names
from fabloop.cli.files import suggested_name, write_out
from fabloop.cli.remote import (
    DEFAULT_SERVER,
    JsonOption,
    ServerOption,
    TokenOption,
    answer,
    checked,
    client,
    fail,
)
from fabloop.cli.wafer import CampaignArg

app = typer.Typer(help="Campaigns on a running server (HTTP, staff token).", no_args_is_help=True)


@app.command("create")
def create(
    name: Annotated[str, typer.Option(help="Campaign name.")],
    strategy: Annotated[
        str, typer.Option(help="hpc-bbo-contextual | hpc-bbo | random")
    ] = "hpc-bbo-contextual",
    wafer_capacity: Annotated[int, typer.Option(help="Robots per wafer K.")] = 5,
    wafer_budget: Annotated[int, typer.Option(help="Wafers to spend.")] = 6,
    trials_per_robot: Annotated[int, typer.Option(help="Controller trials per robot.")] = 30,
    n_init_controllers: Annotated[int, typer.Option(help="Initial random controllers.")] = 5,
    seed: Annotated[int, typer.Option(help="Seed.")] = 0,
    auto_fabricate: Annotated[
        bool, typer.Option("--auto-fabricate", help="Simulation: no staff steps.")
    ] = False,
    lease: Annotated[float, typer.Option(help="Lease L, seconds.")] = 60.0,
    evaluators: Annotated[
        str | None,
        typer.Option(
            help="Evaluator kinds admitted, comma-separated (sim, manual, command); default: sim with "
            "--auto-fabricate, manual,command without."
        ),
    ] = None,
    max_failures: Annotated[
        int, typer.Option(help="Evaluation failures of a robot before it needs attention.")
    ] = 3,
    results_fidelity: Annotated[
        str | None,
        typer.Option(
            help="Which trials count toward the bests and the next wafers: physical | any; default: "
            "physical when a physical evaluator (manual, command) is admitted, any otherwise."
        ),
    ] = None,
    sim_trials_per_robot: Annotated[
        int,
        typer.Option(
            help="The sim pass: simulated trials per robot that sim workers run before the stand "
            "(0: none); needs --evaluators with sim and manual or command, and physical results. "
            "--trials-per-robot then counts physical trials."
        ),
    ] = 0,
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Create a campaign (its first wafer is proposed at once)."""
    body: dict[str, Any] = {
        "name": name,
        "strategy": strategy,
        "wafer_capacity": wafer_capacity,
        "wafer_budget": wafer_budget,
        "trials_per_robot": trials_per_robot,
        "n_init_controllers": n_init_controllers,
        "seed": seed,
        "auto_fabricate": auto_fabricate,
        "lease_s": lease,
        "max_failures": max_failures,
    }
    if evaluators is not None:
        body["evaluators"] = [k.strip() for k in evaluators.split(",") if k.strip()]
    if results_fidelity is not None:
        body["results_fidelity"] = results_fidelity.strip()
    if sim_trials_per_robot:
        body["sim_trials_per_robot"] = sim_trials_per_robot
    with client(server, token) as c:
        camp = answer(c.post("/api/v1/campaigns", json=body))
    if as_json:
        typer.echo(json.dumps(camp))
        return
    typer.echo(
        f"campaign {camp['id']} '{camp['name']}' created ({camp['status']}; evaluators "
        f"{', '.join(camp['evaluators'])}; results: "
        f"{'physical trials only' if camp.get('results_fidelity') == 'physical' else 'every trial'}"
        + (
            f"; sim pass of {camp['sim_trials_per_robot']} simulated trials per robot before the stand"
            if camp.get("sim_trials_per_robot")
            else ""
        )
        + ")"
    )
    if not camp["auto_fabricate"]:
        typer.echo(
            f"next: review wafer 0's order sheet (fabloop wafer sheet {camp['name']} 0), then place the order "
            f"(fabloop wafer order {camp['name']} 0 --notes 'PO ...')"
        )


@app.command("list")
def list_(
    server: ServerOption = DEFAULT_SERVER, token: TokenOption = None, as_json: JsonOption = False
) -> None:
    """List campaigns, newest first."""
    with client(server, token) as c:
        items = names.all_campaigns(c)
    if as_json:
        typer.echo(json.dumps({"items": items}))
        return
    for camp in items:
        best = f"{camp['best']['reward']:.4g}" if camp["best"] else "-"
        typer.echo(
            f"{camp['id']:>5}  {camp['status']:<9} {camp['strategy']:<19} wafers {camp['counts']['wafers']}/"
            f"{camp['wafer_budget']}  best {best}  {camp['name']}"
        )


def _param_lines(space: list[dict[str, Any]], values: list[float]) -> list[str]:
    """One aligned line per parameter: name, value, unit, range."""
    width = max((len(p["name"]) for p in space), default=0)
    unit_width = max((len(p.get("unit") or "") for p in space), default=0)
    return [
        f"    {p['name']:<{width}}  {v:>9.4g} {p.get('unit') or '':<{unit_width}}  "
        f"(range {p['low']:.4g} .. {p['high']:.4g})"
        for p, v in zip(space, values, strict=False)
    ]


def _best_trial(c: Any, rob: dict[str, Any]) -> dict[str, Any] | None:
    """The robot's trial that holds its best reward (its trials route, a page at a time)."""
    start = 0
    while True:
        page = answer(c.get(f"/api/v1/robots/{rob['id']}/trials", params={"start": start}))
        for t in page["items"]:
            if t["trial_id"] == rob.get("best_trial_id"):
                return dict(t)
        if page.get("next_cursor") is None or not page["items"]:
            return None
        start = page["next_cursor"]


def _provenance(trial: dict[str, Any]) -> str:
    prov = trial.get("provenance") or {}
    where = [prov.get("kind", "?")]
    if prov.get("station"):
        where.append(f"at {prov['station']}")
    if prov.get("operator"):
        where.append(f"by {prov['operator']}")
    return f"trial {trial['index']} ({trial['phase']}, {' '.join(where)})"


@app.command("show")
def show(
    campaign: CampaignArg,
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Show a campaign: its id, counts, wafers by index, and the best robot with its controller."""
    best_trial = None
    with client(server, token) as c:
        camp = names.campaign(c, campaign)
        wafers = names.wafers(c, camp)
        where = {r["id"]: (w, r) for w in wafers for r in w["robots"]}
        best = camp["best"]
        if best and best["robot_id"] in where:
            best_trial = _best_trial(c, where[best["robot_id"]][1])
    if as_json:
        typer.echo(json.dumps({"campaign": camp, "wafers": wafers, "best_trial": best_trial}))
        return
    counts = camp["counts"]
    typer.echo(
        f"campaign {camp['name']!r} (id {camp['id']}): {camp['status']}, strategy {camp['strategy']}, "
        f"seed {camp['seed']}, evaluators {', '.join(camp['evaluators'])}"
    )
    typer.echo(
        f"  wafers {counts['wafers']} (budget {camp['wafer_budget']}), robots {counts['robots']} "
        f"({counts['robots_done']} done), trials {counts['trials']} ({camp['trials_per_robot']} per robot"
        + (
            f" on the stand after a sim pass of {camp['sim_trials_per_robot']})"
            if camp.get("sim_trials_per_robot")
            else ")"
        )
    )
    for w in wafers:
        robots = ", ".join(
            f"{r['slot']}:{r['status']}"
            + (f" {r['best_reward']:.4g}" if r.get("best_reward") is not None else "")
            for r in w["robots"]
        )
        typer.echo(f"  wafer {w['index']} (id {w['id']}) {w['status']}: {robots}")
    if not best:
        typer.echo("best robot: none yet")
        return
    located = where.get(best["robot_id"])
    at = f"wafer {located[0]['index']} slot {located[1]['slot']}" if located else "?"
    typer.echo(f"best robot: {at} (robot id {best['robot_id']}), reward {best['reward']:.4g}")
    typer.echo("  morphology:")
    for line in _param_lines(camp["morphology_space"], best["morphology"]):
        typer.echo(line)
    controller = best.get("controller") or (best_trial or {}).get("controller")
    if controller:
        typer.echo(f"  controller{' of ' + _provenance(best_trial) if best_trial else ''}:")
        for line in _param_lines(camp["controller_space"], controller):
            typer.echo(line)


@app.command("export")
def export(
    campaign: CampaignArg,
    out: Annotated[
        str | None,
        typer.Option(
            "--out", help="File or folder to write (default <campaign>_export.json here; - for stdout)."
        ),
    ] = None,
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
) -> None:
    """Save the whole campaign as one JSON document (config, seeds, every row; fabloop campaign import
    reads it back)."""
    with client(server, token) as c:
        camp = names.campaign(c, campaign)
        response = checked(c.get(f"/api/v1/campaigns/{camp['id']}/export", params={"format": "json"}))
    name = suggested_name(response, f"{names.slug(camp['name'])}_export.json")
    write_out(response.content, out, name, "campaign export")


@app.command("import")
def import_(
    file: Annotated[str, typer.Argument(help="A campaign export (JSON, from fabloop campaign export).")],
    server: ServerOption = DEFAULT_SERVER,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Import a campaign export as a new campaign (same name and rows, new ids)."""
    try:
        content = open(file, "rb").read()
    except OSError as exc:
        fail(f"cannot read {file}: {exc.strerror or exc}", 2)
    try:
        doc = json.loads(content)
    except ValueError as exc:
        fail(f"{file} is not JSON ({exc}); give the file fabloop campaign export wrote", 2)
    if not isinstance(doc, dict):
        fail(f"{file} is not a fabloop campaign export (its JSON is not an object)", 2)
    with client(server, token) as c:
        camp = answer(
            c.post("/api/v1/campaigns/import", content=content, headers={"Content-Type": "application/json"})
        )
    typer.echo(
        json.dumps(camp)
        if as_json
        else f"imported {file} as campaign {camp['name']!r} (id {camp['id']}, {camp['status']}, "
        f"{camp['counts']['wafers']} wafers, {camp['counts']['trials']} trials)"
    )
