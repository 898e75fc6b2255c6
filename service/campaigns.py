"""Use cases of campaigns and wafers: create, plan the next wafer, order, fabricate, cancel, read.

Planning (the morphology-level batch BO) runs outside any transaction: a read transaction gathers the
campaign's (morphology, best reward) pairs, ``optimizer.propose_wafer`` computes the K morphologies,
and a short write transaction inserts the wafer after re-checking, under the campaign's row lock
(SQLite: the database write lock), that no other request or replica already did. UNIQUE(campaign_id,
index) is the backstop, so the next wafer is proposed exactly once.
"""

from __future__ import annotations

import csv
import io
import logging
from dataclasses import dataclass
from importlib import metadata
from typing import Any

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service import repository, views
from service.auth import Principal
from service.context import ServiceContext
from service.errors import CampaignClosed, InvalidInput, ProposalFailed, SlotOutOfRange
from service.models import Campaign, Robot, Wafer
from service.schemas import (
    CampaignCreate,
    CampaignPublic,
    CampaignsPublic,
    CampaignStatus,
    FabricationReport,
    RobotStatus,
    Strategy,
    WaferCancel,
    WaferOrder,
    WaferPublic,
    WafersPublic,
    WaferStatus,
)

log = logging.getLogger(__name__)

#: Actor name of changes the server makes on its own (planning, reaping, auto-fabrication).
SYSTEM_ACTOR = "system"


def code_version() -> str:
    """The installed fabloop version (stored with each campaign and in exports)."""
    try:
        return metadata.version("fabloop")
    except metadata.PackageNotFoundError:  # pragma: no cover - running from a bare checkout
        return "unknown"


# ----------------------------------------------------------------------------- proposals


@dataclass(frozen=True)
class PlanInput:
    """A snapshot of what the next wafer's proposal depends on (read in one transaction)."""

    campaign_id: int
    index: int
    strategy: str
    morphology_space: list[dict[str, Any]]
    ucb: dict[str, Any]
    init_design: str
    wafer_capacity: int
    seed: int
    X_done: list[list[float]]
    y_done: list[float]


def wafer_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of wafer ``index`` of a campaign seeded ``seed`` (independent streams per wafer)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def propose_morphologies(plan: PlanInput) -> list[list[float]]:
    """Call the optimizer for the K morphologies of the next wafer (physical units, space order).

    Strategy ``random`` ignores the data: every wafer is a uniform draw.

    Raises:
        ProposalFailed: if the optimizer rejects its input or fails.
    """
    from optimizer.engine import propose_wafer
    from optimizer.settings import UcbSettings
    from optimizer.space import Space

    space = Space.from_dicts(plan.morphology_space)
    random_strategy = plan.strategy == Strategy.RANDOM.value
    X_done = np.asarray(plan.X_done, dtype=float).reshape(-1, space.dim)
    y_done = np.asarray(plan.y_done, dtype=float)
    if random_strategy:
        X_done, y_done = X_done[:0], y_done[:0]
    try:
        X = propose_wafer(
            space=space,
            X_done=X_done,
            y_done=y_done,
            K=plan.wafer_capacity,
            rng=wafer_rng(plan.seed, plan.index),
            init_design="random" if random_strategy else plan.init_design,  # type: ignore[arg-type]
            ucb=UcbSettings.from_dict(plan.ucb),
        )
        X = np.atleast_2d(space.validate(X))
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
        raise ProposalFailed(f"the optimizer could not propose wafer {plan.index}: {exc}") from exc
    if X.shape != (plan.wafer_capacity, space.dim):
        raise ProposalFailed(
            f"the optimizer returned shape {X.shape}, expected {(plan.wafer_capacity, space.dim)}"
        )
    return [[float(v) for v in row] for row in X]


