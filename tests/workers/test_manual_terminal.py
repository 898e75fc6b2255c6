"""The operator's terminal (``fabloop worker --evaluator manual``, issue 12 item 5), driven through a pty.

A real :class:`workers.loop.Worker` with the manual evaluator on the slave end of a pseudo-terminal talks
to the real app (uvicorn in a thread, SQLite, a fake clock so no lease lapses, no reaper or planner);
the test types on the master end like an operator and reads what the terminal shows. Each step waits
for the prompt it answers, so nothing depends on timing.
"""

from __future__ import annotations

import contextlib
import re
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from terminal import WAIT_S, Terminal

from fabloop.local import create_tokens, serve_in_thread
from service.clock import FakeClock
from service.config import Settings
from service.main import create_app
from service.migrate import upgrade
from service.models import Claim, ControllerTrial, Event, Robot
from workers.client import ServiceClient
from workers.config import WorkerSettings
from workers.evaluators import ManualEvaluator
from workers.loop import Worker

pytestmark = pytest.mark.timeout(120)


class _OlderServer(httpx.HTTPTransport):
    """The real server as one from before ``exclude_robot_ids``: a claim naming it is a 422."""

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if request.url.path.endswith("/claims") and b"exclude_robot_ids" in request.content:
            body = {
                "code": "validation_error",
                "message": "exclude_robot_ids: extra inputs are not permitted",
            }
            return httpx.Response(422, json=body)
        return super().handle_request(request)


class Lab:
    """The real app on SQLite with staff and worker tokens, and a manual worker on a pty."""

    def __init__(self, tmp_path: Path) -> None:
        self.db_url = f"sqlite:///{tmp_path / 'lab.db'}"
        upgrade(self.db_url)
        self.clock = FakeClock()
        self.app = create_app(
            Settings(database_url=self.db_url, reaper_enabled=False, planner_enabled=False), clock=self.clock
        )
        tokens = create_tokens(
            self.db_url, {"staff": ("staff", "staff"), "worker": ("worker", "stand")}, now=self.clock.now()
        )
        self.staff_token, self.worker_token = tokens["staff"], tokens["worker"]
        self._stack = contextlib.ExitStack()
        self.url = self._stack.enter_context(serve_in_thread(self.app))
        self.staff = self._stack.enter_context(
            httpx.Client(
                base_url=self.url, headers={"Authorization": f"Bearer {self.staff_token}"}, timeout=30
            )
        )
        self.worker: Worker | None = None
        self.thread: threading.Thread | None = None
        self.terminal: Terminal | None = None

    def close(self) -> None:
        if self.worker is not None and self.thread is not None:
            self.worker.stop.force("test over")
            self.thread.join(timeout=WAIT_S)
        if self.terminal is not None:
            self.terminal.close()
        self._stack.close()

    # ------------------------------------------------------------------------------------------ setup

    def campaign(self, *, robots: int, trials: int = 2, auto_fabricate: bool = True) -> dict[str, Any]:
        body = {
            "name": "hexa-2",
            "strategy": "hpc-bbo",
            "wafer_capacity": robots,
            "wafer_budget": 1,
            "trials_per_robot": trials,
            "n_init_controllers": 1,
            "seed": 3,
            "auto_fabricate": auto_fabricate,
            "lease_s": 60.0,
            "evaluators": ["manual"],
        }
        r = self.staff.post("/api/v1/campaigns", json=body)
        assert r.status_code == 201, r.text
        return dict(r.json())

    def start_worker(self, campaign_id: int, *, older_server: bool = False, grace_s: float = 5.0) -> Terminal:
        self.terminal = terminal = Terminal()
        settings = WorkerSettings(
            server_url=self.url,
            token=self.worker_token,
            evaluator="manual",
            station="stand-1",
            operator="bo",
            name="stand-1",
            campaign_id=campaign_id,
            idle_s=0.05,
            backoff_max_s=0.2,
            shutdown_grace_s=grace_s,
            progress=False,
        )
        if older_server:
            http = httpx.Client(base_url=self.url, transport=_OlderServer(), timeout=10)
            client = ServiceClient(http, token=self.worker_token, timeout_s=10)
        else:
            client = ServiceClient.connect(self.url, self.worker_token, timeout_s=10)
        self._stack.callback(client.close)
        self.worker = Worker(
            client,
            settings,
            lambda: ManualEvaluator(
                station="stand-1", operator="bo", stdin=terminal.stdin, stdout=terminal.stdout
            ),
        )
        self.thread = threading.Thread(target=self.worker.run, daemon=True)
        self.thread.start()
        return terminal

    def wait_worker(self) -> None:
        assert self.thread is not None
        self.thread.join(timeout=WAIT_S)
        assert not self.thread.is_alive(), "the worker did not stop"

    # ------------------------------------------------------------------------------------------ reads

    def read(self, fn: Any) -> Any:
        return self.app.state.ctx.db.read(fn)

    def trials(self) -> list[tuple[int, int, float, dict[str, float]]]:
        """``(robot id, index, reward, metrics)`` of every stored trial, by robot and index."""
        rows = self.read(lambda s: s.query(ControllerTrial).all())
        return sorted((t.robot_id, t.index, t.reward, dict(t.metrics)) for t in rows)

    def claims_of(self, robot_id: int | None = None) -> int:
        def count(s: Any) -> int:
            q = s.query(Claim)
            return int((q.filter(Claim.robot_id == robot_id) if robot_id is not None else q).count())

        return int(self.read(count))

    def robots(self, campaign_id: int) -> list[dict[str, Any]]:
        wafers = self.staff.get(f"/api/v1/campaigns/{campaign_id}/wafers").json()["items"]
        return [r for w in wafers for r in w["robots"]]

    def events(self, robot_id: int) -> list[tuple[str, dict[str, Any]]]:
        rows = self.read(lambda s: s.query(Event).filter(Event.robot_id == robot_id).order_by(Event.id).all())
        return [(e.kind, dict(e.data)) for e in rows]


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[Lab]:
    lab = Lab(tmp_path)
    try:
        yield lab
    finally:
        lab.close()


