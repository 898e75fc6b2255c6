"""Routes of wafers: read, order, record fabrication, amend it, cancel, order sheet."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service import wafers
from service.api.deps import AnyRole, CtxDep, StaffRole, WaferId, errors
from service.order_sheet import SheetFormat, render_order_sheet
from service.schemas import FabricationAmend, FabricationReport, WaferCancel, WaferOrder, WaferPublic

router = APIRouter(prefix="/api/v1/wafers", tags=["wafers"])


@router.get("/{wafer_id}", response_model=WaferPublic, responses=errors(404))
def get_wafer(wafer_id: WaferId, ctx: CtxDep, _: AnyRole) -> WaferPublic:
    """One wafer with its robots."""
    return ctx.db.read(lambda s: wafers.wafer_public(s, wafer_id))


@router.post("/{wafer_id}/order", response_model=WaferPublic, responses=errors(403, 404, 409))
def order_wafer(
    wafer_id: WaferId, ctx: CtxDep, principal: StaffRole, body: WaferOrder | None = None
) -> WaferPublic:
    """Place the order of a proposed wafer."""
    return wafers.order_wafer(ctx, wafer_id, body or WaferOrder(), principal)


@router.post("/{wafer_id}/fabricated", response_model=WaferPublic, responses=errors(403, 404, 409))
def record_fabrication(
    wafer_id: WaferId, ctx: CtxDep, principal: StaffRole, body: FabricationReport | None = None
) -> WaferPublic:
    """Record an ordered wafer's arrival with its defective slots; good robots become ready."""
    return wafers.record_fabrication(ctx, wafer_id, body or FabricationReport(), principal)


@router.post("/{wafer_id}/fabrication", response_model=WaferPublic, responses=errors(403, 404, 409))
def amend_fabrication(
    wafer_id: WaferId, body: FabricationAmend, ctx: CtxDep, principal: StaffRole
) -> WaferPublic:
    """Correct the wafer's defective slots while no robot of it has a trial, with the reason."""
    return wafers.amend_fabrication(ctx, wafer_id, body, principal)


@router.post("/{wafer_id}/cancel", response_model=WaferPublic, responses=errors(403, 404, 409))
def cancel_wafer(
    wafer_id: WaferId, ctx: CtxDep, principal: StaffRole, body: WaferCancel | None = None
) -> WaferPublic:
    """Cancel a wafer that is not complete; the planner proposes the next from the data so far."""
    return wafers.cancel_wafer(ctx, wafer_id, body or WaferCancel(), principal)


@router.get(
    "/{wafer_id}/order-sheet",
    responses={
        **errors(404),
        200: {"content": {"text/csv": {}, "application/json": {}, "text/html": {}}},
    },
)
def order_sheet(wafer_id: WaferId, ctx: CtxDep, _: AnyRole, format: SheetFormat = "csv") -> Response:
    """The wafer's order sheet: per slot its label, ratios and absolute dimensions (mm, rounded to the
    campaign's fabrication precision), with the campaign, wafer index, PO and dates; CSV, JSON or a
    printable HTML page, named after the campaign and the wafer index."""
    sheet = ctx.db.read(lambda s: render_order_sheet(s, wafer_id, format, ctx.clock.now()))
    return Response(content=sheet.body, media_type=sheet.media_type, headers=sheet.headers)
