"""``fabloop bench dashboard``: server time to render a paper-scale campaign's dashboard page and data.

A campaign of 21 wafers x 5 robots x 50 trials (the paper's budget; the last wafer being tuned) is
written straight through the service's ORM models into a temporary SQLite file, with its event log, a
gait image and a cross-evaluation. The app then serves it in-process (TestClient, a signed-in
session): the first data request starts the morphology-GP fit (timed separately: it runs in the
background and is cached per campaign state), then ~10 requests each of the page, the full data JSON
(no ``If-None-Match``; built afresh each time, GP slices cached), the same answer to a second open
page (served from the per-state cache) and an unchanged poll (304) are timed. Target: page + data p50 <= 300 ms.
"""

from __future__ import annotations

import json
import math
import statistics
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import typer

TARGET_MS = 300.0


def register(app: typer.Typer) -> None:
    """Add this benchmark's commands to ``fabloop bench``."""

    @app.command("dashboard")
    def dashboard_bench(
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
        wafers: int = typer.Option(21, min=1, max=200, help="Wafers (fabrication cycles)."),
        robots: int = typer.Option(5, min=1, max=64, help="Robots per wafer (K)."),
        trials: int = typer.Option(50, min=1, max=2000, help="Controller trials per robot."),
        requests: int = typer.Option(10, min=1, max=1000, help="Timed requests of each kind."),
        seed: int = typer.Option(0, help="Seed of the synthetic rewards."),
    ) -> None:
        """Time the campaign page and its data JSON on a paper-scale campaign (target p50 <= 300 ms)."""
        from fabloop._threads import pin_threads

        pin_threads(1)
        result = run(wafers=wafers, robots=robots, trials=trials, requests=requests, seed=seed)
        if json_out:
            typer.echo(json.dumps(result))
        else:
            _print(result)


def _reward(morphology: Any, controller_u: Any, rng: Any) -> float:
    import numpy as np

    shape = 2.0 * math.exp(-float(np.sum(((np.asarray(morphology) - [1.15, 0.95, 1.25]) / 0.3) ** 2)))
    tune = 1.0 - 0.8 * float(np.mean((np.asarray(controller_u) - 0.6) ** 2)) * 4
    return 0.1 + shape * max(tune, 0.0) + 0.02 * float(rng.normal())


