"""What the dashboard shows beyond the service's own rows: robots' gait images and the campaign's
cross-evaluation (Table I). Both arrive through the API (the sim lives in the workers, which only
speak HTTP) and are logged in the campaign's event log.

A gait image is a PNG or GIF of at most :data:`~service.dashboard.schemas.GAIT_MAX_BYTES` whose header
and trailer are checked, so what is served back as ``image/*`` really is one.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import math
import struct

from sqlalchemy import select
from sqlalchemy.orm import Session

from service import repository
from service.auth import Principal
from service.context import ServiceContext
from service.dashboard.errors import (
    CrossEvaluationInvalid,
    CrossEvaluationNotFound,
    GaitInvalid,
    GaitNotFound,
)
from service.dashboard.schemas import (
    GAIT_MAX_BYTES,
    GAIT_MAX_SIDE,
    CrossEvaluationPublic,
    CrossEvaluationUpload,
    GaitPublic,
    GaitUpload,
)
from service.errors import NotClaimOwner
from service.models import Campaign, CrossEvaluation, Robot, RobotGait
from service.schemas import ClaimStatus, Role

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"


def gait_url(robot_id: int) -> str:
    """Where the dashboard serves a robot's gait image."""
    return f"/dashboard/robots/{robot_id}/gait"


def image_size(data: bytes, media_type: str) -> tuple[int, int]:
    """Width and height of a PNG or GIF, after checking its signature, header and trailer.

    Raises:
        GaitInvalid: if ``data`` is not a complete image of ``media_type`` of a sensible size.
    """
    if media_type == "image/png":
        if not data.startswith(_PNG_SIGNATURE) or len(data) < 8 + 25 + 12:
            raise GaitInvalid("data is not a PNG (bad signature)")
        length, kind = struct.unpack(">I4s", data[8:16])
        if kind != b"IHDR" or length != 13:
            raise GaitInvalid("PNG has no IHDR header chunk")
        width, height = struct.unpack(">II", data[16:24])
        if not data.endswith(_PNG_IEND):
            raise GaitInvalid("PNG is truncated (no IEND chunk at the end)")
    elif media_type == "image/gif":
        if data[:6] not in (b"GIF87a", b"GIF89a") or len(data) < 14:
            raise GaitInvalid("data is not a GIF (bad signature)")
        width, height = struct.unpack("<HH", data[6:10])
        if not data.endswith(b"\x3b"):
            raise GaitInvalid("GIF is truncated (no trailer byte at the end)")
    else:  # pragma: no cover - the schema admits only the two
        raise GaitInvalid(f"unsupported media type {media_type!r}")
    if not (1 <= width <= GAIT_MAX_SIDE and 1 <= height <= GAIT_MAX_SIDE):
        raise GaitInvalid(f"image is {width}x{height} px; each side must be 1..{GAIT_MAX_SIDE}")
    return width, height


def _gait_public(row: RobotGait) -> GaitPublic:
    return GaitPublic(
        robot_id=row.robot_id,
        campaign_id=row.campaign_id,
        media_type=row.media_type,
        size_bytes=row.size_bytes,
        width=row.width,
        height=row.height,
        sha256=row.sha256,
        uploaded_by=row.uploaded_by,
        uploaded_at=row.uploaded_at,
        url=gait_url(row.robot_id),
    )


def store_gait(ctx: ServiceContext, robot_id: int, body: GaitUpload, principal: Principal) -> GaitPublic:
    """Attach (or replace) a robot's gait image: staff and admin, or the worker holding (or that last
    held and completed) the robot's claim.

    Raises:
        RobotNotFound, GaitInvalid, NotClaimOwner.
    """
    try:
        data = base64.b64decode(body.data_base64, validate=True)
    except (binascii.Error, ValueError):
        raise GaitInvalid("data_base64 is not valid base64") from None
    if len(data) > GAIT_MAX_BYTES:
        raise GaitInvalid(f"image is {len(data)} bytes; the cap is {GAIT_MAX_BYTES}")
    width, height = image_size(data, body.media_type)
    digest = hashlib.sha256(data).hexdigest()

    def write(session: Session) -> GaitPublic:
        now = ctx.clock.now()
        robot = repository.get(session, Robot, robot_id)
        if principal.role == Role.WORKER:
            claim = repository.latest_claim(session, robot.id)
            holder = claim is not None and claim.token_id == principal.token_id
            live = claim is not None and claim.status in (
                ClaimStatus.ACTIVE.value,
                ClaimStatus.COMPLETED.value,
            )
            if not (holder and live):
                raise NotClaimOwner(
                    f"robot {robot.id}'s gait is uploaded by staff or by the worker holding its claim"
                )
        row = session.get(RobotGait, robot.id)
        if row is None:
            row = RobotGait(robot_id=robot.id, campaign_id=robot.campaign_id)
            session.add(row)
        row.media_type, row.data, row.size_bytes = body.media_type, data, len(data)
        row.width, row.height, row.sha256 = width, height, digest
        row.uploaded_by, row.uploaded_at = principal.actor, now
        repository.add_robot_event(
            session,
            robot,
            "gait_uploaded",
            at=now,
            actor=principal.actor,
            media_type=body.media_type,
            size_bytes=len(data),
        )
        session.flush()
        return _gait_public(row)

    return ctx.db.write(write)


