"""Several server replicas on one database, built on :mod:`harness` (``tests/harness.py``).

:class:`Cluster` is a :class:`harness.Deployment` with ``replicas`` server processes on one fresh
PostgreSQL database (each running its own reaper), workers pinned to a replica (round-robin), a staff
client that fails over between replicas, and the claim-history checks of docs/reliability.md §4: no two
overlapping active lease intervals on a robot, and the reclaim latency of every orphaned lease.
"""

from __future__ import annotations

import itertools
import json
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
from harness import Deployment, ServerProc, WorkerProc, as_epoch_s


class Cluster(Deployment):
    """``replicas`` servers (same database, same settings) and workers spread over them.

    Args:
        workdir: Directory of the logs.
        replicas: Number of server processes.
        backend: ``"postgresql"`` (the point of replicas) or ``"sqlite"``.
        reaper_interval_s: Reaper period S of every replica.
        server_env: Extra ``FABLOOP_*`` settings of every replica.
    """

    sql_retry_s = 20.0  # the chaos test restarts the database under the checks

    def __init__(
        self,
        workdir: Path,
        *,
        replicas: int = 2,
        backend: str = "postgresql",
        reaper_interval_s: float = 0.5,
        server_env: dict[str, str] | None = None,
    ) -> None:
        super().__init__(workdir, backend=backend, reaper_interval_s=reaper_interval_s, server_env=server_env)
        self.n_replicas = replicas
        self.servers: list[ServerProc] = []

    def setup(self) -> None:
        """Database, tokens and replica 0 (the harness), then the other replicas on their own ports."""
        super().setup()
        assert self.server is not None
        env = self.server.env
        self.servers = [self.server] + [
            self.start_server(f"server{i}.log", env=env) for i in range(1, self.n_replicas)
        ]

    # -- processes -----------------------------------------------------------------------------------

    def start_worker_on(
        self, replica: int, name: str, *args: str, sim_steps: int = 20, **kw: Any
    ) -> WorkerProc:
        """Start ``fabloop worker`` against replica ``replica`` (:meth:`harness.Deployment.start_worker`)."""
        return self.start_worker(name, *args, sim_steps=sim_steps, server=self.servers[replica], **kw)

    # -- the API through any live replica -----------------------------------------------------------------

    def api(self, method: str, path: str, **kw: Any) -> Any:
        """A staff request to the first replica that answers (failover while one is down)."""
        last: Exception | None = None
        for _ in range(3):
            for server in self.servers:
                try:
                    r = httpx.request(
                        method,
                        server.url + "/api/v1" + path,
                        timeout=10.0,
                        headers={"Authorization": f"Bearer {self.tokens['staff']}"},
                        **kw,
                    )
                except httpx.HTTPError as exc:
                    last = exc
                    continue
                if r.status_code >= 500:
                    last = RuntimeError(f"{method} {path}: {r.status_code} {r.text[:200]}")
                    continue
                r.raise_for_status()
                return r.json() if r.content else None
            time.sleep(0.5)
        raise RuntimeError(f"no replica answered {method} {path}: {last!r}")

    def worker_client(self, replica: int) -> httpx.Client:
        """An HTTP client with the worker token, on one replica.

        No keep-alive: the tests pause longer than uvicorn's 5 s keep-alive between bursts, and reusing a
        connection the server is closing at that instant fails with "Server disconnected" (a claim is not
        safe to resend blindly, so the tests avoid the race rather than retry).
        """
        return httpx.Client(
            base_url=self.servers[replica].url + "/api/v1",
            timeout=30.0,
            limits=httpx.Limits(max_keepalive_connections=0),
            headers={"Authorization": f"Bearer {self.tokens['worker']}"},
        )

    # -- the database, read directly --------------------------------------------------------------------

    def events(self, kind: str, campaign_id: int | None = None) -> list[dict[str, Any]]:
        """Audit-log rows of one kind, with ``data`` parsed."""
        where = "" if campaign_id is None else " AND campaign_id = :c"
        rows = self.sql(
            f"SELECT id, campaign_id, at, wafer_id, robot_id, actor, data FROM event "
            f"WHERE kind = :k{where} ORDER BY id",
            k=kind,
            c=campaign_id,
        )
        for r in rows:
            if isinstance(r["data"], str):
                r["data"] = json.loads(r["data"])
        return rows


# ------------------------------------------------------------------------------------------------ claims


@dataclass(frozen=True)
class LeaseInterval:
    """When a claim held a valid lease: from ``claimed_at`` to the earliest of its end and its expiry."""

    claim_id: int
    robot_id: int
    start: float
    end: float


def lease_intervals(cluster: Cluster) -> list[LeaseInterval]:
    """Every claim's active-lease interval, from the DB (an expired claim ends at its lease expiry)."""
    rows = cluster.sql(
        "SELECT id, robot_id, claimed_at, ended_at, lease_expires_at, status FROM claim ORDER BY id"
    )
    out = []
    now = time.time()
    for r in rows:
        start = as_epoch_s(r["claimed_at"])
        ends = [as_epoch_s(r["lease_expires_at"])]
        if r["ended_at"] is not None:
            ends.append(as_epoch_s(r["ended_at"]))
        end = min(ends) if r["status"] != "active" else min(now, ends[0])
        out.append(LeaseInterval(int(r["id"]), int(r["robot_id"]), start, end))
    return out


def overlapping_leases(intervals: list[LeaseInterval]) -> list[tuple[int, int]]:
    """Pairs of claims of the same robot whose valid-lease intervals overlap (must be empty)."""
    by_robot: dict[int, list[LeaseInterval]] = {}
    for iv in intervals:
        by_robot.setdefault(iv.robot_id, []).append(iv)
    bad = []
    for ivs in by_robot.values():
        ivs.sort(key=lambda iv: iv.start)
        for a, b in itertools.pairwise(ivs):
            if b.start < a.end - 1e-6:
                bad.append((a.claim_id, b.claim_id))
    return bad


def reclaim_latencies(cluster: Cluster, orphaned_claims: set[int] | None = None) -> dict[int, float]:
    """For each expired claim (or those in ``orphaned_claims``): seconds from the lease's expiry to the reap.

    The reap time is the claim's ``ended_at`` (set by the reaper's conditional UPDATE).
    """
    rows = cluster.sql("SELECT id, lease_expires_at, ended_at, status FROM claim WHERE status = 'expired'")
    out = {}
    for r in rows:
        if orphaned_claims is not None and int(r["id"]) not in orphaned_claims:
            continue
        out[int(r["id"])] = as_epoch_s(r["ended_at"]) - as_epoch_s(r["lease_expires_at"])
    return out


def percentile(values: list[float], q: float) -> float:
    """The ``q``-quantile (0..1) by linear interpolation (``nan`` for no values)."""
    if not values:
        return float("nan")
    xs = sorted(values)
    pos = q * (len(xs) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def trial_body(grant: dict[str, Any], index: int, reward: float) -> dict[str, Any]:
    """A valid trial report for a claim grant (controller at the middle of its space)."""
    controller = [(p["low"] + p["high"]) / 2 for p in grant["campaign"]["controller_space"]]
    return {
        "epoch": grant["epoch"],
        "trial_id": str(uuid.uuid4()),
        "index": index,
        "controller": controller,
        "reward": reward,
        "phase": "bo",
        "provenance": {"kind": "sim", "config_hash": "replica-test"},
        "metrics": {},
        "wall_s": 0.0,
    }