def _insert_wafer(
    session: Session, campaign: Campaign, *, index: int, morphologies: list[list[float]], now: Any, actor: str
) -> Wafer:
    """Write one proposed wafer and its robots (one transaction with the caller); auto-fabricate if set."""
    wafer = Wafer(
        campaign_id=campaign.id, index=index, status=WaferStatus.PROPOSED.value, notes="", proposed_at=now
    )
    session.add(wafer)
    session.flush()
    robots = [
        Robot(
            wafer_id=wafer.id,
            campaign_id=campaign.id,
            slot=slot,
            morphology=morphology,
            status=RobotStatus.AWAITING_FABRICATION.value,
            attempts=0,
            epoch=0,
            n_trials=0,
        )
        for slot, morphology in enumerate(morphologies)
    ]
    session.add_all(robots)
    session.flush()
    repository.add_event(
        session,
        campaign_id=campaign.id,
        kind="wafer_proposed",
        at=now,
        actor=actor,
        wafer_id=wafer.id,
        index=index,
    )
    if campaign.auto_fabricate:
        wafer.order(now, "auto-fabricated")
        for robot in robots:
            robot.fabricate(now, defective=False)
        wafer.fabricate(now)
        repository.add_event(
            session,
            campaign_id=campaign.id,
            kind="wafer_fabricated",
            at=now,
            actor=SYSTEM_ACTOR,
            wafer_id=wafer.id,
            defective_slots=[],
            auto=True,
        )
    return wafer


def _plan_input(session: Session, campaign_id: int) -> PlanInput | bool | None:
    """What the next proposal needs, ``True`` if the budget is spent, ``None`` if nothing is to do."""
    campaign = repository.get_campaign(session, campaign_id)
    if campaign.status != CampaignStatus.ACTIVE.value or repository.open_wafer_count(session, campaign_id):
        return None
    if repository.complete_wafer_count(session, campaign_id) >= campaign.wafer_budget:
        return True
    X, y = repository.done_observations(session, campaign_id)
    return PlanInput(
        campaign_id=campaign.id,
        index=repository.next_wafer_index(session, campaign_id),
        strategy=campaign.strategy,
        morphology_space=list(campaign.morphology_space),
        ucb=dict(campaign.ucb),
        init_design=campaign.init_design,
        wafer_capacity=campaign.wafer_capacity,
        seed=campaign.seed,
        X_done=X,
        y_done=y,
    )


def plan_next_wafer(ctx: ServiceContext, campaign_id: int) -> int | None:
    """Propose the campaign's next wafer, or complete the campaign once its wafer budget is spent.

    Safe to call any number of times from any replica: it does nothing while a wafer is open, and the
    write re-checks under the campaign lock, so a wafer is proposed once.

    Returns:
        The new wafer's id, or ``None`` if nothing was proposed.

    Raises:
        ProposalFailed: if the optimizer fails (nothing is written; the reaper retries later).
    """
    plan = ctx.db.read(lambda s: _plan_input(s, campaign_id))
    if plan is None:
        return None
    if plan is True:
        ctx.db.write(lambda s: _complete_campaign(s, campaign_id, ctx.clock.now()))
        return None
    assert isinstance(plan, PlanInput)
    morphologies = propose_morphologies(plan)

    def write(session: Session) -> int | None:
        campaign = repository.get_campaign(session, campaign_id, lock=True)
        if (
            campaign.status != CampaignStatus.ACTIVE.value
            or repository.open_wafer_count(session, campaign_id)
            or repository.next_wafer_index(session, campaign_id) != plan.index
        ):
            return None  # someone else planned: their wafer stands
        try:
            with session.begin_nested():
                wafer = _insert_wafer(
                    session,
                    campaign,
                    index=plan.index,
                    morphologies=morphologies,
                    now=ctx.clock.now(),
                    actor=SYSTEM_ACTOR,
                )
        except IntegrityError:
            return None  # UNIQUE(campaign_id, index): another replica won the race
        return wafer.id

    return ctx.db.write(write)


def _complete_campaign(session: Session, campaign_id: int, now: Any) -> None:
    campaign = repository.get_campaign(session, campaign_id, lock=True)
    if campaign.status != CampaignStatus.ACTIVE.value or repository.open_wafer_count(session, campaign_id):
        return
    if repository.complete_wafer_count(session, campaign_id) < campaign.wafer_budget:
        return
    campaign.complete(now)
    best = repository.best_robot(session, campaign_id)
    repository.add_event(
        session,
        campaign_id=campaign_id,
        kind="campaign_completed",
        at=now,
        actor=SYSTEM_ACTOR,
        robot_id=best.id if best else None,
        best_reward=best.best_reward if best else None,
    )


