"""The lab's names of wafers and robots: a wafer is (campaign, wafer index), a robot (campaign, wafer
index, slot). The dashboard's URLs and forms use these; this module finds the rows they name, and
says "campaign 'x' has no wafer 7" when there is none."""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service import repository
from service.errors import RobotNotFound, WaferNotFound
from service.models import Campaign, Robot, Wafer


@dataclass(frozen=True)
class WaferAt:
    """A wafer found by its lab name, with what the staff actions check before calling the service."""

    campaign_id: int
    campaign_name: str
    campaign_status: str
    wafer_id: int
    index: int
    status: str
    #: Slots of its robots, ascending.
    slots: tuple[int, ...]

    @property
    def label(self) -> str:
        """``wafer 0 of 'name'``."""
        return f"wafer {self.index} of {self.campaign_name!r}"


@dataclass(frozen=True)
class RobotAt:
    """A robot found by its lab name."""

    wafer: WaferAt
    robot_id: int
    slot: int
    status: str

    @property
    def label(self) -> str:
        """``robot 0·3 of 'name'``."""
        return f"robot {self.wafer.index}·{self.slot} of {self.wafer.campaign_name!r}"


def wafer_at(session: Session, campaign_id: int, index: int) -> WaferAt:
    """The wafer ``index`` of a campaign.

    Raises:
        CampaignNotFound, WaferNotFound (naming the campaign and its wafer indices).
    """
    campaign = repository.get(session, Campaign, campaign_id)
    wafer = session.execute(
        select(Wafer.id, Wafer.index, Wafer.status).where(
            Wafer.campaign_id == campaign_id, Wafer.index == index
        )
    ).one_or_none()
    if wafer is None:
        top = session.scalar(select(func.max(Wafer.index)).where(Wafer.campaign_id == campaign_id))
        have = "no wafer yet" if top is None else f"wafers 0–{top}"
        raise WaferNotFound(
            f"campaign {campaign.name!r} has no wafer {index} (it has {have})",
            detail={"campaign_id": campaign_id, "wafer_index": index},
        )
    slots = session.scalars(select(Robot.slot).where(Robot.wafer_id == wafer.id).order_by(Robot.slot)).all()
    return WaferAt(
        campaign_id=campaign.id,
        campaign_name=campaign.name,
        campaign_status=campaign.status,
        wafer_id=wafer.id,
        index=int(wafer._mapping["index"]),
        status=wafer.status,
        slots=tuple(slots),
    )


def robot_at(session: Session, campaign_id: int, wafer_index: int, slot: int) -> RobotAt:
    """The robot in ``slot`` of wafer ``wafer_index`` of a campaign.

    Raises:
        CampaignNotFound, WaferNotFound, RobotNotFound (naming the wafer's slots).
    """
    wafer = wafer_at(session, campaign_id, wafer_index)
    robot = session.execute(
        select(Robot.id, Robot.slot, Robot.status).where(Robot.wafer_id == wafer.wafer_id, Robot.slot == slot)
    ).one_or_none()
    if robot is None:
        raise RobotNotFound(
            f"{wafer.label} has no slot {slot} (its slots: {', '.join(map(str, wafer.slots))})",
            detail={"campaign_id": campaign_id, "wafer_index": wafer_index, "slot": slot},
        )
    return RobotAt(wafer=wafer, robot_id=robot.id, slot=robot.slot, status=robot.status)
