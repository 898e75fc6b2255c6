"""Chaos (R2 + R5 + R6 + R8 at once): a campaign on 2 replicas and 6 workers survives kill -9 and a DB restart.

PostgreSQL, 2 ``fabloop serve`` replicas (each with its reaper), 6 ``fabloop worker`` processes
(round-robin over the replicas), one auto-fabricated contextual campaign of 6 wafers × 5 robots × 10
trials with short episodes. While it runs: at least 10 random ``kill -9`` of workers (each restarted
under a new name), at least 2 ``kill -9`` of a replica (restarted on its port), one PostgreSQL restart
(``pg_ctlcluster ... restart -m fast``). At the end, from the workers' logs (the client-side ledger of
acknowledged trials) and the database:

* 0 acknowledged trials lost, 0 stored twice, 0 stored that no worker posted, 0 repeated robot indices;
* 0 robots held by two workers: no two claims of a robot have overlapping valid-lease intervals;
* every lease orphaned by a worker kill reclaimed within L + S + 1 s of the kill (p50 and max printed);
* the campaign complete, every robot tuned to its 10 trials.

The PostgreSQL restart disturbs anyone else using the local server at that moment, so it is done once,
quickly, and only after every pending orphan was reclaimed (an outage stalls every reaper, which is
R6's subject, not R2's bound).
"""

from __future__ import annotations

import os
import random
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from cluster import Cluster, lease_intervals, overlapping_leases, percentile
from harness import Ledger, WorkerProc, as_epoch_s, wait_for

pytestmark = [pytest.mark.db, pytest.mark.slow, pytest.mark.serial, pytest.mark.timeout(360)]

LEASE_S = 2.0
REAPER_S = 0.5
BOUND_S = LEASE_S + REAPER_S + 1.0
N_WORKERS = 6
WAFERS, K, TRIALS = 6, 5, 10
SIM_STEPS = int(os.environ.get("FABLOOP_CHAOS_SIM_STEPS", "120"))
WORKER_KILLS, SERVER_KILLS = 12, 2
#: Fraction of the campaign's trials over which the faults are spread.
FAULT_SPAN = 0.4
SEED = int(os.environ.get("FABLOOP_CHAOS_SEED", "20190520"))


def _pg_restart() -> tuple[float, float]:
    """Restart the local PostgreSQL cluster with ``-m fast``; returns (start, end) wall-clock times."""
    versions = sorted(os.listdir("/etc/postgresql"))
    assert versions, "no PostgreSQL cluster under /etc/postgresql"
    started = time.time()
    subprocess.run(
        ["pg_ctlcluster", "--skip-systemctl-redirect", versions[-1], "main", "restart", "-m", "fast"],
        check=True,
        timeout=60,
        capture_output=True,
    )
    return started, time.time()


@dataclass
class Chaos:
    """The fault schedule's bookkeeping."""

    cluster: Cluster
    rng: random.Random
    slots: list[WorkerProc] = field(default_factory=list)
    generation: list[int] = field(default_factory=list)
    #: claim id -> kill time of the worker that held it.
    orphans: dict[int, float] = field(default_factory=dict)
    worker_kills: int = 0
    server_kills: int = 0
    server_downtime_s: list[float] = field(default_factory=list)
    pg_restart: tuple[float, float] | None = None
    pg_first_ok_s: float | None = None

    def start_slot(self, i: int) -> WorkerProc:
        gen = self.generation[i] = self.generation[i] + 1
        w = self.cluster.start_worker_on(i % 2, f"w{i}g{gen}", sim_steps=SIM_STEPS, idle_s=0.3)
        self.slots[i] = w
        return w

    def active_claims_of(self, name: str) -> list[int]:
        rows = self.cluster.sql("SELECT id FROM claim WHERE status = 'active' AND worker = :w", w=name)
        return [int(r["id"]) for r in rows]

    def kill_worker(self) -> None:
        holders = [
            i for i, w in enumerate(self.slots) if self.active_claims_of(w.argv[w.argv.index("--name") + 1])
        ]
        i = self.rng.choice(holders or list(range(len(self.slots))))
        w = self.slots[i]
        name = w.argv[w.argv.index("--name") + 1]
        killed = w.kill()
        self.worker_kills += 1
        # The DB is the truth: whatever this worker held at its death is orphaned.
        for claim_id in self.active_claims_of(name):
            self.orphans[claim_id] = killed
        time.sleep(self.rng.uniform(0.2, 1.5))
        self.start_slot(i)

    def kill_server(self) -> None:
        replica = self.rng.randrange(len(self.cluster.servers))
        killed, healthy = self.cluster.restart_server(
            self.cluster.servers[replica], down_s=self.rng.uniform(0.0, 1.0)
        )
        self.server_kills += 1
        self.server_downtime_s.append(healthy - killed)

    def restart_database(self) -> None:
        # Let every orphan so far be reclaimed first, so the outage does not stall a measured reclaim.
        wait_for(
            lambda: not self.pending_orphans(), timeout_s=30, interval_s=0.2, what="pending orphans reaped"
        )
        self.pg_restart = _pg_restart()
        end = self.pg_restart[1]

        def both_healthy() -> bool:
            return all(
                httpx.get(s.url + "/health", timeout=2.0).status_code == 200 for s in self.cluster.servers
            )

        wait_for(both_healthy, timeout_s=30, interval_s=0.1, what="replicas healthy after the DB restart")
        self.pg_first_ok_s = time.time() - end

    def pending_orphans(self) -> list[int]:
        if not self.orphans:
            return []
        rows = self.cluster.sql("SELECT id FROM claim WHERE status = 'active'")
        active = {int(r["id"]) for r in rows}
        return [c for c in self.orphans if c in active]


