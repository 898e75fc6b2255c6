"""A physical campaign end to end (issue 12's acceptance): real ``fabloop serve``, ``fabloop worker`` and
staff ``fabloop`` CLI processes, an operator's terminal driven through a pseudo-terminal.

The story, as a lab would live it: staff order wafer 0 and record its fabrication by mistake as all
defective (the wafer completes and wafer 1 is proposed without it), then amend the record (wafer 0
reopens, the early proposal is withdrawn). A simulation worker runs throughout and gets nothing, and a
simulated trial posted on a physical robot is refused. An operator tunes at a stand while a failing
driver costs its robot exactly ``max_failures`` claims and leaves it ``needs_attention``. Staff mark the
operator's robot broken mid-test (its trial kept), which completes wafer 0 and has wafer 2 proposed
without the robot waiting for attention; staff return that robot to service (the proposal is withdrawn),
the operator tunes it, the next wafer is ordered and a good driver tunes it, and the campaign completes
with the operator's robot as the best.

Every wait is for a state or a text (bounded); nothing sleeps for a fixed time.
"""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import httpx
import pytest
from harness import STAND_DRIVER as DRIVER
from harness import Deployment, wait_for
from terminal import Terminal

from fabloop.local import fabloop_executable

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

NAME = "stand-e2e"
LEASE_S = 3.0
PROMPT = "Forward distance along the heading, m:"