def build_campaign(
    url: str, *, wafers: int, robots: int, trials: int, seed: int, complete: bool = True
) -> dict[str, Any]:
    """Write a campaign through the ORM (every wafer tuned, or the last one mid-tuning); returns its id
    and a staff token."""
    import numpy as np
    from sqlalchemy import insert

    from service import auth
    from service.clock import SystemClock
    from service.config import Settings
    from service.db import Database
    from service.models import Campaign, ControllerTrial, CrossEvaluation, Event, Robot, RobotGait, Wafer
    from service.schemas import PAPER_CONTROLLER_SPEC, PAPER_MORPHOLOGY_SPEC, Role, UcbSpec

    rng = np.random.default_rng(seed)
    clock = SystemClock()
    db = Database(Settings(database_url=url, reaper_enabled=False))
    morph_space = [p.model_dump() for p in PAPER_MORPHOLOGY_SPEC]
    ctrl_space = [p.model_dump() for p in PAPER_CONTROLLER_SPEC]
    lo_c = np.array([p["low"] for p in ctrl_space])
    hi_c = np.array([p["high"] for p in ctrl_space])

    def write(session: Any) -> dict[str, Any]:
        now = clock.now()
        campaign = Campaign(
            name="bench: paper-scale campaign",
            strategy="hpc-bbo-contextual",
            status="complete" if complete else "active",
            morphology_space=morph_space,
            controller_space=ctrl_space,
            ucb=UcbSpec().model_dump(),
            wafer_capacity=robots,
            wafer_budget=wafers,
            trials_per_robot=trials,
            n_init_controllers=min(5, trials),
            init_design="sobol",
            seed=seed,
            auto_fabricate=True,
            lease_s=60.0,
            max_attempts=3,
            evaluators=["sim"],
            notes="synthetic rewards; written by fabloop bench dashboard",
            code_version="bench",
            created_at=now,
            completed_at=now if complete else None,
        )
        session.add(campaign)
        session.flush()
        trial_rows: list[dict[str, Any]] = []
        event_rows: list[dict[str, Any]] = []
        best: tuple[float, int] = (-math.inf, 0)
        robot_ids: list[int] = []
        for w in range(wafers):
            # The last wafer is mid-tuning unless ``complete`` (then every robot has all its trials).
            last = w == wafers - 1 and not complete
            wafer = Wafer(
                campaign_id=campaign.id,
                index=w,
                status="testing" if last else "complete",
                notes="auto-fabricated",
                proposed_at=now,
                ordered_at=now,
                fabricated_at=now,
                completed_at=None if last else now,
            )
            session.add(wafer)
            session.flush()
            event_rows += [
                {
                    "campaign_id": campaign.id,
                    "at": now,
                    "kind": k,
                    "wafer_id": wafer.id,
                    "actor": "system",
                    "data": {},
                }
                for k in ("wafer_proposed", "wafer_fabricated", *(() if last else ("wafer_completed",)))
            ]
            for slot in range(robots):
                morphology = rng.uniform(0.7, 1.4, 3).tolist()
                n = trials // 2 if last and slot == 0 else (0 if last and slot > 0 else trials)
                status = ("claimed" if n else "ready") if last else "done"
                us = rng.uniform(0, 1, (n, 8))
                rewards = [_reward(morphology, u, rng) for u in us]
                robot = Robot(
                    wafer_id=wafer.id,
                    campaign_id=campaign.id,
                    slot=slot,
                    morphology=morphology,
                    status=status,
                    attempts=1 if n else 0,
                    epoch=1 if n else 0,
                    n_trials=n,
                    best_reward=max(rewards) if status == "done" else None,
                    best_reward_any=max(rewards) if rewards else None,
                    claimed_by="bench-worker/1" if status == "claimed" else None,
                    ready_at=now,
                    done_at=now if status == "done" else None,
                )
                session.add(robot)
                session.flush()
                robot_ids.append(robot.id)
                if robot.best_reward is not None:
                    best = max(best, (robot.best_reward, robot.id))
                event_rows.append(
                    {
                        "campaign_id": campaign.id,
                        "at": now,
                        "kind": "robot_done",
                        "wafer_id": wafer.id,
                        "robot_id": robot.id,
                        "actor": "worker:bench",
                        "data": {},
                    }
                )
                for i, (u, reward) in enumerate(zip(us, rewards)):
                    trial_rows.append(
                        {
                            "trial_id": uuid.UUID(int=int(rng.integers(0, 2**63)) << 64 | len(trial_rows)),
                            "robot_id": robot.id,
                            "campaign_id": campaign.id,
                            "index": i,
                            "controller": (lo_c + u * (hi_c - lo_c)).tolist(),
                            "reward": reward,
                            "phase": "init" if i < 5 else "bo",
                            "provenance_kind": "sim",
                            "provenance": {"kind": "sim", "config_hash": "bench"},
                            "metrics": {"dx": reward},
                            "wall_s": 0.5,
                            "worker": "bench-worker/1",
                            "notes": "",
                            "created_at": now,
                        }
                    )
        session.execute(insert(ControllerTrial), trial_rows)
        session.execute(insert(Event), event_rows)
        gif = _tiny_gif()
        session.add(
            RobotGait(
                robot_id=best[1],
                campaign_id=campaign.id,
                media_type="image/gif",
                data=gif,
                size_bytes=len(gif),
                width=1,
                height=1,
                sha256="0" * 64,
                uploaded_by="bench",
                uploaded_at=now,
            )
        )
        top = robot_ids[:4]
        session.add(
            CrossEvaluation(
                campaign_id=campaign.id,
                robot_ids=top,
                rewards=[[1.0 if i == j else 0.8 for j in range(4)] for i in range(4)],
                notes="bench",
                uploaded_by="bench",
                computed_at=now,
            )
        )
        _, token = auth.create_token(session, role=Role.STAFF, name="bench-staff", now=now)
        return {
            "campaign_id": campaign.id,
            "token": token,
            "trials": len(trial_rows),
            "events": len(event_rows),
        }

    try:
        return db.write(write)
    finally:
        db.dispose()


def _tiny_gif() -> bytes:
    # A 1x1 GIF89a, built byte by byte (header, screen, 2-colour table, image, LZW data, trailer).
    return (
        b"GIF89a\x01\x00\x01\x00\x80\x00\x00\x00\x00\x00\xff\xff\xff"
        b",\x00\x00\x00\x00\x01\x00\x01\x00\x00\x02\x02D\x01\x00;"
    )


def _stats(samples_s: list[float]) -> dict[str, float]:
    ms = sorted(1000.0 * s for s in samples_s)
    return {
        "p50_ms": round(statistics.median(ms), 2),
        "p90_ms": round(ms[min(len(ms) - 1, int(0.9 * len(ms)))], 2),
        "max_ms": round(ms[-1], 2),
        "n": len(ms),
    }


