"""Use cases of campaigns: create (with its wafer 0), read, list, cancel, and the campaign's trial feed.

A campaign's later wafers are the planner's (``service.planning``); its wafers' transitions are
``service.wafers``'s. Every write here builds its answer inside its own transaction.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from service import planning, repository, views, wafers
from service.auth import Principal
from service.config import code_version
from service.context import ServiceContext
from service.models import Campaign
from service.schemas import (
    CampaignCreate,
    CampaignPublic,
    CampaignsPublic,
    CampaignStatus,
    TrialsPage,
    default_results_fidelity,
)

# ----------------------------------------------------------------------------- reads


def campaign_public(session: Session, campaign_id: int) -> CampaignPublic:
    """The campaign with its counts and best robot.

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    campaign = repository.get(session, Campaign, campaign_id)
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


def campaign_trials(session: Session, campaign_id: int, *, after: int, limit: int) -> TrialsPage:
    """One page of the campaign's trials with id above ``after``, in id order.

    ``next_cursor`` is the last returned id (``after`` itself when the page is empty), so a worker
    polling for its siblings' new trials passes it back as ``after``; a page shorter than ``limit``
    means it has caught up.

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    repository.get(session, Campaign, campaign_id)
    rows = repository.campaign_trials(session, campaign_id, after=after, limit=limit)
    items = [views.trial_public(t, m) for t, m in rows]
    return TrialsPage(items=items, next_cursor=items[-1].id if items else after)


# ----------------------------------------------------------------------------- writes


def create_campaign(ctx: ServiceContext, body: CampaignCreate, principal: Principal) -> CampaignPublic:
    """Create a campaign and its wafer 0 (proposed before the transaction, written in one).

    Raises:
        ProposalFailed: if the optimizer cannot draw the first wafer.
    """
    morphologies = planning.propose_morphologies(planning.first_wafer_plan(_campaign_row(body)))

    def write(session: Session) -> CampaignPublic:
        now = ctx.clock.now()
        campaign = _campaign_row(body)
        campaign.created_at = now
        session.add(campaign)
        session.flush()
        repository.add_event(
            session, campaign_id=campaign.id, kind="campaign_created", at=now, actor=principal.actor
        )
        planning.insert_wafer(
            session, campaign, index=0, morphologies=morphologies, now=now, actor=principal.actor
        )
        return campaign_public(session, campaign.id)

    return ctx.db.write(write)


def _campaign_row(body: CampaignCreate) -> Campaign:
    """A new campaign's row (not yet added to a session)."""
    return Campaign(
        name=body.name,
        strategy=body.strategy.value,
        status=CampaignStatus.ACTIVE.value,
        morphology_space=[p.model_dump() for p in body.morphology_space],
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
        evaluators=list(body.evaluators or []),
        max_failures=body.max_failures,
        results_fidelity=body.results_fidelity or default_results_fidelity(body.evaluators or []),
        sim_trials_per_robot=body.sim_trials_per_robot,
        nominal_dimensions_mm=dict(body.nominal_dimensions_mm or {}),
        fabrication_precision_mm=body.fabrication_precision_mm,
        notes=body.notes,
        code_version=code_version(),
    )


def cancel_campaign(ctx: ServiceContext, campaign_id: int, principal: Principal) -> CampaignPublic:
    """Cancel a campaign and every open wafer of it.

    Raises:
        CampaignNotFound, InvalidTransition: if it does not exist or is not active.
    """

    def write(session: Session) -> CampaignPublic:
        now = ctx.clock.now()
        campaign = repository.get(session, Campaign, campaign_id, lock=True)
        campaign.cancel(now)
        for wafer in repository.list_wafers(session, campaign_id):
            if wafer.status in [s.value for s in repository.OPEN_WAFER_STATES]:
                wafers.cancel_rows(session, wafer, now, "campaign cancelled", principal.actor)
        repository.add_event(
            session, campaign_id=campaign_id, kind="campaign_cancelled", at=now, actor=principal.actor
        )
        return campaign_public(session, campaign_id)

    return ctx.db.write(write)