def test_campaign_survives_worker_server_and_database_kills(tmp_path: Path) -> None:
    t0 = time.monotonic()
    with Cluster(tmp_path, replicas=2, backend="postgresql", reaper_interval_s=REAPER_S) as cluster:
        campaign = cluster.create_campaign(
            name="chaos",
            strategy="hpc-bbo-contextual",
            wafer_capacity=K,
            wafer_budget=WAFERS,
            trials_per_robot=TRIALS,
            n_init_controllers=3,
            lease_s=LEASE_S,
            max_attempts=50,
            seed=SEED % 1000,
        )
        cid = campaign["id"]
        chaos = Chaos(cluster, random.Random(SEED), slots=[None] * N_WORKERS, generation=[0] * N_WORKERS)  # type: ignore[list-item]
        for i in range(N_WORKERS):
            chaos.start_slot(i)

        plan = ["worker"] * WORKER_KILLS + ["server"] * SERVER_KILLS
        chaos.rng.shuffle(plan)
        plan.insert(len(plan) // 2, "database")
        # Faults are paced by the campaign's progress, not the clock, so they spread over the run on a fast
        # machine as on a slow one: fault j waits for FAULT_SPAN * j / n of the trials (no wait when behind).
        # The faults themselves take ~40 s (restarts, health waits), so the span is short and the campaign
        # long: with 3 wafers and a 75 % span a quiet machine finished first; with 5 wafers and 50 % the
        # faults ended at trial 198 of 250.
        total = WAFERS * K * TRIALS
        wait_for(lambda: cluster.campaign(cid)["counts"]["trials"] >= 3, timeout_s=90, what="first trials")
        faults_started = time.monotonic()
        for j, action in enumerate(plan):
            threshold = int(FAULT_SPAN * total * j / len(plan))
            wait_for(
                lambda t=threshold: (
                    (c := cluster.campaign(cid))["status"] != "active" or c["counts"]["trials"] >= t
                ),
                timeout_s=120,
                what=f"{threshold} trials",
            )
            assert cluster.campaign(cid)["status"] == "active", (
                f"the campaign finished before the faults did ({len(plan) - j} pending)"
            )
            {"worker": chaos.kill_worker, "server": chaos.kill_server, "database": chaos.restart_database}[
                action
            ]()
        faults_s = time.monotonic() - faults_started
        trials_after_faults = cluster.campaign(cid)["counts"]["trials"]

        final = cluster.wait_campaign_complete(cid, timeout_s=240)
        run_s = time.monotonic() - t0
        for w in cluster.workers:
            if w.alive():
                w.stop(timeout_s=15)

        # -- the ledger: acknowledged trials vs stored rows ----------------------------------------------
        rows = cluster.trial_rows(cid)
        report = Ledger(cluster.workers).check(rows)
        # -- claim history: one valid lease per robot at any instant -----------------------------------------
        overlaps = overlapping_leases(lease_intervals(cluster))
        # -- reclaim latency of leases orphaned by a worker kill ------------------------------------------
        claims = {int(r["id"]): r for r in cluster.claim_rows()}
        latencies = []
        not_reaped = []
        for claim_id, killed in chaos.orphans.items():
            row = claims[claim_id]
            if row["status"] != "expired" or row["ended_at"] is None:
                not_reaped.append((claim_id, row["status"]))
                continue
            latencies.append(as_epoch_s(row["ended_at"]) - killed)
        expired_total = sum(r["status"] == "expired" for r in claims.values())
        robots = [r for w in cluster.wafers(cid) for r in w["robots"]]

        print(
            f"\nchaos: {WAFERS} wafers x {K} robots x {TRIALS} trials ({SIM_STEPS}-step episodes), "
            f"{N_WORKERS} workers on 2 replicas, L={LEASE_S:g} s, S={REAPER_S:g} s, seed {SEED}"
        )
        print(
            f"chaos: faults {chaos.worker_kills} worker kill -9, {chaos.server_kills} replica kill -9 "
            f"(down {', '.join(f'{d:.1f}' for d in chaos.server_downtime_s)} s), 1 PostgreSQL restart -m fast "
            f"({chaos.pg_restart[1] - chaos.pg_restart[0]:.1f} s; both replicas healthy {chaos.pg_first_ok_s:.1f} s "
            f"after)"
            if chaos.pg_restart
            else "chaos: no PostgreSQL restart"
        )
        print(f"chaos: ledger {report.summary()}; lease overlaps {len(overlaps)}")
        print(
            f"chaos: orphaned leases {len(chaos.orphans)}, reclaimed {len(latencies)}, reclaim after kill "
            f"p50 {percentile(latencies, 0.5):.2f} s, max {max(latencies, default=float('nan')):.2f} s "
            f"(bound L+S+1 = {BOUND_S:g} s); claims {len(claims)}, expired {expired_total}"
        )
        print(
            f"chaos: campaign {final['status']} with {final['counts']['trials']} trials; faults over "
            f"{faults_s:.0f} s (done at trial {trials_after_faults} of {total}); whole test {run_s:.0f} s"
        )

        assert chaos.worker_kills >= 10 and chaos.server_kills >= 2 and chaos.pg_restart is not None
        assert report.ok, report
        assert report.acked >= WAFERS * K * TRIALS * 0.9
        assert overlaps == [], overlaps
        assert len(chaos.orphans) >= 5, "too few kills landed on a claim holder to measure reclaims"
        assert not_reaped == [], not_reaped
        assert max(latencies) <= BOUND_S, sorted(latencies)[-5:]
        assert final["status"] == "complete"
        assert all(r["status"] == "done" and r["n_trials"] == TRIALS for r in robots), robots
        assert len(rows) == WAFERS * K * TRIALS
        assert chaos.pg_first_ok_s is not None and chaos.pg_first_ok_s <= 5.0
