"""Rows -> documents: the boundary between ``service.models`` and the documents the service answers
with (``service.schemas``) or exports (``service.exports``)."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any, TypeVar

from pydantic import BaseModel

from service.models import ApiToken, Campaign, ControllerTrial, Robot, Wafer
from service.schemas import (
    BestRobot,
    CampaignCounts,
    CampaignPublic,
    CampaignSettings,
    RobotPublic,
    Strategy,
    TokenPublic,
    TrialPublic,
    WaferPublic,
    fidelity_of,
)

D = TypeVar("D", bound=BaseModel)


@functools.cache
def _field_names(model: type[BaseModel]) -> tuple[str, ...]:
    return tuple(model.model_fields)


def document(model: type[D], row: object, **fields: Any) -> D:
    """The document ``model`` of one row: every field not given in ``fields`` is the row's attribute of
    the same name (validated by the model).

    The one row -> document mapping of the service: the public documents below and the export
    documents of ``service.exports`` are all built with it.

    Raises:
        AttributeError: if the row has no attribute for a field that is not given.
    """
    values = {name: getattr(row, name) for name in _field_names(model) if name not in fields}
    return model.model_validate(values | fields)


def robot_public(robot: Robot) -> RobotPublic:
    """The wire form of a robot."""
    return document(RobotPublic, robot)


def wafer_public(wafer: Wafer, robots: Sequence[Robot]) -> WaferPublic:
    """The wire form of a wafer with its robots."""
    return document(WaferPublic, wafer, robots=[robot_public(r) for r in robots])


def trial_public(trial: ControllerTrial, morphology: Sequence[Any]) -> TrialPublic:
    """The wire form of a trial (with its robot's morphology and the fidelity of its provenance)."""
    return document(
        TrialPublic, trial, morphology=list(morphology), fidelity=fidelity_of(trial.provenance_kind)
    )


def campaign_public(
    campaign: Campaign, *, counts: dict[str, int], best: Robot | None, best_controller: list[float] | None
) -> CampaignPublic:
    """The wire form of a campaign with its counts and best robot."""
    best_model = None
    if best is not None and best.best_reward is not None:
        best_model = document(
            BestRobot, best, robot_id=best.id, controller=best_controller, reward=best.best_reward
        )
    return document(CampaignPublic, campaign, best=best_model, counts=CampaignCounts(**counts))


def campaign_settings(campaign: Campaign) -> CampaignSettings:
    """What a worker needs to tune one of the campaign's robots."""
    return document(
        CampaignSettings, campaign, contextual=campaign.strategy == Strategy.HPC_BBO_CONTEXTUAL.value
    )


def token_public(token: ApiToken, secret: str | None = None) -> TokenPublic:
    """The wire form of a token (the secret only right after creation)."""
    return document(TokenPublic, token, token=secret)
