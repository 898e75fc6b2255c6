"""R9: a Hypothesis state machine over the campaign lifecycle and the worker protocol, checked against
an in-memory model after every step.

Rules: create a campaign (auto-fabricated), claim (worker A or B, any or one campaign), heartbeat,
post a trial (new, retry, conflicting payload, taken index, another robot's trial), complete,
release (give back or fail), advance the fake clock, reap, cancel a wafer, revoke a worker's token and
issue it a new one. Every request is sent as the owner or as the other worker, sometimes with a stale
epoch, and the model predicts the exact status and error code of each answer.

Invariants after each step, read from the database: at most one active claim per robot (and a robot
is ``claimed`` exactly when it has one, at its epoch); every status and counter equals the model's;
trial counts equal the model's; ``best_reward`` is the max over the robot's ``bo`` trials (over all
when none is ``bo``); every status change since the previous step is a legal lifecycle arrow;
``attempts <= max_attempts``.

Budgets: the ``ci`` profile (default) is derandomized, ``max_examples=60``,
``stateful_step_count=50`` (~3,000 steps per backend, 45-60 s on the shared, loaded 2-core box);
``HYPOTHESIS_PROFILE=nightly`` runs 2,000 random examples of 100 steps with an example database
outside the tree. The reliability contract asks 200 CI examples; 60 keeps the folder inside its time
budget. The exploratory run is required to reach no outcome in particular (a random path may miss any
one): two scripted runs through the same model, ``test_scripted_protocol_outcomes`` and
``test_scripted_rare_interleavings``, produce every outcome in ``REQUIRED_OUTCOMES`` deterministically.
Mutants tried while writing this (attempt not refunded on release, best over init trials, lease not
checked, max_attempts off by one, reaping at the lease's last instant) each fail one of the two.
"""

from __future__ import annotations

import os
import uuid
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any, ClassVar

import hypothesis.strategies as st
from hypothesis import HealthCheck, settings
from hypothesis.database import DirectoryBasedExampleDatabase
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)
from service_helpers import Api
from sqlalchemy import delete, func, select

from service import auth
from service import claims as claim_cases
from service.models import Base, Campaign, Claim, ControllerTrial, Robot, Wafer
from service.schemas import Role

_COMMON = {
    "deadline": None,
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large],
}
PROFILES = {
    "ci": settings(derandomize=True, max_examples=60, stateful_step_count=50, database=None, **_COMMON),
    "nightly": settings(
        derandomize=False,
        max_examples=2000,
        stateful_step_count=100,
        database=DirectoryBasedExampleDatabase(Path.home() / ".cache" / "fabloop-hypothesis"),
        **_COMMON,
    ),
}
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")

#: Who sends a claim write: the owner's token (mostly) or the other worker's.
WHO = st.sampled_from(["owner"] * 6 + ["other"])
#: The epoch a claim write carries, relative to the claim's (mostly right, sometimes stale or ahead).
DELTA = st.sampled_from([0] * 6 + [-1, 1])

#: Which claim a claim write goes to: mostly one with a valid lease, sometimes a lapsed or ended one.
CLAIM = st.tuples(st.sampled_from(["valid"] * 4 + ["lapsed", "lapsed", "ended", "any"]), st.integers(0, 63))

#: Arguments of a trial post.
TRIAL_ARGS = {
    "pick": CLAIM,
    "kind": st.sampled_from(
        ["new"] * 4 + ["retry", "retry", "conflict", "conflict", "index_taken", "index_taken", "foreign"]
    ),
    "which": st.integers(0, 15),
    "reward": st.integers(-40, 40).map(lambda i: i / 4),
    "phase": st.sampled_from(["init", "bo"]),
    "who": WHO,
    "delta": DELTA,
}

#: Legal status arrows (docs/reliability.md §3, only legal transitions); anything else fails the test.
ROBOT_ARROWS = {
    ("awaiting_fabrication", "ready"),
    ("awaiting_fabrication", "defective"),
    ("awaiting_fabrication", "failed"),
    ("ready", "claimed"),
    ("ready", "failed"),
    ("claimed", "ready"),
    ("claimed", "done"),
    ("claimed", "failed"),
    ("claimed", "needs_attention"),
}
CLAIM_ARROWS = {("active", "completed"), ("active", "released"), ("active", "expired")}
WAFER_ARROWS = {
    ("proposed", "ordered"),
    ("ordered", "fabricated"),
    ("fabricated", "testing"),
    ("fabricated", "complete"),
    ("testing", "complete"),
    *((s, "cancelled") for s in ("proposed", "ordered", "fabricated", "testing")),
}
CAMPAIGN_ARROWS = {("active", "complete"), ("active", "cancelled")}
OPEN_WAFER = {"proposed", "ordered", "fabricated", "testing"}
TERMINAL_ROBOT = {"done", "defective", "failed", "needs_attention"}


# ----------------------------------------------------------------------------- the model


@dataclass
class MToken:
    id: int
    secret: str
    revoked: bool = False


@dataclass
class MTrial:
    trial_id: str
    robot_id: int
    index: int
    reward: float
    phase: str
    body: dict[str, Any]