def _cli(d: Deployment, *args: str) -> str:
    """Run a staff ``fabloop`` command against the deployment; return its output (it must succeed)."""
    assert d.server is not None
    env = os.environ | {"FABLOOP_SERVER": d.server.url, "FABLOOP_TOKEN": d.tokens["staff"]}
    done = subprocess.run(
        [fabloop_executable(), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        stdin=subprocess.DEVNULL,
        check=False,
    )
    assert done.returncode == 0, (
        f"fabloop {' '.join(args)} exited {done.returncode}:\n{done.stdout}{done.stderr}"
    )
    return done.stdout


def _robot(d: Deployment, campaign_id: int, index: int, slot: int) -> dict[str, Any]:
    wafer = next(w for w in d.wafers(campaign_id) if w["index"] == index)
    return next(r for r in wafer["robots"] if r["slot"] == slot)


def _events(d: Deployment, kind: str) -> list[dict[str, Any]]:
    return d.sql("SELECT actor, data FROM event WHERE kind = :kind ORDER BY id", kind=kind)


def _enter_trial(t: Terminal, forward: str) -> None:
    """Type a measurement (no drift), confirm it, and send it."""
    t.expect(PROMPT)
    t.type(forward)
    t.expect("Sideways drift")
    t.type("")
    t.expect("Record this?")
    t.type("")
    t.expect("NOT sent yet")
    t.type("")
    t.expect("sent: trial")


def test_a_physical_campaign_end_to_end(tmp_path: Path) -> None:
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    terminal = Terminal()
    with Deployment(tmp_path, reaper_interval_s=0.5) as d:
        campaign = d.create_campaign(
            name=NAME,
            auto_fabricate=False,
            wafer_capacity=3,
            wafer_budget=2,
            trials_per_robot=2,
            n_init_controllers=1,
            evaluators=["manual", "command"],
            max_failures=2,
            lease_s=LEASE_S,
        )
        cid = campaign["id"]
        sim = d.start_worker("sim")  # runs throughout; the campaign admits no simulation

        # -- fabrication, a mistake and its correction ------------------------------------------------
        _cli(d, "wafer", "order", NAME, "0", "--notes", "fab run 17")
        _cli(d, "wafer", "fabricated", NAME, "0", "--defective", "0,1,2", "--yes")  # all, by mistake
        wait_for(lambda: len(d.wafers(cid)) == 2, timeout_s=30, what="wafer 1 proposed without wafer 0")
        _cli(d, "wafer", "amend", NAME, "0", "--defective", "2", "--reason", "only slot 2 is cracked")
        assert [w["status"] for w in d.wafers(cid)] == ["fabricated", "cancelled"]

        # -- a simulated trial on a physical robot is refused, nothing written ------------------------
        assert d.server is not None
        worker_http = httpx.Client(
            base_url=d.server.url, headers={"Authorization": f"Bearer {d.tokens['worker']}"}, timeout=10
        )
        with worker_http:
            r = worker_http.post("/api/v1/claims", json={"worker_name": "probe", "evaluator": "sim"})
            assert r.status_code == 204, r.text
            r = worker_http.post("/api/v1/claims", json={"worker_name": "probe", "evaluator": "command"})
            grant = r.json()
            sim_trial = {
                "epoch": grant["epoch"],
                "trial_id": str(uuid.uuid4()),
                "index": 0,
                "controller": [(p["low"] + p["high"]) / 2 for p in grant["campaign"]["controller_space"]],
                "reward": 9.0,
                "phase": "init",
                "provenance": {"kind": "sim", "config_hash": "x"},
            }
            r = worker_http.post(f"/api/v1/claims/{grant['claim_id']}/trials", json=sim_trial)
            assert r.status_code == 409 and r.json()["code"] == "evaluator_not_admitted", r.text
            release = {"epoch": grant["epoch"], "reason": "probe done"}
            assert (
                worker_http.post(f"/api/v1/claims/{grant['claim_id']}/release", json=release).status_code
                == 200
            )
        assert not d.trial_rows(cid)

        # -- the operator takes slot 0 and posts one trial ---------------------------------------------
        operator = d.start_worker(
            "stand-1",
            "--evaluator",
            "manual",
            "--station",
            "stand-1",
            "--operator",
            "ana",
            "--campaign",
            str(cid),
            stdin=terminal.slave,
            stdout_fd=terminal.slave,
        )
        terminal.expect(f"{NAME} · wafer 0 · slot 0: trial 1 of 2")
        shown = terminal.expect(PROMPT)
        assert (
            "cpg_freq" in shown
            and "rad/s" in shown
            and "m of stroke" in shown
            and "Run the gait for" in shown
        )
        terminal.type("0.3")
        terminal.expect("Sideways drift")
        terminal.type("")
        terminal.expect("Record this?")
        terminal.type("")
        terminal.expect("NOT sent yet")
        terminal.type("")
        terminal.expect("sent: trial 1 of 2")
        terminal.expect(f"{NAME} · wafer 0 · slot 0: trial 2 of 2")
        terminal.expect(PROMPT)  # the operator is at the stand; slot 0 stays claimed

        # -- a failing driver: slot 1 costs exactly max_failures claims, then needs attention ---------
        bad = d.start_worker(
            "stand-3",
            "--evaluator",
            "command",
            "--command",
            f"{sys.executable} {driver} fail",
            "--campaign",
            str(cid),
        )
        wait_for(
            lambda: _robot(d, cid, 0, 1)["status"] == "needs_attention",
            timeout_s=60,
            what="slot 1 to need attention",
        )
        bad.stop(timeout_s=30)
        slot1 = _robot(d, cid, 0, 1)
        assert slot1["failures"] == 2 and slot1["n_trials"] == 0
        assert [c["worker"] for c in d.claim_rows(slot1["id"])] == ["stand-3", "stand-3"]  # no spinning

        # -- staff: slot 0 breaks mid-test (its trial kept); slot 1 returns to service -----------------
        _cli(d, "robot", "broken", NAME, "0", "0", "--reason", "front-left leg snapped")
        slot0 = _robot(d, cid, 0, 0)
        assert slot0["status"] == "failed" and slot0["n_trials"] == 1
        terminal.expect("waiting for a robot")  # the operator's lease ended; nothing else is ready
        # slot 1 was all wafer 0 waited for: the wafer completed and wafer 2 is proposed without it ...
        wait_for(lambda: len(d.wafers(cid)) == 3, timeout_s=30, what="wafer 2 proposed without slot 1")
        _cli(d, "robot", "return", NAME, "0", "1", "--reason", "stand 3 driver fixed")
        # ... until staff return slot 1 to service: the early proposal is withdrawn
        assert [w["status"] for w in d.wafers(cid)] == ["testing", "cancelled", "cancelled"]
        terminal.expect(f"{NAME} · wafer 0 · slot 1: trial 1 of 2")
        _enter_trial(terminal, "1.0")
        terminal.expect(f"{NAME} · wafer 0 · slot 1: trial 2 of 2")
        _enter_trial(terminal, "2.5")
        wait_for(lambda: len(d.wafers(cid)) == 4, timeout_s=30, what="the next wafer proposed")
        operator.stop(timeout_s=30)

        # -- the next wafer (index 3: indices 1 and 2 were withdrawn) by a good driver ----------------
        assert [w["status"] for w in d.wafers(cid)] == ["complete", "cancelled", "cancelled", "proposed"]
        _cli(d, "wafer", "order", NAME, "3")
        _cli(d, "wafer", "fabricated", NAME, "3", "--defective", "1,2")
        good = d.start_worker(
            "stand-2",
            "--evaluator",
            "command",
            "--command",
            f"{sys.executable} {driver} ok",
            "--campaign",
            str(cid),
        )
        done = d.wait_campaign_complete(cid, timeout_s=90)
        good.stop(timeout_s=30)
        sim.stop(timeout_s=30)

        # -- the outcome ------------------------------------------------------------------------------
        best = done["best"]
        assert best["robot_id"] == slot1["id"] and best["reward"] == pytest.approx(2.5)
        shown = _cli(d, "campaign", "show", NAME)
        assert "best robot: wafer 0 slot 1" in shown
        assert [c for c in d.claim_rows() if c["worker"] == "sim"] == []  # the sim worker got nothing
        trials = d.sql(
            "SELECT robot_id, reward, provenance_kind FROM controller_trial WHERE campaign_id = :c", c=cid
        )
        assert trials and all(t["provenance_kind"] == "real" for t in trials)
        assert sorted(t["reward"] for t in trials if t["robot_id"] == slot0["id"]) == pytest.approx([0.3])
        for kind, reason in (
            ("wafer_fabrication_amended", "only slot 2 is cracked"),
            ("robot_marked_broken", "front-left leg snapped"),
            ("robot_returned", "stand 3 driver fixed"),
        ):
            (event,) = _events(d, kind)
            assert reason in str(event["data"]) and "staff" in event["actor"]
        assert len(_events(d, "robot_needs_attention")) == 1
    terminal.close()
