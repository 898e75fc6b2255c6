"""``fabloop bench load``: many simulated workers against one ``fabloop serve`` process, with the latency
of each route of the worker protocol.

The benchmark migrates a fresh database (a temporary SQLite file or a new PostgreSQL database), writes
one staff and ``--workers`` worker tokens, starts one server process on 127.0.0.1 (the reaper on) and
creates enough auto-fabricated campaigns that no worker runs out of robots. Each simulated worker (one
thread, one ``httpx.Client``, its own token) does what ``fabloop worker`` does, with a fake evaluator
(a wait, no simulation):

* claims any ready robot (``POST /claims`` with a request id, repeated after a network error);
* posts one trial every ``--trial-interval`` seconds, drawn uniformly (2-5 s by default, about a short
  simulated episode or a stand trial), with consecutive indices;
* heartbeats every lease/3 (the claim answer's ``heartbeat_s``) while it holds the robot;
* completes the robot after ``--trials-per-robot`` trials and claims the next one;
* when the window ends, releases the robot it holds.

The workers start spread over the first trial interval. Latency is the client-side round trip; each
route's figures (count, p50, p99, max) and its non-2xx answers and network errors are reported. Goal
(issue 14): p99 <= 100 ms on every route with 100 workers on PostgreSQL. Everything random is seeded.
"""

from __future__ import annotations

import gc
import json
import random
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import typer

from fabloop.bench.service import (
    TARGET_P99_MS,
    Window,
    _create_campaign,
    _error_key,
    _tail,
    bench_tokens,
    cpu_seconds,
    fresh_database,
    server_process,
    trial_body,
)

#: The routes measured, in report order.
ROUTES = ("claim", "heartbeat", "trials", "complete", "release")
#: Robots per benchmark campaign (the largest wafer).
CAPACITY = 64
#: Campaigns are sized for this many robots per worker per minute, with a margin.
ROBOTS_PER_WORKER_MINUTE = 6


def register(app: typer.Typer) -> None:
    """Add ``fabloop bench load`` to ``fabloop bench``."""

    @app.command("load")
    def load_bench(
        workers: int = typer.Option(100, "--workers", min=1, max=500, help="Simulated workers."),
        seconds: float = typer.Option(60.0, "--seconds", min=1.0, max=3600, help="Length of the run."),
        db: str = typer.Option(
            "postgresql", "--db", help="sqlite (a temporary file) or postgresql (a new database)."
        ),
        trial_interval: tuple[float, float] = typer.Option(
            (2.0, 5.0), "--trial-interval", help="Seconds between a worker's trials: min max (uniform)."
        ),
        trials_per_robot: int = typer.Option(5, "--trials-per-robot", min=1, max=10_000),
        lease: float = typer.Option(
            15.0, "--lease", min=0.5, help="Lease of a claim, s (heartbeats every lease/3)."
        ),
        seed: int = typer.Option(0, "--seed", help="Seed of the trial intervals and start offsets."),
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
    ) -> None:
        """p50/p99 per route (claim, heartbeat, trials, complete, release) of --workers simulated workers
        on one server process."""
        if db not in ("sqlite", "postgresql", "postgres"):
            raise typer.BadParameter("--db is sqlite or postgresql")
        lo, hi = trial_interval
        if not 0 < lo <= hi:
            raise typer.BadParameter("--trial-interval is min max with 0 < min <= max")
        result = run(
            workers=workers,
            seconds=seconds,
            db=db,
            trial_interval=(lo, hi),
            trials_per_robot=trials_per_robot,
            lease_s=lease,
            seed=seed,
            progress=not json_out,
        )
        typer.echo(json.dumps(result, indent=1) if json_out else report(result))
        if result.get("error"):
            raise typer.Exit(1)


# ----------------------------------------------------------------------------- one simulated worker


@dataclass
class WorkerStats:
    """What one simulated worker measured, per route."""

    routes: dict[str, Window] = field(default_factory=lambda: {r: Window() for r in ROUTES})
    claims_empty: int = 0
    robots_completed: int = 0
    trials_acked: int = 0
    leases_lost: int = 0