def _answer_trial(t: Terminal, forward: str, drift: str) -> None:
    t.expect("Forward distance along the heading, m: ")
    t.type(forward)
    t.expect("Sideways drift, m (Enter for 0): ")
    t.type(drift)


# ------------------------------------------------------------------------------------------------ tests


def test_the_terminal_shows_the_part_units_and_episode_and_sends_only_confirmed_figures(lab: Lab) -> None:
    campaign = lab.campaign(robots=1, trials=2)
    (robot,) = lab.robots(campaign["id"])
    t = lab.start_worker(campaign["id"])

    header = t.expect("Forward distance along the heading, m: ")
    assert "=== hexa-2 · wafer 0 · slot 0: trial 1 of 2 on stand stand-1 ===" in header
    assert f"robot id {robot['id']}, campaign id {campaign['id']}" in header
    assert "Mount the part labelled  hexa-2 · wafer 0 · slot 0" in header
    rows = {line.split()[0]: line for line in header.splitlines() if line.startswith("    ")}
    for name in ("leg_scale_front", "leg_scale_mid", "leg_scale_rear"):
        assert " ratio " in rows[name]
    assert " rad/s " in rows["cpg_freq"] and " Hz " in rows["cpg_freq"]
    assert " rad " in rows["phase_offset"] and "°" in rows["phase_offset"]
    for name in ("amp_vert", "amp_horiz", "offset_vert", "offset_horiz"):
        assert " m of stroke " in rows[name], rows[name]
    for name in ("gain_left", "gain_right"):
        assert " factor " in rows[name], rows[name]
    assert "Run the gait for 20.05 s from the start mark" in header
    assert "distance walked along the heading, m" in header and "sideways distance" in header

    # bad input is re-asked
    for bad, said in (("abc", "is not a number"), ("1e9", "out of range"), ("nan", "out of range")):
        t.type(bad)
        t.expect(said)
        t.expect("Forward distance along the heading, m: ")
    t.type("0.5")
    t.expect("Sideways drift, m (Enter for 0): ")
    t.type("0.1")
    t.expect("reward 0.49 m")
    t.expect("Record this?")
    t.type("maybe")
    t.expect("type Enter (or y) to record, r to re-type")
    t.type("r")  # re-type
    _answer_trial(t, "0.4", "")
    t.expect("reward 0.4 m")
    t.type("")  # recorded ...
    t.expect("is kept here, NOT sent yet")
    t.expect("u = undo trial 1]: ")
    assert lab.trials() == []  # ... but not sent until the operator goes on
    t.type("u")
    t.expect("nothing was sent")
    _answer_trial(t, "0,3", "-0.02")
    t.expect("reward 0.298 m")
    t.type("y")
    t.expect("u = undo trial 1]: ")
    assert lab.trials() == []
    t.type("")
    t.expect("sent: trial 1 of 2 of hexa-2 · wafer 0 · slot 0, reward 0.298 m")

    t.expect("=== hexa-2 · wafer 0 · slot 0: trial 2 of 2 on stand stand-1 ===")
    _answer_trial(t, "0.7", "")
    t.type("")
    t.expect("send it and finish this robot")
    t.type("")
    t.expect("hexa-2 · wafer 0 · slot 0 done: 2 trials, best 0.7 m")

    trials = lab.trials()
    assert [(i, r) for _, i, r, _ in trials] == [(0, pytest.approx(0.298)), (1, pytest.approx(0.7))]
    assert trials[0][3] == {"dx": 0.3, "dy": -0.02, "episode_s": pytest.approx(20.05)}
    assert lab.claims_of() == 1

    # nothing left to test: one refreshed waiting line, not a scroll of lines
    t.expect("waiting for a robot of campaign hexa-2")
    for _ in range(3):
        t.expect("checked ")
    waiting = t.text[t.text.index("waiting for a robot") :]
    assert "\n" not in waiting
    assert waiting.count("\r\x1b[K") >= 2
    assert lab.claims_of() == 1


