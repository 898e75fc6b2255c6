"""``fabloop bench flood``: another token's latency while one token floods the server (issue 14 item 5).

One ``fabloop serve`` process (its default limits: ``service.ratelimit``) on a fresh database
(:func:`fabloop.bench.service.fresh_database`). ``--victims`` simulated workers, each with its own
worker token, run the protocol at a realistic rate (:class:`fabloop.bench.load.SimulatedWorker`: claim,
a trial every 0.05-0.15 s, a heartbeat every ``lease_s / 3``, complete) for ``--seconds``:

1. **alone**: the victims only;
2. **flood**: the victims while one more worker token, in a separate process (so its threads do not
   share the victims' interpreter lock), sends heartbeats on its one claim from ``--flood-threads``
   threads as fast as the server answers (the security probe's flood, docs/reliability.md §5).

The figure is the victims' p99 over every request they made (per route too), and the goal is flood
p99 <= 2x alone p99. The flooder's answers are counted by status (200 admitted, 429 limited); the
server's CPU seconds per phase and the flooding process's own are reported too (they share the
machine's cores).
"""

from __future__ import annotations

import json
import multiprocessing
import random
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import typer

from fabloop.bench.load import ROUTES, SimulatedWorker
from fabloop.bench.service import (
    Window,
    _create_campaign,
    _tail,
    bench_tokens,
    cpu_seconds,
    fresh_database,
    server_process,
)

#: Goal: the victims' p99 with the flood at most this many times their p99 alone.
TARGET_RATIO = 2.0
#: The victims' seconds between two trials (uniform).
TRIAL_INTERVAL = (0.05, 0.15)
#: Lease of the victims' campaigns, s (a heartbeat every third of it).
LEASE_S = 3.0


def register(app: typer.Typer) -> None:
    """Add ``fabloop bench flood`` to ``fabloop bench``."""

    @app.command("flood")
    def flood_bench(
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
        db: str = typer.Option("sqlite", "--db", help="sqlite, postgres or a URL (as bench service)."),
        victims: int = typer.Option(4, "--victims", min=1, max=32, help="Simulated workers, a token each."),
        flood_threads: int = typer.Option(16, "--flood-threads", min=1, max=64, help="Flooding threads."),
        seconds: float = typer.Option(
            30.0,
            "--seconds",
            min=1.0,
            max=120.0,
            help="Length of each phase (a p99 needs a few thousand requests).",
        ),
        seed: int = typer.Option(0, "--seed", help="Seed of the victims' trial intervals."),
    ) -> None:
        """Victims' p50/p99 alone and while one token floods, on one server process."""
        result = run(
            db=db,
            victims=victims,
            flood_threads=flood_threads,
            seconds=seconds,
            seed=seed,
            progress=not json_out,
        )
        typer.echo(json.dumps(result) if json_out else report(result))


# ----------------------------------------------------------------------------- the flooder


