"""R8: two real ``fabloop serve`` processes on one fresh PostgreSQL database serve one campaign correctly.

* A wafer is proposed once: the last robots of each wafer are completed at the same instant on both
  replicas (a thread barrier), so both try to complete the wafer and plan the next one.
* Each expired lease is reaped once: leases lapse while the reapers of both replicas run every 0.2 s.

The only thing the replicas share is the database, so whatever keeps these exact is a database lock.
"""

from __future__ import annotations

import threading
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from cluster import Cluster, trial_body
from harness import wait_for

pytestmark = [pytest.mark.db, pytest.mark.slow, pytest.mark.timeout(240)]

K = 6
ROUNDS = 4


@pytest.fixture
def cluster(tmp_path: Path) -> Any:
    with Cluster(tmp_path, replicas=2, backend="postgresql", reaper_interval_s=0.2) as c:
        yield c


def _claim(client: Any, campaign_id: int) -> dict[str, Any]:
    r = client.post(
        "/claims", json={"campaign_id": campaign_id, "worker_name": f"fake-{threading.get_ident()}"}
    )
    assert r.status_code == 201, r.text
    return r.json()


def _claim_all(clients: list[Any], campaign_id: int, n: int) -> list[dict[str, Any]]:
    """``n`` claims from 8 threads spread over the replicas (fast enough to finish within one lease)."""
    grants: list[dict[str, Any]] = []
    lock = threading.Lock()

    def run(i: int) -> None:
        for _ in range(n // 8):
            g = _claim(clients[i % 2], campaign_id)
            with lock:
                grants.append(g)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(grants) == n
    return grants


def test_a_wafer_is_proposed_once_when_both_replicas_complete_its_last_robots(cluster: Cluster) -> None:
    campaign = cluster.create_campaign(
        wafer_capacity=K,
        wafer_budget=ROUNDS,
        trials_per_robot=1,
        n_init_controllers=1,
        lease_s=120.0,
        strategy="hpc-bbo",
    )
    cid = campaign["id"]
    clients = [cluster.worker_client(i) for i in range(2)]
    try:
        for round_ in range(ROUNDS):
            wafer = wait_for(
                lambda r=round_: next(
                    (w for w in cluster.wafers(cid) if w["index"] == r and w["status"] == "fabricated"), None
                ),
                timeout_s=60,
                what=f"wafer {round_} to be fabricated",
            )
            assert len(wafer["robots"]) == K
            grants = [_claim(clients[i % 2], cid) for i in range(K)]
            assert sorted(g["robot"]["id"] for g in grants) == sorted(r["id"] for r in wafer["robots"])
            for i, g in enumerate(grants):
                r = clients[i % 2].post(
                    f"/claims/{g['claim_id']}/trials", json=trial_body(g, 0, float(i + round_))
                )
                assert r.status_code == 201, r.text
            barrier = threading.Barrier(K)
            statuses: list[int] = [0] * K

            def complete(
                i: int,
                g: list[dict[str, Any]] = grants,
                b: threading.Barrier = barrier,
                out: list[int] = statuses,
            ) -> None:
                b.wait(timeout=30)
                r = clients[i % 2].post(f"/claims/{g[i]['claim_id']}/complete", json={"epoch": g[i]["epoch"]})
                out[i] = r.status_code

            threads = [threading.Thread(target=complete, args=(i,)) for i in range(K)]
            for t in threads:
                t.start()
            for t in threads:
                t.join(60)
            assert statuses == [200] * K, statuses
        final = cluster.wait_campaign_complete(cid, timeout_s=60)
    finally:
        for c in clients:
            c.close()

    wafers = cluster.wafers(cid)
    assert final["status"] == "complete"
    assert [w["index"] for w in wafers] == list(range(ROUNDS))
    assert all(len(w["robots"]) == K for w in wafers)
    proposed = Counter(e["data"].get("index") for e in cluster.events("wafer_proposed", cid))
    completed = Counter(e["wafer_id"] for e in cluster.events("wafer_completed", cid))
    assert proposed == {i: 1 for i in range(ROUNDS)}, proposed
    assert sorted(completed.values()) == [1] * ROUNDS, completed
    assert len(cluster.events("campaign_completed", cid)) == 1
    rows = cluster.sql(
        "SELECT campaign_id, index, count(*) AS n FROM wafer GROUP BY campaign_id, index HAVING count(*) > 1"
    )
    assert rows == []
    # Both replicas really served the completions.
    for server in cluster.servers:
        assert server.alive()


def test_each_expired_lease_is_reaped_once_with_both_reapers_running(cluster: Cluster) -> None:
    n_robots = 16
    campaign = cluster.create_campaign(
        wafer_capacity=n_robots,
        wafer_budget=1,
        trials_per_robot=2,
        n_init_controllers=1,
        lease_s=4.0,
        max_attempts=3,
        strategy="hpc-bbo",
    )
    cid = campaign["id"]
    clients = [cluster.worker_client(i) for i in range(2)]
    try:
        for attempt in range(1, 4):
            wait_for(
                lambda: all(r["status"] == "ready" for w in cluster.wafers(cid) for r in w["robots"]),
                timeout_s=30,
                what=f"every robot ready for attempt {attempt}",
            )
            grants = _claim_all(clients, cid, n_robots)
            assert len({g["robot"]["id"] for g in grants}) == n_robots
            assert {g["epoch"] for g in grants} == {attempt}
            # Nobody heartbeats: every lease lapses after 4 s and both reapers race for it.
            target = "ready" if attempt < 3 else "needs_attention"
            wait_for(
                lambda t=target: all(r["status"] == t for w in cluster.wafers(cid) for r in w["robots"]),
                timeout_s=30,
                what=f"every robot {target} after attempt {attempt}",
            )
            # A late heartbeat of a reaped claim is refused.
            r = clients[0].post(
                f"/claims/{grants[0]['claim_id']}/heartbeat", json={"epoch": grants[0]["epoch"]}
            )
            assert r.status_code == 409, r.text
    finally:
        for c in clients:
            c.close()

    claims = cluster.claim_rows()
    assert len(claims) == 3 * n_robots
    assert {c["status"] for c in claims} == {"expired"}
    expired = Counter(int(e["data"]["claim_id"]) for e in cluster.events("claim_expired", cid))
    assert len(expired) == len(claims)
    assert set(expired.values()) == {1}, {k: v for k, v in expired.items() if v != 1}
    robots = [r for w in cluster.wafers(cid) for r in w["robots"]]
    assert {r["attempts"] for r in robots} == {3}
    assert {r["status"] for r in robots} == {"needs_attention"}
    # The wafer completed once (every robot terminal), and so did the campaign.
    assert len(cluster.events("wafer_completed", cid)) == 1
    assert cluster.campaign(cid)["status"] == "complete"
