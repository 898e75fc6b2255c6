"""Routes of the worker protocol: claim, heartbeat, post a trial, complete, release."""

from __future__ import annotations

from fastapi import APIRouter, Response, status

from service import claims
from service.api.deps import ClaimId, CtxDep, WorkerRole, errors
from service.schemas import (
    ClaimComplete,
    ClaimGranted,
    ClaimRelease,
    ClaimRequest,
    Heartbeat,
    LeaseStatus,
    RobotPublic,
    TrialPublic,
    TrialReport,
)

router = APIRouter(prefix="/api/v1/claims", tags=["claims"])


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=ClaimGranted,
    responses={**errors(403, 409, 429), 204: {"description": "No robot is ready"}},
)
def claim_robot(
    ctx: CtxDep, principal: WorkerRole, body: ClaimRequest | None = None
) -> ClaimGranted | Response:
    """Claim the next ready robot: its campaign settings, a lease with a fencing epoch, its trials so far."""
    granted = claims.claim_robot(ctx, principal, body)
    if granted is None:
        return Response(status_code=status.HTTP_204_NO_CONTENT)
    return granted


@router.post("/{claim_id}/heartbeat", response_model=LeaseStatus, responses=errors(403, 404, 409))
def heartbeat(claim_id: ClaimId, body: Heartbeat, ctx: CtxDep, principal: WorkerRole) -> LeaseStatus:
    """Extend the claim's lease (409 when the epoch is stale or the lease lapsed: stop working)."""
    return claims.heartbeat(ctx, principal, claim_id, body)


@router.post(
    "/{claim_id}/trials",
    status_code=status.HTTP_201_CREATED,
    response_model=TrialPublic,
    responses={
        **errors(403, 404, 409),
        200: {"model": TrialPublic, "description": "Retry of a stored trial"},
    },
)
def post_trial(
    claim_id: ClaimId, body: TrialReport, ctx: CtxDep, principal: WorkerRole, response: Response
) -> TrialPublic:
    """Post one controller trial (idempotent by ``trial_id``: a retry answers 200 with the stored row)."""
    trial, created = claims.record_trial(ctx, principal, claim_id, body)
    if not created:
        response.status_code = status.HTTP_200_OK
    return trial


@router.post("/{claim_id}/complete", response_model=RobotPublic, responses=errors(403, 404, 409))
def complete(claim_id: ClaimId, body: ClaimComplete, ctx: CtxDep, principal: WorkerRole) -> RobotPublic:
    """Close the claim: the robot is done and its best reward final."""
    return claims.complete_claim(ctx, principal, claim_id, body)


@router.post("/{claim_id}/release", response_model=RobotPublic, responses=errors(403, 404, 409))
def release(claim_id: ClaimId, body: ClaimRelease, ctx: CtxDep, principal: WorkerRole) -> RobotPublic:
    """Give the robot back (ready again), or mark it failed."""
    return claims.release_claim(ctx, principal, claim_id, body)