class SimulatedWorker:
    """One worker's protocol loop with a fake evaluator (see the module docstring)."""

    def __init__(
        self,
        client: Any,
        *,
        rng: random.Random,
        trial_interval: tuple[float, float],
        deadline: float,
        idle_s: float = 1.0,
    ) -> None:
        self.client = client
        self.rng = rng
        self.trial_interval = trial_interval
        self.deadline = deadline
        self.idle_s = idle_s
        self.stats = WorkerStats()
        #: Status of the last answer that was not accepted (``None``: a network error).
        self.last_status: int | None = None
        #: ``perf_counter`` at which each accepted request of a route was sent (parallel to its latencies).
        self.sent_at: dict[str, list[float]] = {}

    def _call(self, route: str, path: str, body: dict[str, Any], ok: tuple[int, ...]) -> Any | None:
        """POST ``body``; the answer if its status is in ``ok`` (latency recorded), else ``None``."""
        import httpx

        w = self.stats.routes[route]
        t0 = time.perf_counter()
        try:
            r = self.client.post(path, json=body)
        except httpx.HTTPError as exc:
            key = f"network {type(exc).__name__}"
            w.errors[key] = w.errors.get(key, 0) + 1
            self.last_status = None
            return None
        dt = (time.perf_counter() - t0) * 1000
        if r.status_code in ok:
            w.latencies_ms.append(dt)
            self.sent_at.setdefault(route, []).append(t0)
            return r
        key = _error_key(r)
        w.errors[key] = w.errors.get(key, 0) + 1
        self.last_status = r.status_code
        return None

    def _sleep_until(self, t: float) -> None:
        time.sleep(max(0.0, t - time.perf_counter()))

    def run(self, start_at: float) -> None:
        """From ``start_at`` plus a draw in the first trial interval: claim, tune, complete, again, until
        the deadline."""
        self._sleep_until(start_at + self.rng.uniform(0, self.trial_interval[0]))
        while time.perf_counter() < self.deadline:
            grant = self._claim()
            if grant is None:
                self._sleep_until(min(self.deadline, time.perf_counter() + self.idle_s))
                continue
            self._tune(grant)

    def _claim(self) -> dict[str, Any] | None:
        request_id = str(uuid.uuid4())  # repeated on a retry: a lost answer claims nothing new
        while time.perf_counter() < self.deadline:
            r = self._call("claim", "/api/v1/claims", {"request_id": request_id}, ok=(201, 204))
            if r is None:
                self._sleep_until(min(self.deadline, time.perf_counter() + self.idle_s))
                continue
            if r.status_code == 204:
                self.stats.claims_empty += 1
                return None
            grant: dict[str, Any] = r.json()
            return grant
        return None

    def _tune(self, grant: dict[str, Any]) -> None:
        claim = f"/api/v1/claims/{grant['claim_id']}"
        epoch = grant["epoch"]
        budget = grant["campaign"]["trials_per_robot"]
        index = len(grant["trials"])
        now = time.perf_counter()
        next_beat = now + float(grant["heartbeat_s"])
        wait_s = self.rng.uniform(*self.trial_interval)
        next_trial = now + wait_s
        while index < budget:
            due = min(next_beat, next_trial)
            if due >= self.deadline:
                self._sleep_until(self.deadline)
                self._call(
                    "release", f"{claim}/release", {"epoch": epoch, "reason": "benchmark over"}, ok=(200,)
                )
                return
            self._sleep_until(due)
            if next_beat <= next_trial:
                r = self._call("heartbeat", f"{claim}/heartbeat", {"epoch": epoch}, ok=(200,))
                next_beat = time.perf_counter() + float(grant["heartbeat_s"])
                if r is None and self._lost():
                    return
                continue
            trial = trial_body(epoch, index, config_hash="bench-load", wall_s=round(wait_s, 3))
            while self._call("trials", f"{claim}/trials", trial, ok=(200, 201)) is None:
                if self._lost() or time.perf_counter() >= self.deadline:
                    return
                time.sleep(0.2)  # a network error: the same trial id again
            self.stats.trials_acked += 1
            index += 1
            wait_s = self.rng.uniform(*self.trial_interval)
            next_trial = time.perf_counter() + wait_s
        if self._call("complete", f"{claim}/complete", {"epoch": epoch}, ok=(200,)) is not None:
            self.stats.robots_completed += 1

    def _lost(self) -> bool:
        """Whether the last failure was a 409 (the lease is gone: stop the robot)."""
        lost = self.last_status == 409
        if lost:
            self.stats.leases_lost += 1
        return lost