def run(
    *, wafers: int = 21, robots: int = 5, trials: int = 50, requests: int = 10, seed: int = 0
) -> dict[str, Any]:
    """Build the campaign, serve it in-process, time the page and its data. Returns the figures."""
    from fastapi.testclient import TestClient

    from service.config import Settings
    from service.dashboard.gp_slices import SLICES
    from service.dashboard.viewmodel import RESPONSES
    from service.main import create_app
    from service.migrate import upgrade

    with tempfile.TemporaryDirectory(prefix="fabloop-bench-dashboard-") as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        t0 = time.perf_counter()
        upgrade(url)
        built = build_campaign(url, wafers=wafers, robots=robots, trials=trials, seed=seed)
        build_s = time.perf_counter() - t0
        SLICES.clear()
        app = create_app(Settings(database_url=url, reaper_enabled=False, planner_enabled=False))
        cid = built["campaign_id"]
        with TestClient(app, base_url="http://127.0.0.1") as client:
            r = client.post("/dashboard/login", json={"token": built["token"]})
            r.raise_for_status()
            page_url, data_url = f"/dashboard/campaigns/{cid}", f"/dashboard/api/campaigns/{cid}/data"
            t = time.perf_counter()
            first = client.get(data_url)
            cold_s = time.perf_counter() - t
            first.raise_for_status()
            t = time.perf_counter()
            SLICES.wait(120.0)
            gp_fit_s = time.perf_counter() - t + cold_s
            page_s, data_s, shared_s, poll_s = [], [], [], []
            size = 0
            etag = ""
            for _ in range(requests):
                t = time.perf_counter()
                page = client.get(page_url)
                page_s.append(time.perf_counter() - t)
                page.raise_for_status()
                RESPONSES.clear()  # time a full build (GP slices cached), not the shared answer
                t = time.perf_counter()
                data = client.get(data_url)
                data_s.append(time.perf_counter() - t)
                data.raise_for_status()
                t = time.perf_counter()
                client.get(data_url).raise_for_status()  # another open page: the shared answer
                shared_s.append(time.perf_counter() - t)
                size, etag = len(data.content), data.headers["etag"]
                payload = data.json()
                assert payload["gp"]["available"] and payload["gp"]["fresh"], payload["gp"]
                t = time.perf_counter()
                poll = client.get(data_url, headers={"If-None-Match": etag})
                poll_s.append(time.perf_counter() - t)
                assert poll.status_code == 304, poll.status_code
        app.state.ctx.db.dispose()
    page_st, data_st, poll_st = _stats(page_s), _stats(data_s), _stats(poll_s)
    shared_st = _stats(shared_s)
    total_p50 = statistics.median(a + b for a, b in zip(page_s, data_s)) * 1000.0
    return {
        "benchmark": "dashboard",
        "campaign": {
            "wafers": wafers,
            "robots_per_wafer": robots,
            "trials_per_robot": trials,
            "trials": built["trials"],
        },
        "build_s": round(build_s, 3),
        "first_data_request_ms": round(cold_s * 1000.0, 1),
        "gp_fit_s": round(gp_fit_s, 3),
        "page": page_st,
        "data": data_st,
        "data_shared": shared_st,
        "poll_304": poll_st,
        "data_bytes": size,
        "page_plus_data_p50_ms": round(total_p50, 2),
        "target_ms": TARGET_MS,
        "meets_target": total_p50 <= TARGET_MS,
    }


def _print(result: dict[str, Any]) -> None:
    c = result["campaign"]
    typer.echo(
        f"dashboard bench: {c['wafers']} wafers x {c['robots_per_wafer']} robots x {c['trials_per_robot']} trials "
        f"({c['trials']} trials), built in {result['build_s']:.2f} s"
    )
    typer.echo(
        f"  first data request {result['first_data_request_ms']:.0f} ms; GP fit (background, cached) "
        f"{result['gp_fit_s']:.2f} s"
    )
    rows = (
        ("page", "campaign page"),
        ("data", "data JSON (built)"),
        ("data_shared", "data JSON (shared)"),
        ("poll_304", "unchanged poll"),
    )
    for key, label in rows:
        s = result[key]
        typer.echo(
            f"  {label:19s} p50 {s['p50_ms']:7.1f} ms  p90 {s['p90_ms']:7.1f} ms  max {s['max_ms']:7.1f} ms"
        )
    verdict = "meets" if result["meets_target"] else "MISSES"
    typer.echo(
        f"  page + data p50 {result['page_plus_data_p50_ms']:.1f} ms ({verdict} the {result['target_ms']:.0f} ms "
        f"target); data {result['data_bytes'] / 1024:.0f} KiB"
    )
