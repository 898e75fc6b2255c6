"""Routes of robots: read, list trials, post a manual real-stand trial, return one to service, mark one
broken."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from service import robots
from service.api.deps import AnyRole, CtxDep, Limit, RobotId, StaffRole, Start, errors
from service.schemas import (
    PAGE_MAX,
    ManualTrial,
    RobotBroken,
    RobotPublic,
    RobotReturn,
    TrialPublic,
    TrialsPage,
)

router = APIRouter(prefix="/api/v1/robots", tags=["robots"])


@router.get("/{robot_id}", response_model=RobotPublic, responses=errors(404))
def get_robot(robot_id: RobotId, ctx: CtxDep, _: AnyRole) -> RobotPublic:
    """One robot."""
    return ctx.db.read(lambda s: robots.robot_public(s, robot_id))


@router.get("/{robot_id}/trials", response_model=TrialsPage, responses=errors(404))
def list_robot_trials(
    robot_id: RobotId, ctx: CtxDep, _: AnyRole, start: Start = 0, limit: Limit = PAGE_MAX
) -> TrialsPage:
    """The robot's trials by index, a page at a time (pass ``next_cursor`` as ``start``)."""
    return ctx.db.read(lambda s: robots.robot_trials(s, robot_id, start=start, limit=limit))


@router.post(
    "/{robot_id}/trials",
    status_code=status.HTTP_201_CREATED,
    response_model=TrialPublic,
    responses={
        **errors(403, 404, 409),
        200: {"model": TrialPublic, "description": "Retry of a stored trial"},
    },
)
def post_manual_trial(
    robot_id: RobotId, body: ManualTrial, ctx: CtxDep, principal: StaffRole, response: Response
) -> TrialPublic:
    """Staff post a trial run by hand on a real test stand (provenance ``real``)."""
    trial, created = robots.record_manual_trial(ctx, principal, robot_id, body)
    if not created:
        response.status_code = status.HTTP_200_OK
    return trial


@router.post("/{robot_id}/return", response_model=RobotPublic, responses=errors(403, 404, 409))
def return_to_service(robot_id: RobotId, body: RobotReturn, ctx: CtxDep, principal: StaffRole) -> RobotPublic:
    """Return a ``needs_attention`` robot to service (ready, counts reset), with the reason."""
    return robots.return_to_service(ctx, principal, robot_id, body)


@router.post("/{robot_id}/broken", response_model=RobotPublic, responses=errors(403, 404, 409))
def mark_broken(robot_id: RobotId, body: RobotBroken, ctx: CtxDep, principal: StaffRole) -> RobotPublic:
    """Mark a robot broken during testing (its trials kept; the wafer goes on without it), with the reason."""
    return robots.mark_broken(ctx, principal, robot_id, body)
