"""``fabloop bench planner``: the last robot's ``POST /complete`` latency and the wafer-to-wafer delay.

A paper-scale campaign (21 wafers of K = 5 robots, 50 trials each, auto-fabricated, the paper's spaces)
runs against a ``fabloop serve`` subprocess. For each wafer the benchmark claims its robots, posts their
trials (a synthetic reward of morphology and controller, so the morphology GP has a real landscape),
completes all but the last robot, and then measures

* ``complete_ms``: the latency of the last robot's ``POST /complete`` (the request that ends the wafer);
* ``next_wafer_ms``: how soon after the wafer's last robot the next wafer is proposed, from the
  server's own timestamps (the next wafer's ``proposed_at`` minus this wafer's ``completed_at``, both
  taken by the server's clock), so the client's polling (every 50 ms) does not compete with the planner
  for the server's CPU and its period does not round the figure;
* ``next_wafer_seen_ms``: the same as the client sees it (from sending the last ``POST /complete``
  until a poll shows the next wafer; includes up to one polling period).

``--server-tree`` serves from another checkout (its cwd, first on ``PYTHONPATH``), so the
same client measures an older server: how docs/results/benchmarks compares planning inside the request
with the planner thread.
"""

from __future__ import annotations

import json
import math
import statistics
import tempfile
import time
import uuid
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

import typer

#: The paper-scale campaign (docs/algorithm.md §3: 21 wafers, K = 5, 50 trials per robot).
PAPER_SCALE = {"wafer_budget": 21, "wafer_capacity": 5, "trials_per_robot": 50, "n_init_controllers": 5}


def register(app: typer.Typer) -> None:
    """Add ``bench planner`` to the ``bench`` command group."""

    @app.command("planner")
    def planner_bench(
        db: Annotated[str, typer.Option(help="sqlite, postgres, or a database URL.")] = "sqlite",
        wafers: Annotated[int, typer.Option(min=2, max=200, help="Wafers of the campaign.")] = 21,
        trials: Annotated[int, typer.Option(min=1, max=500, help="Trials per robot.")] = 50,
        server_tree: Annotated[
            Path | None, typer.Option(help="Serve from this checkout instead (before/after runs).")
        ] = None,
        json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    ) -> None:
        """Measure the wafer-ending POST /complete and the delay until the next wafer is proposed."""
        result = run(db=db, wafers=wafers, trials=trials, server_tree=server_tree)
        if json_out:
            typer.echo(json.dumps(result, indent=2))
        else:
            _print_report(result)


def _reward(morphology: list[float], controller: list[float], space: list[dict[str, Any]]) -> float:
    """A smooth synthetic landscape: best near the middle of the morphology box and of the controller box."""
    m = sum((v - 1.05) ** 2 for v in morphology)
    c = sum(((v - p["low"]) / (p["high"] - p["low"]) - 0.6) ** 2 for v, p in zip(controller, space))
    return 10.0 - 4.0 * m - c


def _summary(values: list[float]) -> dict[str, float]:
    ordered = sorted(values)
    return {
        "n": len(ordered),
        "median": round(statistics.median(ordered), 2),
        "p90": round(ordered[min(len(ordered) - 1, math.ceil(0.9 * len(ordered)) - 1)], 2),
        "max": round(ordered[-1], 2),
        "mean": round(statistics.fmean(ordered), 2),
    }


