"""Storing a controller trial: the controller check and the idempotent insert, shared by the worker
protocol (``claims.record_trial``) and the staff's manual trials (``robots.record_manual_trial``).

Both callers hold the lock that serialises posts on the robot (the claim row, or the robot row), so a
unique-key collision here is a retry, a conflict or a taken index, never a race.
"""

from __future__ import annotations

import uuid
from typing import Any

from sqlalchemy.orm import Session

from optimizer import Space
from service import repository
from service.context import ServiceContext
from service.errors import (
    ControllerOutOfSpace,
    EvaluatorNotAdmitted,
    IdempotencyConflict,
    TrialBudgetSpent,
    TrialIndexOutOfBudget,
    TrialIndexTaken,
)
from service.models import ControllerTrial
from service.schemas import (
    PROVENANCE_OF,
    check_controller,
    counts_toward_results,
    fidelity_of,
    optimizer_space,
    trial_budget,
)

#: Fields a retry must repeat exactly (the idempotency payload).
COMPARED = ("robot_id", "index", "controller", "reward", "phase", "provenance", "metrics", "wall_s")


def controller_space(ctx: ServiceContext, session: Session, campaign_id: int) -> Space:
    """The campaign's controller space, cached in the process (it is fixed when the campaign is made).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return ctx.campaign_setting(
        ("controller_space", campaign_id),
        lambda: optimizer_space(repository.controller_space(session, campaign_id)),
    )


def check_worker_budget(
    ctx: ServiceContext,
    session: Session,
    campaign_id: int,
    robot_id: int,
    index: int,
    provenance_kind: str,
    trial_id: uuid.UUID,
) -> None:
    """Refuse a worker's trial past the robot's budget (the campaign's budgets are cached per process,
    fixed when the campaign is made). Staff manual trials are not checked (docs/reliability.md).

    The index must be below ``trials_per_robot`` plus ``sim_trials_per_robot`` (the robot's indices are
    shared by its two fidelities). On a campaign with a sim pass each fidelity also has its own budget
    (``schemas.trial_budget``): the robot's other trials of this one's fidelity, counted under the
    claim's lock, must be fewer than it (a retry of a stored post, same ``trial_id``, is not counted
    against itself, so it still gets the stored row).

    Raises:
        TrialIndexOutOfBudget: ``detail`` holds the index and the budgets.
        TrialBudgetSpent: ``sim_budget_spent`` or ``physical_budget_spent``; ``detail`` holds the
            fidelity, the budget and the robot's count.
    """
    budget = ctx.campaign_setting(
        ("trials_per_robot", campaign_id), lambda: repository.trials_per_robot(session, campaign_id)
    )
    sim_budget = ctx.campaign_setting(
        ("sim_trials_per_robot", campaign_id),
        lambda: repository.sim_trials_per_robot(session, campaign_id),
    )
    if index >= budget + sim_budget:
        extra = f" + sim_trials_per_robot = {sim_budget}" if sim_budget else ""
        raise TrialIndexOutOfBudget(
            f"trial index {index} is past the campaign's budget: indices 0 to {budget + sim_budget - 1} "
            f"(trials_per_robot = {budget}{extra})",
            detail={"index": index, "trials_per_robot": budget}
            | ({"sim_trials_per_robot": sim_budget} if sim_budget else {}),
        )
    if sim_budget <= 0:
        return
    fidelity = fidelity_of(provenance_kind)
    limit, _counted = trial_budget(budget, sim_budget, fidelity)
    count = repository.robot_trial_count(session, robot_id, provenance_kind, besides=trial_id)
    if count < limit:
        return
    setting = "sim_trials_per_robot" if fidelity == "simulated" else "trials_per_robot"
    raise TrialBudgetSpent(
        f"robot {robot_id} already has its {count} {fidelity} trials ({setting} = {limit}); "
        + (
            "its sim pass is done: complete the claim"
            if fidelity == "simulated"
            else "its physical budget is spent: complete the claim"
        ),
        code="sim_budget_spent" if fidelity == "simulated" else "physical_budget_spent",
        detail={"fidelity": fidelity, setting: limit, "count": count},
    )


def check_provenance(ctx: ServiceContext, session: Session, campaign_id: int, provenance_kind: str) -> None:
    """Refuse a trial whose provenance (``sim`` or ``real``) no evaluator kind of the campaign produces:
    a simulated reward on a physical campaign's robot, or a stand's reward on a simulated campaign's
    (the campaign's ``evaluators``, cached per process, fixed when the campaign is made).

    Raises:
        EvaluatorNotAdmitted: ``detail`` holds the provenance and the admitted kinds.
    """
    admitted = ctx.campaign_setting(
        ("evaluators", campaign_id), lambda: repository.evaluators(session, campaign_id)
    )
    if any(PROVENANCE_OF[kind] == provenance_kind for kind in admitted):
        return
    raise EvaluatorNotAdmitted(
        f"campaign {campaign_id} admits trials from {', '.join(admitted)} evaluators only; "
        f"a trial of provenance {provenance_kind!r} is refused",
        detail={"provenance": provenance_kind, "evaluators": admitted},
    )


def results_fidelity(ctx: ServiceContext, session: Session, campaign_id: int) -> str:
    """Which trials the campaign's results use, ``physical`` or ``any`` (cached per process, fixed
    when the campaign is made).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return str(
        ctx.campaign_setting(
            ("results_fidelity", campaign_id),
            lambda: repository.results_fidelity(session, campaign_id),
        )
    )


