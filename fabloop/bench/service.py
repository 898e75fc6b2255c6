"""``fabloop bench service``: acknowledged trial posts and claims per second against a real server, with
latency percentiles, and the post latency as the database grows to 1,000,000 trials.

The benchmark migrates a fresh database (a temporary SQLite file, or a new database on the local
PostgreSQL server), writes one staff and ``--clients`` worker tokens into it, and starts ``fabloop
serve`` as a subprocess on 127.0.0.1 (a free port, the reaper on, access log off). Then:

1. **posts**: each client (one thread, one ``httpx.Client``, one worker token) claims a robot and posts
   trials with consecutive indices for ``--seconds``; a post counts when the server acknowledged it
   (201). Latency is the client-side round trip.
2. **claims**: each client claims a robot and gives it back (release), over and over; claims/s counts
   the granted claims (201) of these cycles, so it is a lower bound (each cycle also pays a release).
3. **growth**: trial rows are bulk-inserted straight into the database (SQLAlchemy Core executemany on
   SQLite, ``COPY`` on PostgreSQL) into a filler campaign's robots until the table holds 100,000 and
   then ``--grow-to`` rows, and phase 1 is measured again at each size (the server keeps running). After
   each load the SQLite WAL is checkpointed (PostgreSQL: ``VACUUM ANALYZE``), as in a database that grew
   over months.

Targets (issue 4): >= 250 posts/s, post p99 <= 100 ms, and post latency growth (p50 at the largest size
over p50 at the smallest) <= 1.5x.
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import typer

from fabloop.local import NO_LIMITS_ENV, ProcessGroup, create_tokens, free_port, wait_for_health

TARGET_POSTS_PER_S = 250.0
TARGET_P99_MS = 100.0
TARGET_GROWTH = 1.5
#: Admin connection used to create (and drop) the benchmark's PostgreSQL database.
PG_ADMIN_URL = os.environ.get(
    "FABLOOP_BENCH_PG_ADMIN", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"
)
#: Robots of the filler campaign that receives the bulk-inserted trials.
FILLER_ROBOTS = 64
#: Rows per bulk-insert batch.
BATCH = 20_000
#: The measured campaign's controller space (the paper's; values in the middle of each range).
CONTROLLER = [23.0, 0.0, 0.2, 0.2, 0.2, 0.2, 0.75, 0.75]


def register(app: typer.Typer) -> None:
    """Add this benchmark's commands to ``fabloop bench``."""

    @app.command("service")
    def service_bench(
        json_out: bool = typer.Option(False, "--json", help="Print one JSON object and nothing else."),
        db: str = typer.Option(
            "sqlite",
            "--db",
            help="sqlite (a temporary file), postgres (a new database on the local server) or a URL.",
        ),
        clients: int = typer.Option(8, "--clients", min=1, max=64, help="Concurrent HTTP clients."),
        seconds: float = typer.Option(10.0, "--seconds", min=0.5, help="Length of each measurement window."),
        grow_to: int = typer.Option(
            1_000_000, "--grow-to", min=0, help="Trials in the database at the last latency point (0: skip)."
        ),
        processes: int = typer.Option(
            1, "--processes", min=1, max=16, help="Server processes (PostgreSQL only; SQLite admits one)."
        ),
    ) -> None:
        """Posts/s, claims/s and p50/p99 latency with concurrent clients against a real server, and the
        post latency as the database grows to --grow-to trials."""
        result = run(
            db=db,
            clients=clients,
            seconds=seconds,
            grow_to=grow_to,
            processes=processes,
            progress=not json_out,
        )
        if json_out:
            typer.echo(json.dumps(result))
        else:
            _print_report(result)
        if result.get("error"):
            raise typer.Exit(1)


# ----------------------------------------------------------------------------- the database


@dataclass
class BenchDatabase:
    """The database under test and how to clean it up."""

    url: str
    kind: str
    cleanup: Callable[[], None] = lambda: None


def _libpq(url: str) -> str:
    return url.replace("postgresql+psycopg://", "postgresql://", 1)