def test_an_idle_worker_shows_what_it_waits_for_then_takes_the_robot(lab: Lab) -> None:
    campaign = lab.campaign(robots=1, trials=1, auto_fabricate=False)
    t = lab.start_worker(campaign["id"])
    t.expect("waiting for a robot of campaign hexa-2 (manual); wafer 0 proposed, not ordered yet…")
    line = t.expect("Ctrl-C to quit · checked ")
    assert re.search(r"checked \d\d:\d\d:\d\d", t.text)
    t.expect("checked ")  # refreshed in place: a carriage return, no new line
    shown = t.text
    assert shown.count("\n") == 0 and "\r\x1b[K" in shown, line

    wafer = lab.staff.get(f"/api/v1/campaigns/{campaign['id']}/wafers").json()["items"][0]
    assert lab.staff.post(f"/api/v1/wafers/{wafer['id']}/order", json={}).status_code == 200
    t.expect("waiting for a robot of campaign hexa-2 (manual); wafer 0 ordered, not fabricated yet…")
    assert lab.staff.post(f"/api/v1/wafers/{wafer['id']}/fabricated", json={}).status_code == 200
    t.expect("claimed hexa-2 · wafer 0 · slot 0: 0 of 1 trials already posted")
    t.expect("Forward distance along the heading, m: ")
    t.type("q")
    t.expect("the worker stops")
    lab.wait_worker()
    assert lab.claims_of() == 1
    assert [r["status"] for r in lab.robots(campaign["id"])] == ["ready"]


def test_skip_gives_the_robot_back_and_the_worker_does_not_take_it_again(lab: Lab) -> None:
    campaign = lab.campaign(robots=2, trials=1)
    first, second = lab.robots(campaign["id"])
    t = lab.start_worker(campaign["id"])

    t.expect("=== hexa-2 · wafer 0 · slot 0: trial 1 of 1")
    t.expect("Forward distance along the heading, m: ")
    t.type("s")
    t.expect("skipped hexa-2 · wafer 0 · slot 0: back in the queue, not counted")
    # the next robot, not the one just skipped
    t.expect("=== hexa-2 · wafer 0 · slot 1: trial 1 of 1")
    t.expect("Forward distance along the heading, m: ")
    t.type("q")
    t.expect("gave hexa-2 · wafer 0 · slot 1 back (not counted); the worker stops")
    lab.wait_worker()

    assert lab.claims_of(first["id"]) == 1 and lab.claims_of(second["id"]) == 1 and lab.claims_of() == 2
    assert {r["status"] for r in lab.robots(campaign["id"])} == {"ready"}
    assert all(r["failures"] == 0 for r in lab.robots(campaign["id"]))
    assert lab.trials() == []
    assert lab.worker is not None and lab.worker.summary()["robots"]["skipped"] == 1


def test_a_skipped_robot_alone_is_passed_over_while_the_worker_waits(lab: Lab) -> None:
    campaign = lab.campaign(robots=1, trials=1)
    (robot,) = lab.robots(campaign["id"])
    t = lab.start_worker(campaign["id"])
    t.expect("Forward distance along the heading, m: ")
    t.type("skip")
    t.expect("skipped hexa-2 · wafer 0 · slot 0")
    t.expect(
        "waiting for a robot of campaign hexa-2 (manual); wafer 0: 1 ready… · 1 skipped robot passed over"
    )
    for _ in range(3):  # the worker asked again three times and was given nothing
        t.expect("checked ")
    assert lab.claims_of(robot["id"]) == 1
    assert lab.robots(campaign["id"])[0]["status"] == "ready"


