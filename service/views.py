"""Row → wire-schema converters (the boundary between ``service.models`` and ``service.schemas``)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from service.models import ApiToken, Campaign, ControllerTrial, Robot, Wafer
from service.schemas import (
    BestRobot,
    CampaignCounts,
    CampaignPublic,
    CampaignSettings,
    ParamSpec,
    RobotPublic,
    Strategy,
    TokenPublic,
    TrialPublic,
    UcbSpec,
    WaferPublic,
)


def _floats(values: Sequence[Any]) -> list[float]:
    return [float(v) for v in values]


def robot_public(robot: Robot) -> RobotPublic:
    """The wire form of a robot."""
    return RobotPublic(
        id=robot.id,
        wafer_id=robot.wafer_id,
        campaign_id=robot.campaign_id,
        slot=robot.slot,
        morphology=_floats(robot.morphology),
        status=robot.status,
        attempts=robot.attempts,
        best_reward=robot.best_reward,
        best_reward_any=robot.best_reward_any,
        best_trial_id=robot.best_trial_id,
        n_trials=robot.n_trials,
        claimed_by=robot.claimed_by,
    )


def wafer_public(wafer: Wafer, robots: Sequence[Robot]) -> WaferPublic:
    """The wire form of a wafer with its robots."""
    return WaferPublic(
        id=wafer.id,
        campaign_id=wafer.campaign_id,
        index=wafer.index,
        status=wafer.status,
        robots=[robot_public(r) for r in robots],
        notes=wafer.notes,
        proposed_at=wafer.proposed_at,
        ordered_at=wafer.ordered_at,
        fabricated_at=wafer.fabricated_at,
        completed_at=wafer.completed_at,
        cancelled_at=wafer.cancelled_at,
    )


def trial_public(trial: ControllerTrial, morphology: Sequence[Any]) -> TrialPublic:
    """The wire form of a trial (with its robot's morphology)."""
    return TrialPublic(
        id=trial.id,
        trial_id=trial.trial_id,
        robot_id=trial.robot_id,
        campaign_id=trial.campaign_id,
        index=trial.index,
        controller=_floats(trial.controller),
        morphology=_floats(morphology),
        reward=trial.reward,
        phase=trial.phase,
        provenance=trial.provenance,
        metrics=trial.metrics,
        wall_s=trial.wall_s,
        worker=trial.worker,
        created_at=trial.created_at,
    )


def spaces(campaign: Campaign) -> tuple[list[ParamSpec], list[ParamSpec]]:
    """The campaign's (morphology, controller) spaces as wire models."""
    return (
        [ParamSpec.model_validate(p) for p in campaign.morphology_space],
        [ParamSpec.model_validate(p) for p in campaign.controller_space],
    )


def campaign_public(
    campaign: Campaign, *, counts: dict[str, int], best: Robot | None, best_controller: list[float] | None
) -> CampaignPublic:
    """The wire form of a campaign with its counts and best robot."""
    morphology_space, controller_space = spaces(campaign)
    best_model = None
    if best is not None and best.best_reward is not None:
        best_model = BestRobot(
            robot_id=best.id,
            morphology=_floats(best.morphology),
            controller=best_controller,
            reward=best.best_reward,
        )
    return CampaignPublic(
        id=campaign.id,
        name=campaign.name,
        strategy=campaign.strategy,
        status=campaign.status,
        morphology_space=morphology_space,
        controller_space=controller_space,
        wafer_capacity=campaign.wafer_capacity,
        wafer_budget=campaign.wafer_budget,
        trials_per_robot=campaign.trials_per_robot,
        n_init_controllers=campaign.n_init_controllers,
        init_design=campaign.init_design,
        ucb=UcbSpec.model_validate(campaign.ucb),
        seed=campaign.seed,
        auto_fabricate=campaign.auto_fabricate,
        lease_s=campaign.lease_s,
        max_attempts=campaign.max_attempts,
        notes=campaign.notes,
        best=best_model,
        counts=CampaignCounts(**counts),
        created_at=campaign.created_at,
        completed_at=campaign.completed_at,
    )


def campaign_settings(campaign: Campaign) -> CampaignSettings:
    """What a worker needs to tune one of the campaign's robots."""
    morphology_space, controller_space = spaces(campaign)
    return CampaignSettings(
        id=campaign.id,
        strategy=campaign.strategy,
        morphology_space=morphology_space,
        controller_space=controller_space,
        trials_per_robot=campaign.trials_per_robot,
        n_init_controllers=campaign.n_init_controllers,
        ucb=UcbSpec.model_validate(campaign.ucb),
        seed=campaign.seed,
        contextual=campaign.strategy == Strategy.HPC_BBO_CONTEXTUAL.value,
    )


def token_public(token: ApiToken, secret: str | None = None) -> TokenPublic:
    """The wire form of a token (the secret only right after creation)."""
    return TokenPublic(
        id=token.id,
        name=token.name,
        role=token.role,
        created_at=token.created_at,
        revoked_at=token.revoked_at,
        expires_at=token.expires_at,
        token=secret,
    )