@contextmanager
def fresh_database(db: str) -> Iterator[BenchDatabase]:
    """A migrated database for the run: a temporary SQLite file, a new PostgreSQL database, or ``db``."""
    from service.migrate import upgrade

    if db == "sqlite":
        with tempfile.TemporaryDirectory(prefix="fabloop-bench-") as tmp:
            url = f"sqlite:///{Path(tmp) / 'bench.db'}"
            upgrade(url)
            yield BenchDatabase(url=url, kind="sqlite")
        return
    if db in ("postgres", "postgresql"):
        import psycopg

        name = f"fabloop_bench_{os.getpid()}_{uuid.uuid4().hex[:8]}"
        admin = _libpq(PG_ADMIN_URL)
        with psycopg.connect(admin, autocommit=True, connect_timeout=5) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        url = PG_ADMIN_URL.rpartition("/")[0] + f"/{name}"
        try:
            upgrade(url)
            yield BenchDatabase(url=url, kind="postgresql")
        finally:
            with psycopg.connect(admin, autocommit=True, connect_timeout=5) as conn:
                conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        return
    upgrade(db)
    yield BenchDatabase(url=db, kind="sqlite" if db.startswith("sqlite") else "postgresql")


def bench_tokens(url: str, n_workers: int) -> tuple[str, list[str]]:
    """One staff token and ``n_workers`` worker tokens, written straight into the database."""
    wanted = {"staff": ("staff", "bench-staff")} | {
        f"worker-{i}": ("worker", f"bench-worker-{i}") for i in range(n_workers)
    }
    tokens = create_tokens(url, wanted)
    return tokens["staff"], [tokens[f"worker-{i}"] for i in range(n_workers)]


# ----------------------------------------------------------------------------- the server