def test_mark_broken_asks_a_reason_and_a_confirmation_and_ends_with_the_robot_failed(lab: Lab) -> None:
    campaign = lab.campaign(robots=1, trials=2)
    (robot,) = lab.robots(campaign["id"])
    t = lab.start_worker(campaign["id"])
    t.expect("Forward distance along the heading, m: ")
    t.type("b")
    t.expect("Why is hexa-2 · wafer 0 · slot 0 broken?")
    t.type("")  # back out
    t.expect("Forward distance along the heading, m: ")
    t.type("b")
    t.expect("Why is hexa-2 · wafer 0 · slot 0 broken?")
    t.type("front-left leg snapped")
    t.expect("Sure? [y/N]: ")
    t.type("perhaps")
    t.expect("type y or n")
    t.type("n")
    t.expect("not marked broken")
    t.expect("Forward distance along the heading, m: ")
    assert lab.robots(campaign["id"])[0]["status"] == "claimed"
    t.type("b")
    t.expect("broken?")
    t.type("front-left leg snapped")
    t.expect("Sure? [y/N]: ")
    t.type("y")
    t.expect("hexa-2 · wafer 0 · slot 0 marked broken (robot now failed): front-left leg snapped")
    t.expect("waiting for a robot of campaign hexa-2 (manual); wafer 0 complete")  # its one robot is out

    assert lab.robots(campaign["id"])[0]["status"] == "failed"
    assert lab.read(lambda s: s.get(Robot, robot["id"]).status) == "failed"
    kinds = dict(lab.events(robot["id"]))
    assert "front-left leg snapped" in kinds["robot_failed"]["reason"]
    assert lab.trials() == [] and lab.claims_of() == 1


def test_a_failed_run_counts_against_the_failure_budget(lab: Lab) -> None:
    campaign = lab.campaign(robots=1, trials=1)
    (robot,) = lab.robots(campaign["id"])
    t = lab.start_worker(campaign["id"])
    t.expect("Forward distance along the heading, m: ")
    t.type("f")
    t.expect("What went wrong with this run?")
    t.type("fell off the stand")
    t.expect("[y/N]: ")
    t.type("y")
    t.expect("failed run recorded for hexa-2 · wafer 0 · slot 0: failures 1, robot now ready")
    # the worker backs off, then offers the robot again; the operator quits
    t.expect("=== hexa-2 · wafer 0 · slot 0: trial 1 of 1")
    t.expect("Forward distance along the heading, m: ")
    t.type("q")
    lab.wait_worker()
    (after,) = lab.robots(campaign["id"])
    assert after["failures"] == 1 and after["status"] == "ready"
    kinds = [k for k, _ in lab.events(robot["id"])]
    assert "evaluation_failed" in kinds
    assert lab.trials() == []


def test_against_an_older_server_a_skipped_robot_is_given_back_at_once(lab: Lab) -> None:
    """A server that does not know ``exclude_robot_ids`` refuses it (422): the worker claims without it
    and gives a skipped robot straight back instead of showing it to the operator again."""
    campaign = lab.campaign(robots=1, trials=1)
    (robot,) = lab.robots(campaign["id"])
    t = lab.start_worker(campaign["id"], older_server=True)
    t.expect("Forward distance along the heading, m: ")
    t.type("s")
    t.expect("skipped hexa-2 · wafer 0 · slot 0")
    t.expect(
        "waiting for a robot of campaign hexa-2 (manual); wafer 0: 1 ready… · 1 skipped robot passed over"
    )
    for _ in range(3):
        t.expect("checked ")
    assert "trial 1 of 1" not in t.text[t.text.index("skipped hexa-2") :]
    assert lab.claims_of(robot["id"]) >= 2  # claimed and given back: the older server cannot exclude it
    assert lab.robots(campaign["id"])[0]["status"] in ("ready", "claimed")
    assert lab.worker is not None and lab.worker.summary()["robots"]["skipped"] == 1


def test_a_stop_request_at_the_prompt_tells_the_operator_and_keeps_the_trial_if_sent(lab: Lab) -> None:
    campaign = lab.campaign(robots=1, trials=2)
    t = lab.start_worker(campaign["id"], grace_s=60.0)
    t.expect("Forward distance along the heading, m: ")
    assert lab.worker is not None
    lab.worker.request_stop("SIGINT")  # what Ctrl-C does
    t.expect("! stopping (SIGINT): finish and send the trial in progress within 60 s to keep it")
    t.type("0.25")  # the prompt above still waits
    t.expect("Sideways drift, m (Enter for 0): ")
    t.type("")
    t.type("")
    t.expect("u = undo trial 1]: ")
    t.type("")
    t.expect("sent: trial 1 of 2")
    lab.wait_worker()  # released after the trial, no further trial or claim
    assert [(i, r) for _, i, r, _ in lab.trials()] == [(0, 0.25)]
    assert lab.claims_of() == 1 and lab.robots(campaign["id"])[0]["status"] == "ready"