# ----------------------------------------------------------------------------- the run


def run(
    *,
    workers: int,
    seconds: float,
    db: str,
    trial_interval: tuple[float, float] = (2.0, 5.0),
    trials_per_robot: int = 5,
    lease_s: float = 15.0,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the benchmark and return its figures (see the module docstring)."""
    import httpx

    def say(msg: str) -> None:
        if progress:
            print(msg, file=sys.stderr, flush=True)

    mean_robot_s = trials_per_robot * sum(trial_interval) / 2
    robots_needed = workers * (1 + seconds / max(mean_robot_s, 1e-3)) * 1.5 + ROBOTS_PER_WORKER_MINUTE
    n_campaigns = max(1, -(-int(robots_needed) // CAPACITY))
    result: dict[str, Any] = {
        "benchmark": "load",
        "workers": workers,
        "seconds": seconds,
        "trial_interval_s": list(trial_interval),
        "trials_per_robot": trials_per_robot,
        "lease_s": lease_s,
        "heartbeat_s": round(lease_s / 3, 3),
        "server_processes": 1,
        "campaigns": n_campaigns,
        "target_p99_ms": TARGET_P99_MS,
        "seed": seed,
    }
    with fresh_database(db) as database, tempfile.TemporaryDirectory(prefix="fabloop-load-log-") as tmp:
        result["db"] = database.kind
        staff, tokens = bench_tokens(database.url, workers)
        log_path = Path(tmp) / "server.log"
        say(f"starting fabloop serve on {database.kind} ...")
        with server_process(database.url, log_path) as (base, pid):
            say(f"creating {n_campaigns} campaigns of {CAPACITY} robots ...")
            for k in range(n_campaigns):
                _create_campaign(
                    base,
                    staff,
                    f"load-{k}",
                    CAPACITY,
                    trials_per_robot=trials_per_robot,
                    lease_s=lease_s,
                    max_attempts=3,
                )
            clients = [
                httpx.Client(base_url=base, headers={"Authorization": f"Bearer {t}"}, timeout=30.0)
                for t in tokens
            ]
            start = time.perf_counter() + 0.5
            deadline = start + seconds
            sims = [
                SimulatedWorker(
                    c, rng=random.Random(seed * 100_003 + i), trial_interval=trial_interval, deadline=deadline
                )
                for i, c in enumerate(clients)
            ]
            say(f"{workers} workers for {seconds:g} s ...")
            # The simulated workers stand in for separate processes: a full collection of this one
            # process's heap (~150 000 objects, 100-300 ms) would stall all of them at once and be
            # measured as the server's latency. Freeze what the set-up made (as `fabloop serve` does).
            gc.collect()
            gc.freeze()
            cpu0 = cpu_seconds(pid)
            threads = [
                threading.Thread(target=s.run, args=(start,), name=f"load-worker-{i}", daemon=True)
                for i, s in enumerate(sims)
            ]
            try:
                for t in threads:
                    t.start()
                for t in threads:
                    t.join(seconds + 120)
            finally:
                for c in clients:
                    c.close()
            cpu1 = cpu_seconds(pid)
            elapsed = time.perf_counter() - start
            gc.unfreeze()
            if cpu0 is not None and cpu1 is not None:
                result["server_cpu_s"] = round(cpu1 - cpu0, 1)
                result["server_cpu_share"] = round((cpu1 - cpu0) / elapsed, 2)
        server_log = _tail(log_path, 4000)
        if "Traceback" in server_log:
            result["server_log_tail"] = server_log
    result["routes"] = _merge(sims, elapsed, start)
    result["claims_empty"] = sum(s.stats.claims_empty for s in sims)
    result["robots_completed"] = sum(s.stats.robots_completed for s in sims)
    result["trials_acknowledged"] = sum(s.stats.trials_acked for s in sims)
    result["leases_lost"] = sum(s.stats.leases_lost for s in sims)
    _judge(result)
    return result


#: Width of the time slices of :func:`_by_slice`, s.
SLICE_S = 10.0


def _merge(sims: list[SimulatedWorker], elapsed: float, start: float) -> dict[str, Any]:
    out = {}
    for route in ROUTES:
        merged = Window(seconds=elapsed)
        sent: list[float] = []
        for s in sims:
            w = s.stats.routes[route]
            merged.latencies_ms.extend(w.latencies_ms)
            sent.extend(s.sent_at.get(route, []))
            for k, v in w.errors.items():
                merged.errors[k] = merged.errors.get(k, 0) + v
        out[route] = merged.summary() | {"by_slice": _by_slice(sent, merged.latencies_ms, start)}
    return out


def _by_slice(sent: list[float], latencies_ms: list[float], start: float) -> list[dict[str, Any]]:
    """Count, p50 and p99 of the requests sent in each :data:`SLICE_S` of the run (the first slice holds
    the workers' start, the last their releases), to tell a burst from the steady state."""
    slices: dict[int, Window] = {}
    for t, ms in zip(sent, latencies_ms, strict=True):
        slices.setdefault(max(0, int((t - start) // SLICE_S)), Window()).latencies_ms.append(ms)
    rows = []
    for k in sorted(slices):
        summary = slices[k].summary()
        rows.append(
            {
                "from_s": k * SLICE_S,
                "count": summary["count"],
                "p50_ms": summary["p50_ms"],
                "p99_ms": summary["p99_ms"],
            }
        )
    return rows


def _judge(result: dict[str, Any]) -> None:
    routes = result["routes"]
    result["errors"] = sum(sum(s["errors"].values()) for s in routes.values())
    result["server_5xx"] = sum(
        n for s in routes.values() for k, n in s["errors"].items() if k.startswith("5")
    )
    result["met"] = {r: s["p99_ms"] <= TARGET_P99_MS for r, s in routes.items() if s["count"]}
    result["not_exercised"] = [r for r, s in routes.items() if not s["count"]]
    if result["errors"]:
        result["error"] = f"{result['errors']} requests were not answered 2xx"


def report(r: dict[str, Any]) -> str:
    """The figures as text."""
    lines = [
        f"fabloop bench load — {r['db']}, 1 server process, {r['workers']} workers, {r['seconds']:g} s; "
        f"a trial every {r['trial_interval_s'][0]:g}-{r['trial_interval_s'][1]:g} s per worker, "
        f"{r['trials_per_robot']} trials per robot, lease {r['lease_s']:g} s (heartbeat {r['heartbeat_s']:g} s)"
    ]
    for route, s in r["routes"].items():
        lines.append(
            f"  {route:<10} {s['count']:>7,}  {s['per_s']:>7.1f}/s  p50 {s['p50_ms']:>7.2f} ms  "
            f"p99 {s['p99_ms']:>7.2f} ms  max {s['max_ms']:>8.2f} ms  errors {sum(s['errors'].values())}"
            + (f" {s['errors']}" if s["errors"] else "")
        )
        if s.get("by_slice"):
            lines.append(
                f"    p99 per {SLICE_S:g} s from the start: "
                + " / ".join(f"{b['p99_ms']:.0f}" for b in s["by_slice"])
                + " ms"
            )
    lines.append(
        f"robots completed {r['robots_completed']}, trials acknowledged {r['trials_acknowledged']}, "
        f"empty claims {r['claims_empty']}, leases lost {r['leases_lost']}, server CPU "
        f"{r.get('server_cpu_s', '?')} s ({r.get('server_cpu_share', '?')} of a core)"
    )
    missed = [route for route, ok in r["met"].items() if not ok]
    lines.append(
        f"goal p99 <= {r['target_p99_ms']:g} ms: " + (f"MISSED on {', '.join(missed)}" if missed else "met")
    )
    if r["not_exercised"]:
        lines.append(f"not exercised: {', '.join(r['not_exercised'])}")
    if r.get("error"):
        lines.append(f"ERROR: {r['error']}")
    return "\n".join(lines)