def load_gait(session: Session, robot_id: int) -> RobotGait:
    """A robot's gait image row.

    Raises:
        RobotNotFound, GaitNotFound.
    """
    repository.get(session, Robot, robot_id)
    row = session.get(RobotGait, robot_id)
    if row is None:
        raise GaitNotFound(f"robot {robot_id} has no gait image")
    return row


def delete_gait(ctx: ServiceContext, robot_id: int, principal: Principal) -> None:
    """Remove a robot's gait image.

    Raises:
        RobotNotFound, GaitNotFound.
    """

    def write(session: Session) -> None:
        row = load_gait(session, robot_id)
        robot = repository.get(session, Robot, robot_id)
        session.delete(row)
        repository.add_robot_event(session, robot, "gait_deleted", at=ctx.clock.now(), actor=principal.actor)

    ctx.db.write(write)


# ----------------------------------------------------------------------------- cross-evaluation


def relative_pct(rewards: list[list[float]]) -> list[list[float | None]]:
    """The paper's Table I figures: ``100 (R[i][j] - R[j][j]) / |R[j][j]|`` (``None`` on a zero diagonal)."""
    k = len(rewards)
    out: list[list[float | None]] = []
    for i in range(k):
        row: list[float | None] = []
        for j in range(k):
            own = rewards[j][j]
            row.append(None if own == 0 else 100.0 * (rewards[i][j] - own) / abs(own))
        out.append(row)
    return out


def cross_public(row: CrossEvaluation) -> CrossEvaluationPublic:
    """The wire form of a stored cross-evaluation."""
    rewards = [[float(v) for v in r] for r in row.rewards]
    return CrossEvaluationPublic(
        campaign_id=row.campaign_id,
        robot_ids=[int(v) for v in row.robot_ids],
        rewards=rewards,
        relative_pct=relative_pct(rewards),
        notes=row.notes,
        uploaded_by=row.uploaded_by,
        computed_at=row.computed_at,
    )


def store_cross_evaluation(
    ctx: ServiceContext, campaign_id: int, body: CrossEvaluationUpload, principal: Principal
) -> CrossEvaluationPublic:
    """Record (or replace) the campaign's Table I.

    Raises:
        CampaignNotFound, CrossEvaluationInvalid.
    """
    k = len(body.robot_ids)
    if len(body.rewards) != k or any(len(r) != k for r in body.rewards):
        shape = f"{len(body.rewards)}x{'/'.join(str(len(r)) for r in body.rewards)}"
        raise CrossEvaluationInvalid(f"rewards must be {k}x{k} (one row and column per robot), got {shape}")
    if not all(math.isfinite(v) for r in body.rewards for v in r):  # pragma: no cover - schema rejects
        raise CrossEvaluationInvalid("rewards must be finite")

    def write(session: Session) -> CrossEvaluationPublic:
        now = ctx.clock.now()
        repository.get(session, Campaign, campaign_id)
        found = set(
            session.scalars(
                select(Robot.id).where(Robot.campaign_id == campaign_id, Robot.id.in_(body.robot_ids))
            )
        )
        missing = [r for r in body.robot_ids if r not in found]
        if missing:
            raise CrossEvaluationInvalid(
                f"robots {missing} are not robots of campaign {campaign_id}", detail={"robot_ids": missing}
            )
        row = session.get(CrossEvaluation, campaign_id)
        if row is None:
            row = CrossEvaluation(campaign_id=campaign_id)
            session.add(row)
        row.robot_ids = list(body.robot_ids)
        row.rewards = [[float(v) for v in r] for r in body.rewards]
        row.notes, row.uploaded_by, row.computed_at = body.notes, principal.actor, now
        repository.add_event(
            session,
            campaign_id=campaign_id,
            kind="cross_evaluation_recorded",
            at=now,
            actor=principal.actor,
            robot_ids=list(body.robot_ids),
        )
        session.flush()
        return cross_public(row)

    return ctx.db.write(write)


def load_cross_evaluation(session: Session, campaign_id: int) -> CrossEvaluationPublic:
    """The campaign's Table I.

    Raises:
        CampaignNotFound, CrossEvaluationNotFound.
    """
    repository.get(session, Campaign, campaign_id)
    row = session.get(CrossEvaluation, campaign_id)
    if row is None:
        raise CrossEvaluationNotFound(f"campaign {campaign_id} has no cross-evaluation yet")
    return cross_public(row)