@contextmanager
def server_process(
    url: str,
    log_path: Path,
    processes: int = 1,
    tree: Path | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[tuple[str, int]]:
    """``fabloop serve`` on 127.0.0.1 in a subprocess; yields its base URL and pid once ``/health``
    answers. With ``tree`` the server runs from that checkout (its cwd, first on ``PYTHONPATH``);
    ``env`` adds ``FABLOOP_*`` settings (e.g. :data:`NO_LIMITS_ENV`)."""

    port = free_port()
    cmd = [
        sys.executable,
        "-c",
        "from fabloop.cli import main; main()",
        "serve",
        "--db",
        url,
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--no-migrate",
        "--log-level",
        "warning",
        "--processes",
        str(processes),
    ]
    log_path.unlink(missing_ok=True)
    server_env = _server_env(url, tree) | (env or {})
    server = ProcessGroup(cmd, log_path, env=server_env, cwd=tree, stop_timeout_s=15.0).start()
    base = f"http://127.0.0.1:{port}"
    try:
        wait_for_health(base, timeout_s=90, alive=server.alive, log_tail=server.log_tail)
        assert server.pid is not None
        yield base, server.pid
    finally:
        server.stop()


def _server_env(url: str, tree: Path | None) -> dict[str, str]:
    env = {"FABLOOP_DATABASE_URL": url}
    if tree is not None:
        env["PYTHONPATH"] = os.pathsep.join(
            p for p in (str(tree.resolve()), os.environ.get("PYTHONPATH")) if p
        )
    return env


def _process_tree(pid: int) -> list[int]:
    """``pid`` and its descendants (Linux ``/proc``)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for children in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                todo.extend(int(c) for c in children.read_text().split())
            except (OSError, ValueError):
                pass
    return out


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds used by a process and its children (Linux ``/proc``; else ``None``)."""
    total = 0.0
    try:
        for p in _process_tree(pid):
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None
    return total


def _tail(path: Path, n: int = 2000) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except OSError:
        return ""


# ----------------------------------------------------------------------------- load


@dataclass
class Window:
    """What the clients measured in one window."""

    seconds: float = 0.0
    latencies_ms: list[float] = field(default_factory=list)
    errors: dict[str, int] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """Count, rate and percentiles."""
        lat = sorted(self.latencies_ms)
        return {
            "count": len(lat),
            "per_s": round(len(lat) / self.seconds, 1) if self.seconds else 0.0,
            "p50_ms": round(_percentile(lat, 50), 2),
            "p99_ms": round(_percentile(lat, 99), 2),
            "max_ms": round(lat[-1], 2) if lat else math.nan,
            "errors": dict(self.errors),
        }


def _percentile(sorted_values: list[float], q: float) -> float:
    if not sorted_values:
        return math.nan
    k = (len(sorted_values) - 1) * q / 100
    lo, hi = math.floor(k), math.ceil(k)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (k - lo)


def _run_clients(n: int, seconds: float, body: Callable[[int, float, Window], None]) -> Window:
    """Run ``body(i, deadline, window_i)`` in ``n`` threads; merge their windows."""
    windows = [Window() for _ in range(n)]
    failures: list[BaseException] = []
    start = time.perf_counter()
    deadline = start + seconds

    def target(i: int) -> None:
        try:
            body(i, deadline, windows[i])
        except BaseException as exc:  # reported below
            failures.append(exc)

    threads = [threading.Thread(target=target, args=(i,), name=f"bench-client-{i}") for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if failures:
        raise failures[0]
    merged = Window(seconds=time.perf_counter() - start)
    for w in windows:
        merged.latencies_ms.extend(w.latencies_ms)
        for k, v in w.errors.items():
            merged.errors[k] = merged.errors.get(k, 0) + v
    return merged


def _error_key(r: Any) -> str:
    try:
        return f"{r.status_code} {r.json().get('code')}"
    except ValueError:
        return str(r.status_code)


def trial_body(epoch: int, index: int, *, config_hash: str = "bench", wall_s: float = 0.01) -> dict[str, Any]:
    """A simulated trial's post (a fresh ``trial_id``; reward and metric grow with the index)."""
    return {
        "epoch": epoch,
        "trial_id": str(uuid.uuid4()),
        "index": index,
        "controller": CONTROLLER,
        "reward": 0.001 * index,
        "phase": "bo",
        "provenance": {"kind": "sim", "config_hash": config_hash},
        "metrics": {"dx": 0.001 * index},
        "wall_s": wall_s,
    }


class Load:
    """The benchmark's clients: one worker token and one HTTP connection each."""

    def __init__(self, base: str, workers: list[str], campaign_id: int) -> None:
        import httpx

        self.campaign_id = campaign_id
        self.clients = [
            httpx.Client(base_url=base, headers={"Authorization": f"Bearer {t}"}, timeout=30.0)
            for t in workers
        ]
        self.grants: list[dict[str, Any] | None] = [None] * len(workers)
        self.next_index = [0] * len(workers)

    def close(self) -> None:
        """Close every connection."""
        for c in self.clients:
            c.close()

    def _claim(self, i: int) -> dict[str, Any]:
        r = self.clients[i].post(
            "/api/v1/claims", json={"worker_name": f"bench-{i}", "campaign_id": self.campaign_id}
        )
        if r.status_code != 201:
            raise RuntimeError(f"client {i} could not claim a robot: {r.status_code} {r.text[:200]}")
        return r.json()

    def posts(self, seconds: float) -> Window:
        """Each client posts trials on its claimed robot for ``seconds``."""

        def body(i: int, deadline: float, w: Window) -> None:
            client = self.clients[i]
            grant = self.grants[i]
            if grant is None:
                grant = self.grants[i] = self._claim(i)
                self.next_index[i] = len(grant["trials"])
            path = f"/api/v1/claims/{grant['claim_id']}/trials"
            while time.perf_counter() < deadline:
                index = self.next_index[i]
                payload = trial_body(grant["epoch"], index)
                t0 = time.perf_counter()
                r = client.post(path, json=payload)
                dt = (time.perf_counter() - t0) * 1000
                if r.status_code == 201:
                    w.latencies_ms.append(dt)
                    self.next_index[i] = index + 1
                else:
                    key = _error_key(r)
                    w.errors[key] = w.errors.get(key, 0) + 1

        return _run_clients(len(self.clients), seconds, body)

    def claims(self, seconds: float) -> Window:
        """Each client claims a robot and releases it, over and over, for ``seconds``."""

        def body(i: int, deadline: float, w: Window) -> None:
            client = self.clients[i]
            while time.perf_counter() < deadline:
                t0 = time.perf_counter()
                r = client.post(
                    "/api/v1/claims", json={"worker_name": f"bench-c{i}", "campaign_id": self.campaign_id}
                )
                dt = (time.perf_counter() - t0) * 1000
                if r.status_code != 201:
                    key = _error_key(r)
                    w.errors[key] = w.errors.get(key, 0) + 1
                    continue
                w.latencies_ms.append(dt)
                g = r.json()
                rr = client.post(f"/api/v1/claims/{g['claim_id']}/release", json={"epoch": g["epoch"]})
                if rr.status_code != 200:
                    key = f"release {_error_key(rr)}"
                    w.errors[key] = w.errors.get(key, 0) + 1

        return _run_clients(len(self.clients), seconds, body)


def _create_campaign(base: str, staff: str, name: str, capacity: int, **settings: Any) -> dict[str, Any]:
    """Create a campaign (``settings`` override the body's fields); its robots' ids in ``robot_ids``."""
    import httpx

    body = {
        "name": name,
        "strategy": "random",
        "wafer_capacity": capacity,
        "wafer_budget": 1,
        "trials_per_robot": 10_000,
        "n_init_controllers": 0,
        "auto_fabricate": True,
        "lease_s": 3600,
        "max_attempts": 100,
        **settings,
    }
    r = httpx.post(
        f"{base}/api/v1/campaigns", json=body, headers={"Authorization": f"Bearer {staff}"}, timeout=60
    )
    if r.status_code != 201:
        raise RuntimeError(f"could not create campaign {name}: {r.status_code} {r.text[:300]}")
    campaign = r.json()
    r = httpx.get(
        f"{base}/api/v1/campaigns/{campaign['id']}/wafers",
        headers={"Authorization": f"Bearer {staff}"},
        timeout=60,
    )
    campaign["robot_ids"] = [rb["id"] for w in r.json()["items"] for rb in w["robots"]]
    return campaign


# ----------------------------------------------------------------------------- growth


def trial_count(url: str) -> int:
    """Rows in ``controller_trial``."""
    from sqlalchemy import create_engine, func, select

    from service.models import ControllerTrial

    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return int(conn.scalar(select(func.count()).select_from(ControllerTrial)) or 0)
    finally:
        engine.dispose()


def _filler_rows(campaign_id: int, robot_ids: list[int], start: dict[int, int], n: int) -> Iterator[dict]:
    """``n`` trial rows spread over the filler robots, continuing each robot's indices."""
    now = datetime.now(UTC)
    for k in range(n):
        robot = robot_ids[k % len(robot_ids)]
        index = start[robot]
        start[robot] = index + 1
        yield {
            "trial_id": uuid.uuid4(),
            "robot_id": robot,
            "campaign_id": campaign_id,
            "claim_id": None,
            "index": index,
            "controller": CONTROLLER,
            "reward": (k % 997) * 0.001,
            "phase": "bo",
            "provenance_kind": "sim",
            "provenance": {"kind": "sim", "config_hash": "filler", "station": None, "operator": None},
            "metrics": {"dx": 0.0},
            "wall_s": 0.0,
            "worker": "filler",
            "notes": "",
            "created_at": now,
        }


def grow(url: str, campaign_id: int, robot_ids: list[int], start: dict[int, int], n: int) -> float:
    """Bulk-insert ``n`` trial rows into the filler campaign's robots; return the seconds it took.

    The robots' ``n_trials`` and ``best_reward_any`` are updated to match, so the database stays
    consistent (the filler robots are never claimed).
    """
    from sqlalchemy import create_engine, func, insert, select, update

    from service.models import ControllerTrial, Robot

    t0 = time.perf_counter()
    engine = create_engine(url)
    try:
        rows = _filler_rows(campaign_id, robot_ids, start, n)
        if engine.dialect.name == "postgresql":
            _copy_rows(engine, rows)
        else:
            table = ControllerTrial.metadata.tables[ControllerTrial.__tablename__]
            with engine.begin() as conn:
                batch: list[dict] = []
                for row in rows:
                    batch.append(row)
                    if len(batch) == BATCH:
                        conn.execute(insert(table), batch)
                        batch = []
                if batch:
                    conn.execute(insert(table), batch)
        with engine.begin() as conn:
            counts = conn.execute(
                select(ControllerTrial.robot_id, func.count(), func.max(ControllerTrial.reward))
                .where(ControllerTrial.campaign_id == campaign_id)
                .group_by(ControllerTrial.robot_id)
            ).all()
            for robot_id, count, best in counts:
                conn.execute(
                    update(Robot).where(Robot.id == robot_id).values(n_trials=count, best_reward_any=best)
                )
        # A database that grew over months has checkpointed its WAL and kept its statistics current;
        # settle the bulk load the same way so the next window measures the size, not the backlog.
        with engine.connect() as conn:
            if engine.dialect.name == "sqlite":
                conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
            else:
                conn.execution_options(isolation_level="AUTOCOMMIT").exec_driver_sql(
                    "VACUUM ANALYZE controller_trial"
                )
    finally:
        engine.dispose()
    return time.perf_counter() - t0


def _copy_rows(engine: Any, rows: Iterator[dict]) -> None:
    """PostgreSQL ``COPY ... FROM STDIN`` of trial rows (text format via psycopg's copy writer)."""
    cols = [
        "trial_id", "robot_id", "campaign_id", "claim_id", "index", "controller", "reward", "phase",
        "provenance_kind", "provenance", "metrics", "wall_s", "worker", "notes", "created_at",
    ]  # fmt: skip
    quoted = ", ".join(f'"{c}"' for c in cols)  # "index" is a reserved word
    sql = f"COPY controller_trial ({quoted}) FROM STDIN"
    raw = engine.raw_connection()
    try:
        with raw.cursor() as cur, cur.copy(sql) as copy:
            for row in rows:
                copy.write_row(
                    [
                        str(row["trial_id"]),
                        row["robot_id"],
                        row["campaign_id"],
                        None,
                        row["index"],
                        json.dumps(row["controller"]),
                        row["reward"],
                        row["phase"],
                        row["provenance_kind"],
                        json.dumps(row["provenance"]),
                        json.dumps(row["metrics"]),
                        row["wall_s"],
                        row["worker"],
                        row["notes"],
                        row["created_at"],
                    ]
                )
        raw.commit()
    finally:
        raw.close()


def _checkpoints(grow_to: int) -> list[int]:
    points = [0, *(p for p in (100_000,) if p < grow_to)]
    if grow_to > 0:
        points.append(grow_to)
    return points


# ----------------------------------------------------------------------------- the run


def run(
    *, db: str, clients: int, seconds: float, grow_to: int, processes: int = 1, progress: bool = True
) -> dict[str, Any]:
    """Run the benchmark and return its figures (see the module docstring)."""

    def say(msg: str) -> None:
        if progress:
            print(msg, file=sys.stderr, flush=True)

    result: dict[str, Any] = {
        "clients": clients,
        "seconds": seconds,
        "grow_to": grow_to,
        "processes": processes,
        "targets": {"posts_per_s": TARGET_POSTS_PER_S, "p99_ms": TARGET_P99_MS, "growth": TARGET_GROWTH},
    }
    with fresh_database(db) as database, tempfile.TemporaryDirectory(prefix="fabloop-bench-log-") as tmp:
        result["db"] = database.kind
        staff, workers = bench_tokens(database.url, clients)
        log_path = Path(tmp) / "server.log"
        say(f"starting fabloop serve on {database.kind} ...")
        with server_process(database.url, log_path, processes, env=NO_LIMITS_ENV) as (base, pid):

            def measured_window(fn: Callable[[float], Window]) -> dict[str, Any]:
                """A window's summary plus the server's CPU milliseconds per acknowledged request (the
                load-independent cost: 1000 / it is what one core could serve)."""
                c0 = cpu_seconds(pid)
                w = fn(seconds).summary()
                c1 = cpu_seconds(pid)
                if c0 is not None and c1 is not None and w["count"]:
                    w["server_cpu_ms_per_op"] = round((c1 - c0) * 1000 / w["count"], 2)
                return w

            measured = _create_campaign(base, staff, "bench", capacity=64)
            filler = _create_campaign(base, staff, "bench-filler", capacity=FILLER_ROBOTS)
            load = Load(base, workers, measured["id"])
            try:
                load.posts(min(1.0, seconds))  # warm-up: connections, caches, claims
                say(f"posts: {clients} clients x {seconds:g} s ...")
                result["posts"] = measured_window(load.posts)
                say(f"claims: {clients} clients x {seconds:g} s ...")
                result["claims"] = measured_window(load.claims)
                growth = []
                start = {r: 0 for r in filler["robot_ids"]}
                for point in _checkpoints(grow_to):
                    have = trial_count(database.url)
                    insert_s = 0.0
                    if point > have:
                        say(f"growing the trial table from {have:,} to {point:,} rows ...")
                        insert_s = grow(database.url, filler["id"], filler["robot_ids"], start, point - have)
                    rows = trial_count(database.url)
                    say(f"posts at {rows:,} trials ...")
                    w = measured_window(load.posts)
                    growth.append({"trials": rows, "insert_s": round(insert_s, 1), **w})
                result["growth"] = growth
            finally:
                load.close()
        server_log = _tail(log_path, 4000)
        if "Traceback" in server_log:
            result["server_log_tail"] = server_log
    _judge(result)
    return result


def _judge(result: dict[str, Any]) -> None:
    posts = result["posts"]
    growth = result.get("growth") or []
    verdict = {
        "posts_per_s": posts["per_s"] >= TARGET_POSTS_PER_S,
        "p99_ms": posts["p99_ms"] <= TARGET_P99_MS,
    }
    if len(growth) >= 2 and growth[0]["p50_ms"] > 0:
        ratio_p50 = growth[-1]["p50_ms"] / growth[0]["p50_ms"]
        ratio_p99 = growth[-1]["p99_ms"] / growth[0]["p99_ms"] if growth[0]["p99_ms"] > 0 else math.nan
        result["growth_ratio_p50"] = round(ratio_p50, 2)
        result["growth_ratio_p99"] = round(ratio_p99, 2)
        verdict["growth"] = ratio_p50 <= TARGET_GROWTH
    errors = sum(posts["errors"].values()) + sum(result["claims"]["errors"].values())
    errors += sum(sum(g["errors"].values()) for g in growth)
    result["errors"] = errors
    result["met"] = verdict
    if errors:
        result["error"] = f"{errors} requests were not acknowledged"


def _print_report(r: dict[str, Any]) -> None:
    def line(name: str, s: dict[str, Any]) -> str:
        cpu = s.get("server_cpu_ms_per_op")
        return (
            f"  {name:<24} {s['count']:>8,}  {s['per_s']:>8.1f}/s  p50 {s['p50_ms']:>7.2f} ms  "
            f"p99 {s['p99_ms']:>7.2f} ms  server CPU {cpu if cpu is not None else '?'} ms/op  "
            f"errors {sum(s['errors'].values())}"
        )

    print(
        f"fabloop bench service — {r['db']}, {r['processes']} server process(es), {r['clients']} clients, "
        f"{r['seconds']:g} s windows"
    )
    print(line("trial posts", r["posts"]))
    print(line("claims (+release)", r["claims"]))
    for g in r.get("growth", []):
        extra = f" (inserted in {g['insert_s']:.1f} s)" if g["insert_s"] else ""
        print(line(f"posts @ {g['trials']:,} trials", g) + extra)
    met = r["met"]
    print(
        f"targets: posts/s >= {TARGET_POSTS_PER_S:g}: {'met' if met['posts_per_s'] else 'MISSED'}; "
        f"p99 <= {TARGET_P99_MS:g} ms: {'met' if met['p99_ms'] else 'MISSED'}"
        + (
            f"; growth p50 {r['growth_ratio_p50']:.2f}x (p99 {r['growth_ratio_p99']:.2f}x) <= {TARGET_GROWTH:g}x: "
            f"{'met' if met['growth'] else 'MISSED'}"
            if "growth" in met
            else ""
        )
    )
    if r.get("error"):
        print(f"ERROR: {r['error']}")