def plan_stuck_campaigns(ctx: ServiceContext) -> int:
    """Plan every active campaign that has no open wafer (run by the reaper after a crash).

    Returns:
        Number of wafers proposed.
    """
    proposed = 0
    for campaign_id in ctx.db.read(repository.active_campaigns_needing_plan):
        try:
            if plan_next_wafer(ctx, campaign_id) is not None:
                proposed += 1
        except ProposalFailed as exc:
            log.error("campaign %d: %s", campaign_id, exc.message)
    return proposed


def after_wafer_terminal(session: Session, wafer_id: int, now: Any, actor: str) -> int | None:
    """Complete the wafer if every robot of it is terminal (caller's transaction).

    Locks the campaign row first, so concurrent completions of the wafer's last robots serialise and
    exactly one of them sees the wafer finished.

    Returns:
        The campaign id if the wafer completed (the caller then plans the next wafer), else ``None``.
    """
    wafer = repository.get_wafer(session, wafer_id)
    repository.get_campaign(session, wafer.campaign_id, lock=True)
    session.refresh(wafer)
    if wafer.status not in (WaferStatus.FABRICATED.value, WaferStatus.TESTING.value):
        return None
    if repository.unfinished_robot_count(session, wafer_id):
        return None
    wafer.complete(now)
    repository.add_event(
        session, campaign_id=wafer.campaign_id, kind="wafer_completed", at=now, actor=actor, wafer_id=wafer.id
    )
    return wafer.campaign_id


def plan_quietly(ctx: ServiceContext, campaign_id: int | None) -> None:
    """Plan after a state change; an optimizer failure is logged, not raised (the reaper retries)."""
    if campaign_id is None:
        return
    try:
        plan_next_wafer(ctx, campaign_id)
    except ProposalFailed as exc:
        log.error("campaign %d: %s (will retry)", campaign_id, exc.message)


# ----------------------------------------------------------------------------- campaigns


def create_campaign(ctx: ServiceContext, body: CampaignCreate, principal: Principal) -> CampaignPublic:
    """Create a campaign and propose its wafer 0 (one transaction).

    Raises:
        ProposalFailed: if the optimizer cannot draw the first wafer.
    """
    morphology_space = [p.model_dump() for p in body.morphology_space]
    plan = PlanInput(
        campaign_id=0,
        index=0,
        strategy=body.strategy.value,
        morphology_space=morphology_space,
        ucb=body.ucb.model_dump(),
        init_design=body.init_design,
        wafer_capacity=body.wafer_capacity,
        seed=body.seed,
        X_done=[],
        y_done=[],
    )
    morphologies = propose_morphologies(plan)

    def write(session: Session) -> int:
        now = ctx.clock.now()
        campaign = Campaign(
            name=body.name,
            strategy=body.strategy.value,
            status=CampaignStatus.ACTIVE.value,
            morphology_space=morphology_space,
            controller_space=[p.model_dump() for p in body.controller_space],
            ucb=body.ucb.model_dump(),
            wafer_capacity=body.wafer_capacity,
            wafer_budget=body.wafer_budget,
            trials_per_robot=body.trials_per_robot,
            n_init_controllers=body.n_init_controllers,
            init_design=body.init_design,
            seed=body.seed,
            auto_fabricate=body.auto_fabricate,
            lease_s=body.lease_s,
            max_attempts=body.max_attempts,
            notes=body.notes,
            code_version=code_version(),
            created_at=now,
        )
        session.add(campaign)
        session.flush()
        repository.add_event(
            session, campaign_id=campaign.id, kind="campaign_created", at=now, actor=principal.actor
        )
        _insert_wafer(session, campaign, index=0, morphologies=morphologies, now=now, actor=principal.actor)
        return campaign.id

    campaign_id = ctx.db.write(write)
    return ctx.db.read(lambda s: campaign_public(s, campaign_id))


