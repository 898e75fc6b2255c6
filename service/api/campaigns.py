"""Routes of campaigns: create, list, read, cancel, their wafers and trials, export and import."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response, status
from fastapi.responses import StreamingResponse

from service import campaigns, exports, wafers
from service.api.deps import After, AnyRole, CampaignId, CtxDep, Limit, StaffRole, errors
from service.schemas import (
    ROW_ID_MAX,
    CampaignCreate,
    CampaignPublic,
    CampaignsPublic,
    TrialsPage,
    WafersPublic,
)

router = APIRouter(prefix="/api/v1/campaigns", tags=["campaigns"])


@router.post(
    "", status_code=status.HTTP_201_CREATED, response_model=CampaignPublic, responses=errors(403, 503)
)
def create_campaign(body: CampaignCreate, ctx: CtxDep, principal: StaffRole) -> CampaignPublic:
    """Create a campaign; its wafer 0 is proposed at once (Sobol or random draw)."""
    return campaigns.create_campaign(ctx, body, principal)


@router.get("", response_model=CampaignsPublic, responses=errors())
def list_campaigns(
    ctx: CtxDep,
    _: AnyRole,
    after: Annotated[int | None, Query(ge=1, le=ROW_ID_MAX)] = None,
    limit: Limit = 100,
) -> CampaignsPublic:
    """List campaigns, newest first (pass ``next_cursor`` as ``after``)."""
    return ctx.db.read(lambda s: campaigns.list_campaigns(s, after=after, limit=limit))


@router.post(
    "/import", status_code=status.HTTP_201_CREATED, response_model=CampaignPublic, responses=errors(403)
)
def import_campaign(document: exports.CampaignExport, ctx: CtxDep, principal: StaffRole) -> CampaignPublic:
    """Import a campaign export (a new campaign identical to the exported one, new ids)."""
    return exports.import_campaign(ctx, document, principal)


@router.get("/{campaign_id}", response_model=CampaignPublic, responses=errors(404))
def get_campaign(campaign_id: CampaignId, ctx: CtxDep, _: AnyRole) -> CampaignPublic:
    """One campaign with its status, counts and best robot."""
    return ctx.db.read(lambda s: campaigns.campaign_public(s, campaign_id))


@router.post("/{campaign_id}/cancel", response_model=CampaignPublic, responses=errors(403, 404, 409))
def cancel_campaign(campaign_id: CampaignId, ctx: CtxDep, principal: StaffRole) -> CampaignPublic:
    """Cancel an active campaign and its open wafers."""
    return campaigns.cancel_campaign(ctx, campaign_id, principal)


@router.get("/{campaign_id}/wafers", response_model=WafersPublic, responses=errors(404))
def list_wafers(campaign_id: CampaignId, ctx: CtxDep, _: AnyRole) -> WafersPublic:
    """The campaign's wafers by index, each with its robots."""
    return ctx.db.read(lambda s: wafers.list_wafers(s, campaign_id))


@router.get("/{campaign_id}/trials", response_model=TrialsPage, responses=errors(404))
def list_trials(
    campaign_id: CampaignId, ctx: CtxDep, _: AnyRole, after: After = 0, limit: Limit = 1000
) -> TrialsPage:
    """The campaign's trials with id above ``after`` (contextual workers poll this for their siblings')."""
    return ctx.db.read(lambda s: campaigns.campaign_trials(s, campaign_id, after=after, limit=limit))


@router.get(
    "/{campaign_id}/export",
    responses={**errors(404), 200: {"content": {"application/json": {}, "text/csv": {}}}},
)
def export_campaign(
    campaign_id: CampaignId,
    ctx: CtxDep,
    _: AnyRole,
    format: Literal["json", "csv"] = "json",
    level: Literal["wafers", "robots", "trials", "claims", "events"] = "robots",
) -> Response:
    """The whole campaign as JSON (config, seeds, code version, every row; streamed, one wafer or 1000
    claims or events at a time), or one level as CSV (streamed, 500 rows at a time)."""
    if format == "json":
        return StreamingResponse(exports.stream_export(ctx, campaign_id), media_type="application/json")
    return StreamingResponse(exports.stream_csv(ctx, campaign_id, level), media_type="text/csv")