def counts(ctx: ServiceContext, session: Session, campaign_id: int, provenance_kind: str) -> bool:
    """Whether a trial of ``provenance_kind`` counts toward the campaign's results (a robot's bests, the
    morphology model): its fidelity is the campaign's results fidelity, or the campaign uses ``any``.

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return counts_toward_results(provenance_kind, results_fidelity(ctx, session, campaign_id))


def checked_controller(space: Space, controller: list[float]) -> list[float]:
    """A controller checked against its campaign's space (length, finiteness, bounds).

    Raises:
        ControllerOutOfSpace: naming the first offending parameter (``detail``: its name, value and
            bounds).
    """
    try:
        return check_controller(space, controller)
    except ValueError as exc:
        detail = _offender(space, controller)
        if detail is None:
            raise ControllerOutOfSpace(str(exc)) from None
        raise ControllerOutOfSpace(
            f"controller parameter {detail['parameter']!r} is {detail['value']}, "
            f"outside [{detail['low']}, {detail['high']}]",
            detail=detail,
        ) from None


def _offender(space: Space, controller: list[float]) -> dict[str, Any] | None:
    """The first parameter the optimizer's check refuses on its own (``None`` for a wrong length)."""
    if len(controller) != space.dim:
        return None
    for value, p in zip(controller, space.params, strict=True):
        try:
            Space((p,)).validate([value])
        except ValueError:
            return {"parameter": p.name, "value": value, "low": p.low, "high": p.high}
    return None  # pragma: no cover - the whole point failed, so one parameter does


def match_stored(stored: ControllerTrial | None, fields: dict[str, Any]) -> ControllerTrial:
    """The stored trial a post collided with, if the post repeats it exactly.

    Raises:
        IdempotencyConflict: same ``trial_id``, different payload.
        TrialIndexTaken: no trial under this ``trial_id``, so the robot's index was taken.
    """
    if stored is None:
        raise TrialIndexTaken(f"robot {fields['robot_id']} already has a trial at index {fields['index']}")
    if all(getattr(stored, k) == fields[k] for k in COMPARED):
        return stored
    raise IdempotencyConflict(
        f"trial {fields['trial_id']} was already stored with a different payload",
        detail={"stored_id": stored.id},
    )


def insert_trial(
    session: Session, fields: dict[str, Any], *, counts: bool = True
) -> tuple[ControllerTrial, list[Any] | None]:
    """Insert a trial idempotently and count it on its robot (its reward in the robot's running
    ``best_reward_any`` only when it ``counts`` toward the campaign's results, :func:`counts`).

    One conditional INSERT (``ON CONFLICT DO NOTHING``) and one UPDATE of the robot on the fast path; only
    a collision reads the stored row.

    Returns:
        ``(row, morphology)``: ``morphology`` is the robot's when the trial is new, ``None`` when the
        same trial was already stored (``row`` is then the stored one).

    Raises:
        IdempotencyConflict, TrialIndexTaken.
    """
    new_id = repository.insert_trial_if_new(session, fields)
    if new_id is None:
        return match_stored(repository.find_trial(session, fields["trial_id"]), fields), None
    morphology = repository.count_trial(session, fields["robot_id"], fields["reward"], counts=counts)
    return ControllerTrial(id=new_id, **fields), morphology
