"""``/api/v1`` additions of the dashboard: robots' gait images and the campaign's cross-evaluation.

Workers (which render the gait in the sim), staff and admins may upload; any token may read. A gait
upload is JSON (the service takes JSON bodies only): ``{"media_type": "image/gif", "data_base64": ...}``
of at most 512 KiB decoded.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response, status

from service.api.deps import AnyRole, CampaignId, CtxDep, RobotId, StaffRole, errors
from service.dashboard import attachments
from service.dashboard.schemas import CrossEvaluationPublic, CrossEvaluationUpload, GaitPublic, GaitUpload
from service.dashboard.security import IMAGE_CSP

router = APIRouter(prefix="/api/v1", tags=["dashboard"])


@router.put("/robots/{robot_id}/gait", response_model=GaitPublic, responses=errors(403, 404, 413))
def put_gait(robot_id: RobotId, body: GaitUpload, ctx: CtxDep, principal: AnyRole) -> GaitPublic:
    """Attach (or replace) a robot's gait picture (PNG) or animation (GIF): staff and admin, or the
    worker holding the robot's claim (or that completed it)."""
    return attachments.store_gait(ctx, robot_id, body, principal)


@router.get(
    "/robots/{robot_id}/gait",
    responses={**errors(404), 200: {"content": {"image/png": {}, "image/gif": {}}}},
)
def get_gait(robot_id: RobotId, request: Request, ctx: CtxDep, _: AnyRole) -> Response:
    """A robot's gait image (404 ``gait_not_found`` when none was posted)."""
    row = ctx.db.read(lambda s: attachments.load_gait(s, robot_id))
    headers = {
        "ETag": f'"{row.sha256}"',
        "X-Content-Type-Options": "nosniff",
        "Content-Security-Policy": IMAGE_CSP,
    }
    if request.headers.get("if-none-match") == headers["ETag"]:
        return Response(status_code=304, headers=headers)
    return Response(row.data, media_type=row.media_type, headers=headers)


@router.delete("/robots/{robot_id}/gait", status_code=status.HTTP_204_NO_CONTENT, responses=errors(403, 404))
def delete_gait(robot_id: RobotId, ctx: CtxDep, principal: StaffRole) -> Response:
    """Remove a robot's gait image."""
    attachments.delete_gait(ctx, robot_id, principal)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.put(
    "/campaigns/{campaign_id}/cross-evaluation",
    response_model=CrossEvaluationPublic,
    responses=errors(403, 404, 422),
)
def put_cross_evaluation(
    campaign_id: CampaignId, body: CrossEvaluationUpload, ctx: CtxDep, principal: StaffRole
) -> CrossEvaluationPublic:
    """Record the campaign's Table I (top robots' controllers on each other's morphologies); staff and
    admin only: a worker token can post trials, not rewrite the lab's table."""
    return attachments.store_cross_evaluation(ctx, campaign_id, body, principal)


@router.get(
    "/campaigns/{campaign_id}/cross-evaluation", response_model=CrossEvaluationPublic, responses=errors(404)
)
def get_cross_evaluation(campaign_id: CampaignId, ctx: CtxDep, _: AnyRole) -> CrossEvaluationPublic:
    """The campaign's Table I with the relative figures (404 until it is recorded)."""
    return ctx.db.read(lambda s: attachments.load_cross_evaluation(s, campaign_id))
