"""Use cases of planning: propose a campaign's wafers, and complete the campaign when its budget is spent.

This module is the one owner of "what the next wafer is". It runs off the request path: the
:class:`~service.planner.Planner` thread of every server process calls :func:`plan_pending`, which
plans each active campaign that has no open wafer. A proposal is

1. a read transaction that snapshots what the proposal depends on (:class:`PlanInput`: the campaign's
   settings and the (morphology, best reward) pairs of its done robots),
2. the morphology-level batch BO (``optimizer.propose_wafer``), outside any transaction,
3. a short write transaction that inserts the wafer after re-checking, under the campaign's row lock
   (SQLite: the database's write lock), that the campaign is still active, has no open wafer and that
   the wafer's index is still the next one.

Replicas coordinate through the database only: the re-check in (3) and UNIQUE(campaign_id, index) make
the second replica's insert a no-op, so each wafer is proposed exactly once. The proposal is a function
of the snapshot and of the seed of (campaign, wafer index), so two replicas that both computed it
computed the same wafer.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import datetime

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service import repository
from service.auth import SYSTEM_ACTOR
from service.context import ServiceContext
from service.errors import ProposalFailed
from service.models import Campaign, Robot, Wafer
from service.schemas import (
    CampaignStatus,
    RobotStatus,
    Strategy,
    WaferStatus,
    init_design,
    optimizer_space,
    ucb_settings,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanInput:
    """A snapshot of what a wafer's proposal depends on (read in one transaction)."""

    campaign_id: int
    index: int
    strategy: str
    morphology_space: list[dict[str, object]]
    ucb: dict[str, object]
    init_design: str
    wafer_capacity: int
    seed: int
    X_done: list[list[float]]
    y_done: list[float]


def wafer_rng(seed: int, index: int) -> np.random.Generator:
    """The generator of wafer ``index`` of a campaign seeded ``seed`` (independent streams per wafer)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def propose_morphologies(plan: PlanInput) -> list[list[float]]:
    """Call the optimizer for the K morphologies of a wafer (physical units, space order).

    Strategy ``random`` ignores the data: every wafer is a uniform draw.

    Raises:
        ProposalFailed: if the optimizer rejects its input or fails.
    """
    from optimizer.engine import propose_wafer

    space = optimizer_space(plan.morphology_space)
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
            init_design=init_design("random" if random_strategy else plan.init_design),
            ucb=ucb_settings(plan.ucb),
        )
        X = np.atleast_2d(space.validate(X))
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
        raise ProposalFailed(f"the optimizer could not propose wafer {plan.index}: {exc}") from exc
    if X.shape != (plan.wafer_capacity, space.dim):
        raise ProposalFailed(
            f"the optimizer returned shape {X.shape}, expected {(plan.wafer_capacity, space.dim)}"
        )
    return [[float(v) for v in row] for row in X]


def first_wafer_plan(campaign: Campaign) -> PlanInput:
    """The plan of a new campaign's wafer 0 (no data yet)."""
    return _plan_of(campaign, index=0, X_done=[], y_done=[])


def _plan_of(campaign: Campaign, *, index: int, X_done: list[list[float]], y_done: list[float]) -> PlanInput:
    """The plan of wafer ``index`` of ``campaign`` given the done robots' morphologies and rewards."""
    return PlanInput(
        campaign_id=campaign.id or 0,  # 0: a campaign not yet flushed (its wafer 0 is planned first)
        index=index,
        strategy=campaign.strategy,
        morphology_space=list(campaign.morphology_space),
        ucb=dict(campaign.ucb),
        init_design=campaign.init_design,
        wafer_capacity=campaign.wafer_capacity,
        seed=campaign.seed,
        X_done=X_done,
        y_done=y_done,
    )


def insert_wafer(
    session: Session,
    campaign: Campaign,
    *,
    index: int,
    morphologies: list[list[float]],
    now: datetime,
    actor: str,
) -> Wafer:
    """Write one proposed wafer and its robots (the caller's transaction); auto-fabricate if set."""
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
    repository.add_wafer_event(session, wafer, "wafer_proposed", at=now, actor=actor, index=index)
    if campaign.auto_fabricate:
        wafer.order(now, "auto-fabricated")
        for robot in robots:
            robot.fabricate(now, defective=False)
        wafer.fabricate(now)
        repository.add_wafer_event(
            session, wafer, "wafer_fabricated", at=now, actor=SYSTEM_ACTOR, defective_slots=[], auto=True
        )
    return wafer


def _plan_input(session: Session, campaign_id: int) -> PlanInput | bool | None:
    """What the next proposal needs, ``True`` if the budget is spent, ``None`` if nothing is to do."""
    campaign = repository.get(session, Campaign, campaign_id)
    if campaign.status != CampaignStatus.ACTIVE.value or repository.open_wafer_count(session, campaign_id):
        return None
    if repository.complete_wafer_count(session, campaign_id) >= campaign.wafer_budget:
        return True
    X, y = repository.done_observations(session, campaign_id)
    return _plan_of(campaign, index=repository.next_wafer_index(session, campaign_id), X_done=X, y_done=y)


def plan_next_wafer(ctx: ServiceContext, campaign_id: int) -> int | None:
    """Propose the campaign's next wafer, or complete the campaign once its wafer budget is spent.

    Safe to call any number of times from any replica: it does nothing while a wafer is open, and the
    write re-checks under the campaign lock, so a wafer is proposed once.

    Returns:
        The new wafer's id, or ``None`` if nothing was proposed.

    Raises:
        ProposalFailed: if the optimizer fails (nothing is written; the planner retries later).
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
        campaign = repository.get(session, Campaign, campaign_id, lock=True)
        if (
            campaign.status != CampaignStatus.ACTIVE.value
            or repository.open_wafer_count(session, campaign_id)
            or repository.next_wafer_index(session, campaign_id) != plan.index
        ):
            return None  # someone else planned: their wafer stands
        try:
            with session.begin_nested():
                wafer = insert_wafer(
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


def _complete_campaign(session: Session, campaign_id: int, now: datetime) -> None:
    campaign = repository.get(session, Campaign, campaign_id, lock=True)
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


def pending_campaigns(ctx: ServiceContext) -> list[int]:
    """Active campaigns with no open wafer: each needs its next wafer, or to be completed."""
    return ctx.db.read(repository.active_campaigns_needing_plan)


def plan_pending(ctx: ServiceContext, *, skip: frozenset[int] = frozenset()) -> tuple[int, list[int]]:
    """Plan every active campaign that has no open wafer (one pass of the planner).

    Args:
        ctx: The process's runtime.
        skip: Campaigns not to try in this pass (their optimizer failed recently).

    Returns:
        ``(proposed, failed)``: the number of wafers this pass proposed and the campaigns whose
        optimizer failed (logged; nothing was written for them).
    """
    proposed, failed = 0, []
    for campaign_id in pending_campaigns(ctx):
        if campaign_id in skip:
            continue
        try:
            if plan_next_wafer(ctx, campaign_id) is not None:
                proposed += 1
        except ProposalFailed as exc:
            log.error("campaign %d: %s (will retry)", campaign_id, exc.message)
            failed.append(campaign_id)
    return proposed, failed