def _flood_process(
    base: str, token: str, claim_id: int, epoch: int, seconds: float, threads: int, out: Any
) -> None:
    """Heartbeats on one claim from ``threads`` threads for ``seconds``; puts the status counts."""
    import httpx

    counts: dict[str, int] = {}
    lock = threading.Lock()
    deadline = time.perf_counter() + seconds

    def target() -> None:
        mine: dict[str, int] = {}
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=30) as c:
            while time.perf_counter() < deadline:
                try:
                    key = str(
                        c.post(f"/api/v1/claims/{claim_id}/heartbeat", json={"epoch": epoch}).status_code
                    )
                except httpx.HTTPError as exc:
                    key = f"network {type(exc).__name__}"
                mine[key] = mine.get(key, 0) + 1
        with lock:
            for k, v in mine.items():
                counts[k] = counts.get(k, 0) + v

    started, cpu = time.perf_counter(), time.process_time()
    pool = [threading.Thread(target=target) for _ in range(threads)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    out.put(
        {
            "seconds": round(time.perf_counter() - started, 2),
            "client_cpu_s": round(time.process_time() - cpu, 2),
            "answers": counts,
        }
    )


# ----------------------------------------------------------------------------- the victims


def _victims(base: str, tokens: list[str], seconds: float, rng: random.Random) -> dict[str, Any]:
    """Run one simulated worker per token for ``seconds``; their merged figures."""
    import httpx

    clients = [
        httpx.Client(base_url=base, headers={"Authorization": f"Bearer {t}"}, timeout=30) for t in tokens
    ]
    start = time.perf_counter()
    sims = [
        SimulatedWorker(
            c, rng=random.Random(rng.random()), trial_interval=TRIAL_INTERVAL, deadline=start + seconds
        )
        for c in clients
    ]
    threads = [threading.Thread(target=s.run, args=(start,)) for s in sims]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        for c in clients:
            c.close()
    elapsed = time.perf_counter() - start
    merged, by_route = Window(seconds=elapsed), {}
    for route in ROUTES:
        w = Window(seconds=elapsed)
        for s in sims:
            w.latencies_ms.extend(s.stats.routes[route].latencies_ms)
            for k, v in s.stats.routes[route].errors.items():
                w.errors[k] = w.errors.get(k, 0) + v
        if w.latencies_ms or w.errors:
            by_route[route] = w.summary()
        merged.latencies_ms.extend(w.latencies_ms)
        for k, v in w.errors.items():
            merged.errors[f"{route} {k}"] = merged.errors.get(f"{route} {k}", 0) + v
    return {"all": merged.summary(), "routes": by_route}


# ----------------------------------------------------------------------------- the run


def _spent(before: float | None, after: float | None) -> float | None:
    return round(after - before, 2) if before is not None and after is not None else None


def run(
    *, db: str, victims: int, flood_threads: int, seconds: float, seed: int = 0, progress: bool = True
) -> dict[str, Any]:
    """Run both phases and return their figures (see the module docstring)."""
    import httpx

    def say(msg: str) -> None:
        if progress:
            print(msg, file=sys.stderr, flush=True)

    rng = random.Random(seed)
    result: dict[str, Any] = {
        "victims": victims,
        "flood_threads": flood_threads,
        "seconds": seconds,
        "server_processes": 1,
        "trial_interval_s": list(TRIAL_INTERVAL),
        "lease_s": LEASE_S,
        "target_ratio": TARGET_RATIO,
    }
    with fresh_database(db) as database, tempfile.TemporaryDirectory(prefix="fabloop-flood-") as tmp:
        result["db"] = database.kind
        staff, workers = bench_tokens(database.url, victims + 1)
        victim_tokens, flood_token = workers[:victims], workers[victims]
        log_path = Path(tmp) / "server.log"
        say(f"starting fabloop serve on {database.kind} (default limits) ...")
        with server_process(database.url, log_path) as (base, pid):
            flood_campaign = _create_campaign(base, staff, "flood", capacity=1)
            for phase in ("warm-up", "alone", "flood"):
                _create_campaign(
                    base, staff, f"victims-{phase}", capacity=64, trials_per_robot=10, lease_s=LEASE_S
                )
            grant = httpx.post(
                f"{base}/api/v1/claims",
                json={"campaign_id": flood_campaign["id"], "worker_name": "flooder"},
                headers={"Authorization": f"Bearer {flood_token}"},
                timeout=30,
            ).json()
            _victims(base, victim_tokens, 1.0, rng)  # warm-up: connections, caches
            say(f"alone: {victims} victims x {seconds:g} s ...")
            c0 = cpu_seconds(pid)
            result["alone"] = _victims(base, victim_tokens, seconds, rng)
            result["alone"]["server_cpu_s"] = _spent(c0, cpu_seconds(pid))
            say(f"flood: {victims} victims and {flood_threads} flooding threads x {seconds:g} s ...")
            spawn = multiprocessing.get_context("spawn")
            out = spawn.Queue()
            flooder = spawn.Process(
                target=_flood_process,
                args=(
                    base,
                    flood_token,
                    grant["claim_id"],
                    grant["epoch"],
                    seconds + 1.5,
                    flood_threads,
                    out,
                ),
            )
            flooder.start()
            time.sleep(1.0)  # the flood is under way before the victims start
            c0 = cpu_seconds(pid)
            result["flood"] = _victims(base, victim_tokens, seconds, rng)
            result["flood"]["server_cpu_s"] = _spent(c0, cpu_seconds(pid))
            flood = out.get(timeout=120)
            flooder.join(timeout=30)
            answers = flood["answers"]
            flood["per_s"] = round(sum(answers.values()) / flood["seconds"], 1)
            flood["admitted_per_s"] = round(answers.get("200", 0) / flood["seconds"], 1)
            result["flooder"] = flood
        if "Traceback" in (tail := _tail(log_path, 4000)):
            result["server_log_tail"] = tail
    alone, flooded = result["alone"]["all"]["p99_ms"], result["flood"]["all"]["p99_ms"]
    result["p99_ratio"] = round(flooded / alone, 2) if alone else None
    result["met"] = result["p99_ratio"] is not None and result["p99_ratio"] <= TARGET_RATIO
    return result


def report(r: dict[str, Any]) -> str:
    """The human-readable summary of :func:`run`'s result."""
    lines = [
        f"fabloop bench flood — {r['db']}, 1 server process, {r['victims']} victim workers, "
        f"{r['flood_threads']} flooding threads, {r['seconds']:g} s phases"
    ]
    for phase in ("alone", "flood"):
        a = r[phase]["all"]
        lines.append(
            f"  victims {phase:<6} {a['count']:>6,} requests {a['per_s']:>7.1f}/s  p50 {a['p50_ms']:>7.2f} ms  "
            f"p99 {a['p99_ms']:>7.2f} ms  errors {sum(a['errors'].values())}  "
            f"server CPU {r[phase].get('server_cpu_s')} s"
        )
        for route, s in r[phase]["routes"].items():
            lines.append(
                f"    {route:<10} {s['count']:>6,}  p50 {s['p50_ms']:>7.2f} ms  p99 {s['p99_ms']:>7.2f} ms"
            )
    f = r["flooder"]
    lines.append(
        f"  flooder: {f['per_s']:.0f} requests/s, {f['admitted_per_s']:.0f}/s admitted; answers {f['answers']}; "
        f"its own CPU {f.get('client_cpu_s')} s"
    )
    lines.append(
        f"victims' p99 with the flood / alone: {r['p99_ratio']}x (goal <= {r['target_ratio']:g}x): "
        f"{'met' if r['met'] else 'MISSED'}"
    )
    return "\n".join(lines)