def run(*, db: str, wafers: int, trials: int, server_tree: Path | None) -> dict[str, Any]:
    """Run the campaign and return the figures (milliseconds)."""
    import httpx

    from fabloop.bench.service import bench_tokens, fresh_database, server_process

    complete_ms: list[float] = []
    proposal_ms: list[float] = []
    seen_ms: list[float] = []
    with fresh_database(db) as database, tempfile.TemporaryDirectory(prefix="fabloop-bench-") as tmp:
        staff, (worker,) = bench_tokens(database.url, 1)
        with server_process(database.url, Path(tmp) / "server.log", tree=server_tree) as (base, _pid):
            s = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {staff}"}, timeout=120)
            w = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {worker}"}, timeout=120)
            body = {"name": "planner-bench", "auto_fabricate": True, "seed": 3, "lease_s": 600.0}
            body |= PAPER_SCALE | {"wafer_budget": wafers, "trials_per_robot": trials}
            r = s.post("/api/v1/campaigns", json=body)
            r.raise_for_status()
            campaign = r.json()
            cid, k = campaign["id"], campaign["wafer_capacity"]
            for index in range(wafers):
                grants = []
                for _ in range(k):
                    r = w.post("/api/v1/claims", json={"campaign_id": cid})
                    assert r.status_code == 201, f"wafer {index}: claim answered {r.status_code} {r.text}"
                    grants.append(r.json())
                for g in grants:
                    space = g["campaign"]["controller_space"]
                    for i in range(trials):
                        u = ((i * 7919 + g["robot"]["id"] * 104729) % 1000) / 1000
                        controller = [p["low"] + u * (p["high"] - p["low"]) for p in space]
                        post = {
                            "epoch": g["epoch"],
                            "trial_id": str(uuid.uuid4()),
                            "index": i,
                            "controller": controller,
                            "reward": _reward(g["robot"]["morphology"], controller, space),
                            "phase": "init" if i < g["campaign"]["n_init_controllers"] else "bo",
                            "provenance": {"kind": "sim", "config_hash": "bench"},
                            "metrics": {},
                            "wall_s": 0.0,
                        }
                        w.post(f"/api/v1/claims/{g['claim_id']}/trials", json=post).raise_for_status()
                for g in grants[:-1]:
                    w.post(f"/api/v1/claims/{g['claim_id']}/complete", json={"epoch": g["epoch"]})
                last = grants[-1]
                t0 = time.perf_counter()
                r = w.post(f"/api/v1/claims/{last['claim_id']}/complete", json={"epoch": last["epoch"]})
                complete_ms.append((time.perf_counter() - t0) * 1000)
                r.raise_for_status()
                if index == wafers - 1:
                    break
                while s.get(f"/api/v1/campaigns/{cid}").json()["counts"]["wafers"] < index + 2:
                    if time.perf_counter() - t0 > 120:
                        raise RuntimeError(f"wafer {index + 1} was not proposed within 120 s")
                    time.sleep(0.05)
                seen_ms.append((time.perf_counter() - t0) * 1000)
                items = s.get(f"/api/v1/campaigns/{cid}/wafers").json()["items"]
                ended = datetime.fromisoformat(items[index]["completed_at"])
                proposed = datetime.fromisoformat(items[index + 1]["proposed_at"])
                proposal_ms.append((proposed - ended).total_seconds() * 1000)
            s.close()
            w.close()
    return {
        "db": database.kind,
        "server_tree": str(server_tree) if server_tree else None,
        "wafers": wafers,
        "wafer_capacity": PAPER_SCALE["wafer_capacity"],
        "trials_per_robot": trials,
        "last_complete_ms": _summary(complete_ms),
        "next_wafer_ms": _summary(proposal_ms),
        "next_wafer_seen_ms": _summary(seen_ms),
        "last_complete_ms_by_wafer": [round(v, 1) for v in complete_ms],
        "next_wafer_ms_by_wafer": [round(v, 1) for v in proposal_ms],
    }


def _print_report(r: dict[str, Any]) -> None:
    typer.echo(
        f"{r['wafers']} wafers x {r['wafer_capacity']} robots x {r['trials_per_robot']} trials on {r['db']}"
        + (f" (server from {r['server_tree']})" if r["server_tree"] else "")
    )
    for key, label in (
        ("last_complete_ms", "last robot's POST /complete"),
        ("next_wafer_ms", "next wafer (server clock)"),
        ("next_wafer_seen_ms", "next wafer (client sees it)"),
    ):
        s = r[key]
        typer.echo(
            f"  {label:28s} median {s['median']} ms, p90 {s['p90']} ms, max {s['max']} ms (n={s['n']})"
        )