def campaign_public(session: Session, campaign_id: int) -> CampaignPublic:
    """The campaign with its counts and best robot.

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    campaign = repository.get_campaign(session, campaign_id)
    best = repository.best_robot(session, campaign_id)
    controller = None
    if best is not None and best.best_trial_id is not None:
        trial = repository.find_trial(session, best.best_trial_id)
        controller = [float(v) for v in trial.controller] if trial is not None else None
    return views.campaign_public(
        campaign,
        counts=repository.campaign_counts(session, campaign_id),
        best=best,
        best_controller=controller,
    )


def list_campaigns(session: Session, *, after: int | None, limit: int) -> CampaignsPublic:
    """One page of campaigns, newest first (``after`` is the previous page's ``next_cursor``)."""
    rows = repository.list_campaigns(session, before=after, limit=limit)
    items = [campaign_public(session, c.id) for c in rows]
    return CampaignsPublic(items=items, next_cursor=rows[-1].id if len(rows) == limit else None)


def cancel_campaign(ctx: ServiceContext, campaign_id: int, principal: Principal) -> CampaignPublic:
    """Cancel a campaign and every open wafer of it.

    Raises:
        CampaignNotFound, InvalidTransition: if it does not exist or is not active.
    """

    def write(session: Session) -> None:
        now = ctx.clock.now()
        campaign = repository.get_campaign(session, campaign_id, lock=True)
        campaign.cancel(now)
        for wafer in repository.list_wafers(session, campaign_id):
            if wafer.status in [s.value for s in repository.OPEN_WAFER_STATES]:
                _cancel_wafer_rows(session, wafer, now, "campaign cancelled", principal.actor)
        repository.add_event(
            session, campaign_id=campaign_id, kind="campaign_cancelled", at=now, actor=principal.actor
        )

    ctx.db.write(write)
    return ctx.db.read(lambda s: campaign_public(s, campaign_id))


# ----------------------------------------------------------------------------- wafers


def wafer_public(session: Session, wafer_id: int) -> WaferPublic:
    """The wafer with its robots.

    Raises:
        WaferNotFound: if there is no such wafer.
    """
    wafer = repository.get_wafer(session, wafer_id)
    return views.wafer_public(wafer, repository.robots_of_wafers(session, [wafer.id])[wafer.id])


def list_wafers(session: Session, campaign_id: int) -> WafersPublic:
    """Every wafer of the campaign, by index, with robots."""
    repository.get_campaign(session, campaign_id)
    wafers = repository.list_wafers(session, campaign_id)
    robots = repository.robots_of_wafers(session, [w.id for w in wafers])
    return WafersPublic(items=[views.wafer_public(w, robots[w.id]) for w in wafers])


def _open_campaign(session: Session, campaign_id: int) -> Campaign:
    campaign = repository.get_campaign(session, campaign_id, lock=True)
    if campaign.status != CampaignStatus.ACTIVE.value:
        raise CampaignClosed(f"campaign {campaign_id} is {campaign.status}")
    return campaign


def order_wafer(ctx: ServiceContext, wafer_id: int, body: WaferOrder, principal: Principal) -> WaferPublic:
    """Staff place the order of a proposed wafer.

    Raises:
        WaferNotFound, CampaignClosed, InvalidTransition.
    """

    def write(session: Session) -> None:
        now = ctx.clock.now()
        wafer = repository.get_wafer(session, wafer_id)
        _open_campaign(session, wafer.campaign_id)
        wafer = repository.get_wafer(session, wafer_id, lock=True)
        wafer.order(now, body.notes)
        repository.add_event(
            session,
            campaign_id=wafer.campaign_id,
            kind="wafer_ordered",
            at=now,
            actor=principal.actor,
            wafer_id=wafer.id,
            notes=body.notes,
        )

    ctx.db.write(write)
    return ctx.db.read(lambda s: wafer_public(s, wafer_id))


def record_fabrication(
    ctx: ServiceContext, wafer_id: int, body: FabricationReport, principal: Principal
) -> WaferPublic:
    """Staff record an ordered wafer's arrival; defective slots are left out of the model.

    Raises:
        WaferNotFound, CampaignClosed, InvalidTransition, SlotOutOfRange.
    """

    def write(session: Session) -> int | None:
        now = ctx.clock.now()
        wafer = repository.get_wafer(session, wafer_id)
        _open_campaign(session, wafer.campaign_id)
        wafer = repository.get_wafer(session, wafer_id, lock=True)
        robots = repository.robots_of_wafers(session, [wafer.id])[wafer.id]
        slots = {r.slot for r in robots}
        unknown = sorted(set(body.defective_slots) - slots)
        if unknown:
            raise SlotOutOfRange(
                f"wafer {wafer_id} has slots {sorted(slots)}; {unknown} are not among them",
                detail={"unknown_slots": unknown},
            )
        wafer.fabricate(now, body.notes)
        for robot in robots:
            robot.fabricate(now, defective=robot.slot in body.defective_slots)
        repository.add_event(
            session,
            campaign_id=wafer.campaign_id,
            kind="wafer_fabricated",
            at=now,
            actor=principal.actor,
            wafer_id=wafer.id,
            defective_slots=body.defective_slots,
        )
        session.flush()
        return after_wafer_terminal(session, wafer.id, now, principal.actor)  # all defective: done at once

    plan_quietly(ctx, ctx.db.write(write))
    return ctx.db.read(lambda s: wafer_public(s, wafer_id))


def _cancel_wafer_rows(session: Session, wafer: Wafer, now: Any, reason: str, actor: str) -> None:
    """Cancel a wafer: end its active claims, fail its unfinished robots (caller's transaction)."""
    for claim in repository.active_claims_of_wafer(session, wafer.id):
        claim.release(now, f"wafer cancelled: {reason}" if reason else "wafer cancelled")
    for robot in repository.robots_of_wafers(session, [wafer.id])[wafer.id]:
        if robot.status in (RobotStatus.AWAITING_FABRICATION, RobotStatus.READY, RobotStatus.CLAIMED):
            robot.fail(now)
    wafer.cancel(now, reason)
    repository.add_event(
        session,
        campaign_id=wafer.campaign_id,
        kind="wafer_cancelled",
        at=now,
        actor=actor,
        wafer_id=wafer.id,
        reason=reason,
    )


def cancel_wafer(ctx: ServiceContext, wafer_id: int, body: WaferCancel, principal: Principal) -> WaferPublic:
    """Staff cancel a wafer that is not complete; its unfinished robots fail, and the next wafer is
    proposed from the data so far (a cancelled wafer does not count against the budget).

    Raises:
        WaferNotFound, CampaignClosed, InvalidTransition.
    """

    def write(session: Session) -> int:
        now = ctx.clock.now()
        wafer = repository.get_wafer(session, wafer_id)
        _open_campaign(session, wafer.campaign_id)
        wafer = repository.get_wafer(session, wafer_id, lock=True)
        _cancel_wafer_rows(session, wafer, now, body.reason, principal.actor)
        return wafer.campaign_id

    plan_quietly(ctx, ctx.db.write(write))
    return ctx.db.read(lambda s: wafer_public(s, wafer_id))


def order_sheet(session: Session, wafer_id: int, fmt: str) -> tuple[str, str]:
    """The order sheet of a wafer: one row per slot, morphology in physical units.

    Returns:
        ``(body, media_type)``: CSV (``text/csv``) or JSON.

    Raises:
        WaferNotFound, InvalidInput.
    """
    import json

    wafer = repository.get_wafer(session, wafer_id)
    campaign = repository.get_campaign(session, wafer.campaign_id)
    robots = repository.robots_of_wafers(session, [wafer.id])[wafer.id]
    params = campaign.morphology_space
    if fmt == "json":
        doc = {
            "campaign_id": campaign.id,
            "campaign_name": campaign.name,
            "wafer_id": wafer.id,
            "wafer_index": wafer.index,
            "status": wafer.status,
            "parameters": params,
            "robots": [
                {
                    "slot": r.slot,
                    "robot_id": r.id,
                    "status": r.status,
                    "morphology": {p["name"]: float(v) for p, v in zip(params, r.morphology)},
                }
                for r in robots
            ],
        }
        return json.dumps(doc, indent=2), "application/json"
    if fmt != "csv":
        raise InvalidInput(f"format must be csv or json, got {fmt!r}", code="invalid_format")
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    header = ["campaign_id", "wafer_index", "slot", "robot_id", "status"]
    header += [f"{p['name']} [{p['unit']}]" if p.get("unit") else p["name"] for p in params]
    writer.writerow(header)
    for r in robots:
        writer.writerow(
            [campaign.id, wafer.index, r.slot, r.id, r.status, *(repr(float(v)) for v in r.morphology)]
        )
    return buf.getvalue(), "text/csv"