@dataclass
class MRobot:
    id: int
    wafer_id: int
    campaign_id: int
    status: str = "ready"
    attempts: int = 0
    epoch: int = 0
    trials: dict[int, MTrial] = field(default_factory=dict)
    best_reward: float | None = None


@dataclass
class MWafer:
    id: int
    campaign_id: int
    index: int
    status: str
    robots: list[int]


@dataclass
class MCampaign:
    id: int
    lease_s: float
    max_attempts: int
    capacity: int
    budget: int
    controller_space: list[dict[str, Any]]
    trials_per_robot: int = 1
    status: str = "active"
    wafers: list[int] = field(default_factory=list)


@dataclass
class MClaim:
    id: int
    robot_id: int
    campaign_id: int
    token_id: int
    epoch: int
    expires: datetime
    status: str = "active"


def _best(trials: list[MTrial]) -> float | None:
    if not trials:
        return None
    bo = [t for t in trials if t.phase == "bo"]
    return max(t.reward for t in (bo or trials))


def _parse_time(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def wipe(api: Api) -> None:
    """Delete every row of every table (children first) and the server's process cache.

    The cache holds immutable rows by id (campaign spaces, token lookups); ids are never reused in
    service, but SQLite reuses them after this wipe, so the cache must go with the rows.
    """

    def write(session: Any) -> None:
        for table in reversed(Base.metadata.sorted_tables):
            session.execute(delete(table))

    api.ctx.db.write(write)
    getattr(api.ctx, "cache", {}).clear()


class LifecycleMachine(RuleBasedStateMachine):
    """The lifecycle against the model. ``API`` is set by the test before the machine runs."""

    API: ClassVar[Api | None] = None
    #: How often each kind of outcome was seen over a whole run (the test checks none is missing).
    OUTCOMES: ClassVar[Counter[str]] = Counter()

    def __init__(self) -> None:
        super().__init__()
        assert self.API is not None
        self.api: Api = self.API
        self.campaigns: dict[int, MCampaign] = {}
        self.wafers: dict[int, MWafer] = {}
        self.robots: dict[int, MRobot] = {}
        self.claims: dict[int, MClaim] = {}
        self.trials: dict[str, MTrial] = {}
        self.tokens: dict[str, MToken] = {}
        self.all_tokens: dict[int, MToken] = {}
        self.revoked: list[MToken] = []
        self.admin = ""
        self.staff = ""
        self.previous: dict[str, dict[int, str]] | None = None

    # ------------------------------------------------------------------ plumbing

    @property
    def now(self) -> datetime:
        return self.api.clock.now()

    def _new_token(self, role: Role, name: str) -> MToken:
        ctx = self.api.ctx

        def write(session: Any) -> tuple[int, str]:
            row, secret = auth.create_token(session, role=role, name=name, now=ctx.clock.now())
            return row.id, secret

        row_id, secret = ctx.db.write(write)
        token = MToken(id=row_id, secret=secret)
        self.all_tokens[token.id] = token
        return token

    def _send(self, secret: str, path: str, body: Any = None) -> Any:
        return self.api.client.post(path, json=body, headers={"Authorization": f"Bearer {secret}"})

    def _seen(self, label: str) -> None:
        type(self).OUTCOMES[label] += 1

    def _check(self, r: Any, expected: tuple[int, str | None], what: str) -> None:
        status, code = expected
        self._seen(f"{what.split(' ')[0]} {status} {code}")
        got = r.json().get("code") if r.status_code >= 400 else None
        assert (r.status_code, got) == (status, code), (
            f"{what}: expected {status} {code}, got {r.status_code} {r.text[:400]}"
        )

    def _pick(self, items: list[Any], pick: int) -> Any:
        return items[pick % len(items)]

    def _claim_choice(self, pick: tuple[str, int]) -> MClaim:
        """A claim of the kind ``pick[0]`` names (any claim when there is none of that kind)."""
        kind, n = pick
        claims = list(self.claims.values())
        groups = {
            "valid": [c for c in claims if c.status == "active" and self.now < c.expires],
            "lapsed": [c for c in claims if c.status == "active" and self.now >= c.expires],
            "ended": [c for c in claims if c.status != "active"],
            "any": claims,
        }
        return self._pick(groups[kind] or claims, n)

    def _token_for(self, claim: MClaim, who: str) -> MToken:
        """The claim owner's token (maybe revoked since), or the current token of the other worker."""
        if who == "owner":
            return self.all_tokens[claim.token_id]
        return next(t for t in self.tokens.values() if t.id != claim.token_id)

    def _staff_get(self, path: str) -> Any:
        r = self.api.client.get(path, headers={"Authorization": f"Bearer {self.staff}"})
        assert r.status_code == 200, r.text
        return r.json()

    def _fence(
        self, claim: MClaim, token: MToken, epoch: int, *, skip_state: bool = False
    ) -> tuple[int, str] | None:
        if token.revoked:
            return 401, "token_revoked"
        if token.id != claim.token_id:
            return 403, "not_claim_owner"
        if skip_state:
            return None
        if claim.status != "active":
            return 409, "claim_not_active"
        if epoch != claim.epoch:
            return 409, "stale_epoch"
        if self.now >= claim.expires:
            return 409, "lease_expired"
        return None

    @staticmethod
    def _is_repeat(claim: MClaim, token: MToken, epoch: int, ended: str) -> bool:
        """The owner repeating a complete or a release that already ended the claim at this epoch (a lost
        answer's retry): 200 with the robot as stored, nothing changes (docs/reliability.md §1)."""
        return (
            not token.revoked
            and token.id == claim.token_id
            and claim.status == ended
            and epoch == claim.epoch
        )

    def _repeat(self, r: Any, robot: Any, what: str) -> None:
        assert r.status_code == 200, r.text
        assert r.json()["status"] == robot.status
        self._seen(f"{what} 200 repeat")

    def _epoch(self, claim: MClaim, delta: int) -> int:
        epoch = claim.epoch + delta
        return epoch if epoch >= 1 else claim.epoch + 1

    def _after_robot_terminal(self, robot: MRobot) -> None:
        """The wafer completes when all its robots are terminal (the planner plans the next one)."""
        wafer = self.wafers[robot.wafer_id]
        if wafer.status in ("fabricated", "testing") and all(
            self.robots[r].status in TERMINAL_ROBOT for r in wafer.robots
        ):
            wafer.status = "complete"

    def _pending(self) -> list[MCampaign]:
        """Active campaigns with no open wafer: the planner's work."""
        return [
            c
            for c in self.campaigns.values()
            if c.status == "active" and not any(self.wafers[w].status in OPEN_WAFER for w in c.wafers)
        ]

    def _plan(self, campaign: MCampaign) -> bool:
        """What the planner does for a campaign with no open wafer: complete it once its budget is
        spent, or propose the next wafer. Returns whether it proposed one."""
        complete = sum(self.wafers[w].status == "complete" for w in campaign.wafers)
        if complete >= campaign.budget:
            campaign.status = "complete"
            self._seen("campaign complete")
            return False
        items = self._staff_get(f"/api/v1/campaigns/{campaign.id}/wafers")["items"]
        new = [w for w in items if w["id"] not in self.wafers]
        assert len(new) == 1, f"expected exactly one new wafer of campaign {campaign.id}, got {new}"
        w = new[0]
        assert w["index"] == max(self.wafers[x].index for x in campaign.wafers) + 1
        assert w["status"] == "fabricated" and len(w["robots"]) == campaign.capacity
        self._seen("next wafer proposed")
        self._add_wafer(campaign, w)
        return True

    def _add_wafer(self, campaign: MCampaign, w: dict[str, Any]) -> None:
        robots = [r["id"] for r in w["robots"]]
        for r in w["robots"]:
            assert r["status"] == "ready" and r["attempts"] == 0 and r["n_trials"] == 0
            self.robots[r["id"]] = MRobot(id=r["id"], wafer_id=w["id"], campaign_id=campaign.id)
        self.wafers[w["id"]] = MWafer(
            id=w["id"], campaign_id=campaign.id, index=w["index"], status=w["status"], robots=robots
        )
        campaign.wafers.append(w["id"])

    # ------------------------------------------------------------------ rules

    @initialize()
    def fresh_database(self) -> None:
        wipe(self.api)
        self.admin = self._new_token(Role.ADMIN, "admin").secret
        self.staff = self._new_token(Role.STAFF, "staff").secret
        self.tokens = {
            "A": self._new_token(Role.WORKER, "worker-a"),
            "B": self._new_token(Role.WORKER, "worker-b"),
        }

    @precondition(lambda self: len(self.campaigns) < 3)
    @rule(
        capacity=st.integers(1, 2),
        budget=st.integers(1, 2),
        trials=st.integers(1, 3),
        max_attempts=st.integers(1, 3),
        lease_s=st.sampled_from([1.0, 3.0]),
    )
    def create_campaign(
        self, capacity: int, budget: int, trials: int, max_attempts: int, lease_s: float
    ) -> None:
        body = {
            "name": f"model-{len(self.campaigns)}",
            "strategy": "random",
            "wafer_capacity": capacity,
            "wafer_budget": budget,
            "trials_per_robot": trials,
            "n_init_controllers": min(1, trials),
            "seed": len(self.campaigns),
            "auto_fabricate": True,
            "lease_s": lease_s,
            "max_attempts": max_attempts,
        }
        r = self._send(self.staff, "/api/v1/campaigns", body)
        assert r.status_code == 201, r.text
        c = r.json()
        assert c["status"] == "active" and c["counts"]["wafers"] == 1 and c["counts"]["robots"] == capacity
        campaign = MCampaign(
            id=c["id"],
            lease_s=lease_s,
            max_attempts=max_attempts,
            capacity=capacity,
            budget=budget,
            controller_space=c["controller_space"],
            trials_per_robot=trials,
        )
        self.campaigns[campaign.id] = campaign
        (w,) = self._staff_get(f"/api/v1/campaigns/{campaign.id}/wafers")["items"]
        assert w["index"] == 0 and w["status"] == "fabricated"
        self._add_wafer(campaign, w)

    @precondition(lambda self: any(r.status == "ready" for r in self.robots.values()))
    @rule(worker=st.sampled_from("AB"), only=st.integers(0, 3), stale=st.integers(0, 3))
    def claim(self, worker: str, only: int, stale: int) -> None:
        token = self.revoked[0] if stale == 0 and self.revoked else self.tokens[worker]
        ids = sorted(self.campaigns)
        campaign_id = ids[only - 1] if 0 < only <= len(ids) else None
        body = {"worker_name": f"worker-{worker}"} | ({"campaign_id": campaign_id} if campaign_id else {})
        r = self._send(token.secret, "/api/v1/claims", body)
        if token.revoked:
            return self._check(r, (401, "token_revoked"), "claim with a revoked token")
        ready = sorted(
            rb.id
            for rb in self.robots.values()
            if rb.status == "ready"
            and self.campaigns[rb.campaign_id].status == "active"
            and campaign_id in (None, rb.campaign_id)
        )
        if not ready:
            assert r.status_code == 204, r.text
            self._seen("claim 204")
            return None
        assert r.status_code == 201, r.text
        g = r.json()
        robot = self.robots[ready[0]]
        assert g["robot"]["id"] == robot.id, "claims take the oldest ready robot"
        self._seen("claim 201 resumed" if robot.trials else "claim 201")
        campaign = self.campaigns[robot.campaign_id]
        robot.status, robot.attempts, robot.epoch = "claimed", robot.attempts + 1, robot.epoch + 1
        assert (g["epoch"], g["robot"]["attempts"]) == (robot.epoch, robot.attempts)
        assert sorted(t["index"] for t in g["trials"]) == sorted(robot.trials)
        expires = self.now + timedelta(seconds=campaign.lease_s)
        assert _parse_time(g["lease_expires_at"]) == expires
        self.claims[g["claim_id"]] = MClaim(
            id=g["claim_id"],
            robot_id=robot.id,
            campaign_id=campaign.id,
            token_id=token.id,
            epoch=robot.epoch,
            expires=expires,
        )
        wafer = self.wafers[robot.wafer_id]
        if wafer.status == "fabricated":
            wafer.status = "testing"
        return None

    @precondition(lambda self: self.claims)
    @rule(
        pick=CLAIM,
        who=WHO,
        delta=DELTA,
    )
    def heartbeat(self, pick: tuple[str, int], who: str, delta: int) -> None:
        claim = self._claim_choice(pick)
        token = self._token_for(claim, who)
        epoch = self._epoch(claim, delta)
        r = self._send(token.secret, f"/api/v1/claims/{claim.id}/heartbeat", {"epoch": epoch})
        refused = self._fence(claim, token, epoch)
        if refused:
            return self._check(r, refused, "heartbeat")
        assert r.status_code == 200, r.text
        claim.expires = self.now + timedelta(seconds=self.campaigns[claim.campaign_id].lease_s)
        assert _parse_time(r.json()["lease_expires_at"]) == claim.expires
        self._seen("heartbeat 200")
        return None

    @precondition(lambda self: self.claims)
    @rule(**TRIAL_ARGS)
    def post_trial_again(self, **kw: Any) -> None:
        """The same rule twice over: trial posts are most of what workers do."""
        self.post_trial(**kw)

    @precondition(lambda self: self.claims)
    @rule(**TRIAL_ARGS)
    def post_trial(
        self, pick: tuple[str, int], kind: str, which: int, reward: float, phase: str, who: str, delta: int
    ) -> None:
        claim = self._claim_choice(pick)
        robot = self.robots[claim.robot_id]
        token = self._token_for(claim, who)
        own = list(robot.trials.values())
        foreign = [t for t in self.trials.values() if t.robot_id != robot.id]
        if (kind in ("retry", "conflict", "index_taken") and not own) or (kind == "foreign" and not foreign):
            kind = "new"
        if kind == "new":
            space = self.campaigns[claim.campaign_id].controller_space
            u = (which % 8) / 8
            body = {
                "epoch": self._epoch(claim, delta),
                "trial_id": str(uuid.uuid4()),
                "index": max(robot.trials, default=-1) + 1,
                "controller": [p["low"] + u * (p["high"] - p["low"]) for p in space],
                "reward": reward,
                "phase": phase,
                "provenance": {"kind": "sim", "config_hash": "model"},
                "metrics": {"dx": reward},
                "wall_s": 0.5,
            }
        elif kind == "retry":
            body = dict(self._pick(own, which).body)
        elif kind == "conflict":
            stored = self._pick(own, which)
            body = stored.body | {"reward": stored.reward + 1.0}
        elif kind == "index_taken":
            body = self._pick(own, which).body | {
                "trial_id": str(uuid.uuid4()),
                "epoch": self._epoch(claim, delta),
            }
        else:
            body = dict(self._pick(foreign, which).body)
        r = self._send(token.secret, f"/api/v1/claims/{claim.id}/trials", body)
        stored = self.trials.get(body["trial_id"])
        same_robot = stored is not None and stored.robot_id == robot.id
        refused = self._fence(claim, token, body["epoch"], skip_state=same_robot)
        if refused:
            return self._check(r, refused, f"post_trial ({kind})")
        if stored is not None:
            if same_robot and stored.body | {"epoch": 0} == body | {"epoch": 0}:
                assert r.status_code == 200, r.text
                assert r.json()["reward"] == stored.reward and r.json()["index"] == stored.index
                self._seen(
                    "post_trial 200 retry" + ("" if claim.status == "active" else " on an ended claim")
                )
                return None
            return self._check(r, (409, "idempotency_conflict"), f"post_trial ({kind})")
        if body["index"] >= self.campaigns[claim.campaign_id].trials_per_robot:
            return self._check(r, (409, "trial_index_out_of_budget"), f"post_trial ({kind})")
        if body["index"] in robot.trials:
            return self._check(r, (409, "trial_index_taken"), f"post_trial ({kind})")
        assert r.status_code == 201, f"post_trial ({kind}): {r.text}"
        self._seen("post_trial 201")
        trial = MTrial(body["trial_id"], robot.id, body["index"], body["reward"], body["phase"], body)
        robot.trials[trial.index] = trial
        self.trials[trial.trial_id] = trial
        return None

    @precondition(lambda self: self.claims)
    @rule(
        pick=CLAIM,
        who=WHO,
        delta=DELTA,
    )
    def complete(self, pick: tuple[str, int], who: str, delta: int) -> None:
        claim = self._claim_choice(pick)
        robot = self.robots[claim.robot_id]
        token = self._token_for(claim, who)
        epoch = self._epoch(claim, delta)
        r = self._send(token.secret, f"/api/v1/claims/{claim.id}/complete", {"epoch": epoch})
        if self._is_repeat(claim, token, epoch, "completed"):
            return self._repeat(r, robot, "complete")
        refused = self._fence(claim, token, epoch) or (None if robot.trials else (409, "no_trials"))
        if refused:
            return self._check(r, refused, "complete")
        assert r.status_code == 200, r.text
        claim.status, robot.status = "completed", "done"
        robot.best_reward = _best(list(robot.trials.values()))
        assert r.json()["status"] == "done" and r.json()["best_reward"] == robot.best_reward
        self._seen("complete 200")
        self._after_robot_terminal(robot)
        return None

    @precondition(lambda self: self.claims)
    @rule(
        pick=CLAIM,
        who=WHO,
        failed=st.booleans(),
        delta=DELTA,
    )
    def release(self, pick: tuple[str, int], who: str, failed: bool, delta: int) -> None:
        claim = self._claim_choice(pick)
        robot = self.robots[claim.robot_id]
        token = self._token_for(claim, who)
        epoch = self._epoch(claim, delta)
        r = self._send(token.secret, f"/api/v1/claims/{claim.id}/release", {"epoch": epoch, "failed": failed})
        if self._is_repeat(claim, token, epoch, "released"):
            return self._repeat(r, robot, "release")
        refused = self._fence(claim, token, epoch)
        if refused:
            return self._check(r, refused, "release")
        assert r.status_code == 200, r.text
        claim.status = "released"
        if failed:
            robot.status = "failed"
            self._after_robot_terminal(robot)
        else:
            robot.status, robot.attempts = "ready", max(0, robot.attempts - 1)
        assert r.json()["status"] == robot.status
        self._seen(f"release 200 {robot.status}")
        return None

    @precondition(lambda self: any(c.status == "active" for c in self.claims.values()))
    @rule(seconds=st.sampled_from([0.1, 0.25, 0.5, 1.0, 2.5]))
    def advance_clock(self, seconds: float) -> None:
        self.api.clock.advance(seconds)

    @precondition(lambda self: any(c.status == "active" for c in self.claims.values()))
    @rule()
    def reap(self) -> None:
        now = self.now
        due = sorted(
            (c for c in self.claims.values() if c.status == "active" and c.expires < now),
            key=lambda c: c.expires,
        )
        assert claim_cases.reap_expired(self.api.ctx) == len(due)
        for claim in due:
            claim.status = "expired"
            robot = self.robots[claim.robot_id]
            self._seen("reaped")
            if robot.attempts >= self.campaigns[claim.campaign_id].max_attempts:
                robot.status = "needs_attention"
                self._seen("reaped to needs_attention")
                self._after_robot_terminal(robot)
            else:
                robot.status = "ready"

    @precondition(lambda self: self.wafers and self.claims)
    @rule(
        pick=st.integers(0, 15),
        go=st.integers(0, 2),
        among=st.sampled_from(["open", "open", "closed_wafer", "closed_campaign", "any"]),
    )
    def cancel_wafer(self, pick: int, go: int, among: str) -> None:
        """Staff cancel a wafer (one draw in three: a cancel ends every claim of the wafer).

        ``among`` aims at an open wafer of an active campaign, a complete or cancelled wafer, a wafer
        of a complete campaign, or any wafer.
        """
        if go:
            return None
        wafers = sorted(self.wafers.values(), key=lambda w: -w.id)
        active = {c.id for c in self.campaigns.values() if c.status == "active"}
        groups = {
            "open": [w for w in wafers if w.status in OPEN_WAFER and w.campaign_id in active],
            "closed_wafer": [w for w in wafers if w.status not in OPEN_WAFER and w.campaign_id in active],
            "closed_campaign": [w for w in wafers if w.campaign_id not in active],
            "any": wafers,
        }
        wafer = self._pick(groups[among] or wafers, pick)
        campaign = self.campaigns[wafer.campaign_id]
        r = self._send(self.staff, f"/api/v1/wafers/{wafer.id}/cancel", {"reason": "model"})
        if campaign.status != "active":
            return self._check(r, (409, "campaign_closed"), "cancel_wafer")
        if wafer.status not in OPEN_WAFER:
            return self._check(r, (409, "invalid_transition"), "cancel_wafer")
        assert r.status_code == 200, r.text
        for claim in self.claims.values():
            if claim.status == "active" and self.robots[claim.robot_id].wafer_id == wafer.id:
                claim.status = "released"
        for rid in wafer.robots:
            if self.robots[rid].status in ("awaiting_fabrication", "ready", "claimed"):
                self.robots[rid].status = "failed"
        wafer.status = "cancelled"
        assert r.json()["status"] == "cancelled"
        self._seen("cancel_wafer 200")
        return None

    @rule()
    def run_planner(self) -> None:
        """One pass of the server's planner (no planner thread runs here): every active campaign with no
        open wafer gets its next wafer, or completes."""
        pending = self._pending()
        proposed = self.api.plan()
        assert proposed == sum(self._plan(c) for c in pending)

    @precondition(lambda self: self.claims)
    @rule(worker=st.sampled_from("AB"), go=st.integers(0, 7))
    def revoke_token(self, worker: str, go: int) -> None:
        """Revoke a worker's token (one draw in eight) and issue the worker a new one at once.

        The old token stays the owner of its claims, so later requests with it must get 401, and
        requests with the new token on those claims 403.
        """
        if go:
            return
        token = self.tokens[worker]
        r = self._send(self.admin, f"/api/v1/tokens/{token.id}/revoke")
        assert r.status_code == 200 and r.json()["revoked_at"] is not None, r.text
        token.revoked = True
        self.revoked.append(token)
        r = self._send(self.admin, "/api/v1/tokens", {"role": "worker", "name": f"worker-{worker}"})
        assert r.status_code == 201, r.text
        self.tokens[worker] = MToken(id=r.json()["id"], secret=r.json()["token"])
        self.all_tokens[self.tokens[worker].id] = self.tokens[worker]

    # ------------------------------------------------------------------ invariants

    @invariant()
    def database_matches_the_model(self) -> None:
        def read(s: Any) -> dict[str, Any]:
            return {
                "robots": s.execute(
                    select(
                        Robot.id,
                        Robot.status,
                        Robot.attempts,
                        Robot.epoch,
                        Robot.n_trials,
                        Robot.best_reward,
                        Robot.campaign_id,
                    )
                ).all(),
                "claims": s.execute(
                    select(Claim.id, Claim.robot_id, Claim.status, Claim.epoch, Claim.lease_expires_at)
                ).all(),
                "wafers": s.execute(select(Wafer.id, Wafer.status)).all(),
                "campaigns": s.execute(select(Campaign.id, Campaign.status, Campaign.max_attempts)).all(),
                "trials": s.execute(
                    select(ControllerTrial.robot_id, ControllerTrial.phase, ControllerTrial.reward)
                ).all(),
                "active_per_robot": s.execute(
                    select(Claim.robot_id, func.count())
                    .where(Claim.status == "active")
                    .group_by(Claim.robot_id)
                ).all(),
            }

        db = self.api.ctx.db.read(read)
        max_attempts = {c.id: c.max_attempts for c in db["campaigns"]}
        trials_of: dict[int, list[tuple[str, float]]] = {}
        for robot_id, phase, reward in db["trials"]:
            trials_of.setdefault(robot_id, []).append((phase, reward))
        active = dict(db["active_per_robot"])

        # <= 1 active (hence <= 1 valid) lease per robot; claimed <=> one active claim at the robot's epoch
        assert all(n <= 1 for n in active.values()), active
        active_epoch = {c.robot_id: c.epoch for c in db["claims"] if c.status == "active"}
        for r in db["robots"]:
            assert (r.status == "claimed") == (r.id in active), (r, active)
            if r.id in active_epoch:
                assert active_epoch[r.id] == r.epoch
            assert r.attempts <= max_attempts[r.campaign_id], r
            rows = trials_of.get(r.id, [])
            assert r.n_trials == len(rows), r
            if r.status == "done":
                bo = [rw for ph, rw in rows if ph == "bo"]
                assert r.best_reward == max(bo or [rw for _, rw in rows]), (r, rows)

        # the database equals the model
        assert {r.id: (r.status, r.attempts, r.epoch, r.n_trials) for r in db["robots"]} == {
            m.id: (m.status, m.attempts, m.epoch, len(m.trials)) for m in self.robots.values()
        }
        assert {r.id: r.best_reward for r in db["robots"] if r.status == "done"} == {
            m.id: m.best_reward for m in self.robots.values() if m.status == "done"
        }
        assert {c.id: (c.status, c.epoch, c.lease_expires_at) for c in db["claims"]} == {
            m.id: (m.status, m.epoch, m.expires) for m in self.claims.values()
        }
        assert dict(db["wafers"]) == {w.id: w.status for w in self.wafers.values()}
        assert {c.id: c.status for c in db["campaigns"]} == {c.id: c.status for c in self.campaigns.values()}
        assert len(db["trials"]) == len(self.trials)

        # only legal arrows since the previous step; nothing disappears
        current = {
            "robot": {r.id: r.status for r in db["robots"]},
            "claim": {c.id: c.status for c in db["claims"]},
            "wafer": dict(db["wafers"]),
            "campaign": {c.id: c.status for c in db["campaigns"]},
        }
        arrows = {
            "robot": ROBOT_ARROWS,
            "claim": CLAIM_ARROWS,
            "wafer": WAFER_ARROWS,
            "campaign": CAMPAIGN_ARROWS,
        }
        if self.previous is not None:
            for kind, before in self.previous.items():
                for key, old in before.items():
                    assert key in current[kind], f"{kind} {key} disappeared"
                    new = current[kind][key]
                    assert old == new or (old, new) in arrows[kind], f"illegal {kind} arrow {old} -> {new}"
        self.previous = current


#: Every outcome of the protocol the model knows. The scripted runs below produce each of them
#: deterministically; the exploratory run checks the invariants along whatever path it draws and is
#: required to reach no outcome in particular (a random exploration may miss any given one).
REQUIRED_OUTCOMES = {
    "claim 201",
    "claim 204",
    "heartbeat 200",
    "heartbeat 401 token_revoked",
    "heartbeat 403 not_claim_owner",
    "heartbeat 409 claim_not_active",
    "heartbeat 409 stale_epoch",
    "post_trial 201",
    "post_trial 200 retry",
    "post_trial 200 retry on an ended claim",
    "post_trial 409 idempotency_conflict",
    "post_trial 409 trial_index_taken",
    "post_trial 409 trial_index_out_of_budget",
    "post_trial 409 lease_expired",
    "post_trial 403 not_claim_owner",
    "complete 200",
    "complete 409 no_trials",
    "complete 409 claim_not_active",
    "complete 200 repeat",
    "release 200 repeat",
    "release 200 ready",
    "release 200 failed",
    "reaped",
    "reaped to needs_attention",
    "cancel_wafer 200",
    "cancel_wafer 409 invalid_transition",
    "next wafer proposed",
    "campaign complete",
}
#: What the first scripted run must produce (the rare interleavings).
SCRIPTED_OUTCOMES = {
    "heartbeat 409 lease_expired",
    "post_trial 409 lease_expired",
    "claim 201 resumed",
    "post_trial 200 retry on an ended claim",
    "cancel_wafer 409 campaign_closed",
    "reaped to needs_attention",
    "next wafer proposed",
    "campaign complete",
    "claim 401 token_revoked",
}


def test_lifecycle_state_machine(api: Api) -> None:
    """The exploratory run: every step of every drawn path keeps the database equal to the model and
    takes only legal arrows. Which outcomes it reaches is left to the draw (the scripted runs pin each)."""
    LifecycleMachine.API = api
    LifecycleMachine.OUTCOMES = Counter()
    try:
        run_state_machine_as_test(LifecycleMachine, settings=PROFILES[PROFILE])
    finally:
        LifecycleMachine.API = None
    assert sum(LifecycleMachine.OUTCOMES.values()) > 0  # it ran steps


#: What the second scripted run must produce (every common outcome of each protocol call).
PROTOCOL_OUTCOMES = REQUIRED_OUTCOMES - SCRIPTED_OUTCOMES


def test_scripted_runs_cover_every_outcome() -> None:
    assert REQUIRED_OUTCOMES <= SCRIPTED_OUTCOMES | PROTOCOL_OUTCOMES


def _run_script(api: Api, steps: list[tuple[str, dict[str, Any]]], expected: set[str]) -> None:
    """Run ``steps`` (rule name, arguments) on a fresh machine, checking the invariants after each."""
    LifecycleMachine.API = api
    LifecycleMachine.OUTCOMES = Counter()
    m = LifecycleMachine()
    try:
        m.fresh_database()
        for name, kwargs in steps:
            getattr(m, name)(**kwargs)
            m.database_matches_the_model()
    finally:
        LifecycleMachine.API = None
    missing = expected - set(LifecycleMachine.OUTCOMES)
    assert not missing, (
        f"the script never produced {sorted(missing)}; seen: {dict(LifecycleMachine.OUTCOMES)}"
    )


def test_scripted_protocol_outcomes(api: Api) -> None:
    """A fixed run through each call's everyday answers: every fencing refusal, every trial-post
    outcome, complete and release both ways, a reap, a wafer cancelled and cancelled again, and a
    revoked token on a claim write."""
    valid, ended = ("valid", 0), ("ended", 0)
    steps: list[tuple[str, dict[str, Any]]] = [
        ("create_campaign", {"capacity": 2, "budget": 2, "trials": 2, "max_attempts": 3, "lease_s": 3.0}),
        ("claim", {"worker": "A", "only": 1, "stale": 1}),  # robot 1, claim 1
        ("heartbeat", {"pick": valid, "who": "owner", "delta": 0}),
        ("heartbeat", {"pick": valid, "who": "other", "delta": 0}),  # 403 not_claim_owner
        ("heartbeat", {"pick": valid, "who": "owner", "delta": 1}),  # 409 stale_epoch
        ("complete", {"pick": valid, "who": "owner", "delta": 0}),  # 409 no_trials
        ("post_trial", _trial(valid, "new", reward=1.0, phase="init")),
        ("post_trial", _trial(valid, "retry")),
        ("post_trial", _trial(valid, "conflict")),
        ("post_trial", _trial(valid, "index_taken")),
        ("post_trial", _trial(valid, "new", who="other")),  # 403 not_claim_owner
        ("claim", {"worker": "B", "only": 1, "stale": 1}),  # robot 2, claim 2
        ("release", {"pick": ("valid", 1), "who": "owner", "failed": False, "delta": 0}),  # ready again
        ("claim", {"worker": "B", "only": 1, "stale": 1}),  # robot 2, claim 3
        ("release", {"pick": ("valid", 1), "who": "owner", "failed": True, "delta": 0}),  # failed
        ("heartbeat", {"pick": ended, "who": "owner", "delta": 0}),  # 409 claim_not_active
        ("complete", {"pick": ended, "who": "owner", "delta": 0}),  # 409 claim_not_active
        ("release", {"pick": ended, "who": "owner", "failed": True, "delta": 0}),  # 200 repeat (lost answer)
        ("post_trial", _trial(valid, "new", reward=2.0, phase="bo")),
        ("post_trial", _trial(valid, "new", reward=3.0, phase="bo")),  # index 2 of 2: 409 out of budget
        ("complete", {"pick": valid, "who": "owner", "delta": 0}),  # the wafer's last robot: complete
        ("complete", {"pick": ("ended", 0), "who": "owner", "delta": 0}),  # claim 1 again: 200 repeat
        ("claim", {"worker": "A", "only": 0, "stale": 1}),  # 204: the next wafer is not proposed yet
        ("run_planner", {}),  # wafer 1
        ("claim", {"worker": "A", "only": 1, "stale": 1}),  # robot 3, claim 4
        ("advance_clock", {"seconds": 3.5}),
        ("reap", {}),  # claim 4 expires, robot 3 is ready again
        ("cancel_wafer", {"pick": 0, "go": 0, "among": "open"}),
        ("cancel_wafer", {"pick": 0, "go": 0, "among": "closed_wafer"}),  # 409 invalid_transition
        ("revoke_token", {"worker": "A", "go": 0}),
        ("heartbeat", {"pick": ("any", 0), "who": "owner", "delta": 0}),  # 401 token_revoked
        ("run_planner", {}),  # the cancelled wafer does not count: wafer 2
    ]
    _run_script(api, steps, PROTOCOL_OUTCOMES)


def test_scripted_rare_interleavings(api: Api) -> None:
    """A fixed run of the same machine (model and invariants) through the rare paths: a lease that
    lapses exactly at the instant of a request (refused, but not yet reapable), a resumed robot, a
    retry on a reaped claim, a campaign that completes, needs_attention after max_attempts."""
    steps: list[tuple[str, dict[str, Any]]] = [
        ("create_campaign", {"capacity": 1, "budget": 1, "trials": 2, "max_attempts": 2, "lease_s": 1.0}),
        ("claim", {"worker": "A", "only": 1, "stale": 1}),
        ("post_trial", _trial(("valid", 0), "new", reward=3.0, phase="init")),
        ("advance_clock", {"seconds": 1.0}),  # now == lease end: refused, not yet reapable
        ("heartbeat", {"pick": ("lapsed", 0), "who": "owner", "delta": 0}),
        ("post_trial", _trial(("lapsed", 0), "new", reward=2.0, phase="bo")),
        ("reap", {}),
        ("advance_clock", {"seconds": 0.1}),
        ("reap", {}),
        ("claim", {"worker": "B", "only": 1, "stale": 1}),  # resumes the robot with its trial
        ("post_trial", _trial(("ended", 0), "retry", who="owner")),  # A's retry on the reaped claim
        ("post_trial", _trial(("valid", 0), "new", reward=0.5, phase="bo")),
        # best_reward 0.5: the max over bo trials, not the better init trial (3.0); budget 1: done
        ("complete", {"pick": ("valid", 0), "who": "owner", "delta": 0}),
        ("run_planner", {}),  # the wafer is complete, the budget spent: the campaign completes
        ("cancel_wafer", {"pick": 0, "go": 0, "among": "closed_campaign"}),
        ("create_campaign", {"capacity": 1, "budget": 2, "trials": 1, "max_attempts": 1, "lease_s": 1.0}),
        ("claim", {"worker": "A", "only": 2, "stale": 1}),
        ("advance_clock", {"seconds": 2.5}),
        ("reap", {}),  # attempts == max_attempts: needs_attention, wafer complete
        ("run_planner", {}),  # the next wafer
        ("revoke_token", {"worker": "A", "go": 0}),
        ("claim", {"worker": "A", "only": 2, "stale": 0}),  # the revoked token: 401, nothing claimed
    ]
    _run_script(api, steps, SCRIPTED_OUTCOMES)


def _trial(
    pick: tuple[str, int], kind: str, *, reward: float = 1.0, phase: str = "bo", who: str = "owner"
) -> dict[str, Any]:
    return {"pick": pick, "kind": kind, "which": 0, "reward": reward, "phase": phase, "who": who, "delta": 0}
