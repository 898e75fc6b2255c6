"""Request and response bodies of the dashboard's routes and of its ``/api/v1`` additions.

The staff forms post strings exactly as typed (``"0, 3"``, ``"12.5"``); :mod:`service.dashboard.actions`
reads them and answers a precise message when it cannot, then calls the service's own use cases.
Gait uploads travel as base64 in JSON because the service accepts JSON bodies only.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from service.schemas import NOTES_MAX, ROW_ID_MAX, Notes, Reward

#: Largest gait image, bytes (decoded). Its base64 (4/3 larger) stays below the 1 MiB body cap.
GAIT_MAX_BYTES = 512 * 1024
#: Largest gait image side, pixels.
GAIT_MAX_SIDE = 2048
#: Most robots of a cross-evaluation (the paper's Table I uses 4).
CROSS_MAX = 12

_FormText = Annotated[str, Field(max_length=NOTES_MAX)]
_FormShort = Annotated[str, Field(max_length=2000)]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class LoginRequest(_Body):
    """Sign in with an API token (staff or admin); ``read_only`` opens a view-only session."""

    token: Annotated[str, Field(min_length=1, max_length=300)]
    read_only: bool = False
    #: Where to go after signing in (a dashboard path; anything else is ignored).
    next: Annotated[str, Field(max_length=500)] = ""


class ActionResult(BaseModel):
    """What a staff action answers: a sentence to show, and where to look."""

    ok: bool = True
    message: str


class OrderForm(_Body):
    """Place the order of a proposed wafer (the PO is printed on its order sheet)."""

    po: _FormText = ""
    notes: _FormText = ""


class FabricationForm(_Body):
    """Record an ordered wafer's arrival; ``defective_slots`` as typed, e.g. ``"1, 3"`` (blank: none).
    ``confirm`` must be set when every slot is defective (that spends the wafer)."""

    defective_slots: _FormShort = ""
    notes: _FormText = ""
    confirm: bool = False


class AmendFabricationForm(_Body):
    """Correct a wafer's fabrication record (its defective slots, as typed) before any trial, saying why;
    ``confirm`` must be set when every slot is defective."""

    defective_slots: _FormShort = ""
    reason: _FormText = ""
    confirm: bool = False


class CancelWaferForm(_Body):
    """Cancel a wafer that is not complete (``confirm`` must be set: it gives the wafer up)."""

    reason: _FormText = ""
    confirm: bool = False


class RobotReasonForm(_Body):
    """Return a robot to service, or mark it broken, saying why."""

    reason: _FormText = ""


class CancelCampaignForm(_Body):
    """Cancel the campaign (``confirm`` must be ticked)."""

    confirm: bool = False


class ManualTrialForm(_Body):
    """A trial run by hand on a real test stand. A blank ``controller`` reuses the robot's best one."""

    controller: _FormShort = ""
    reward: _FormShort = ""
    phase: Literal["bo", "init"] = "bo"
    operator: _FormShort = ""
    station: _FormShort = ""
    notes: _FormText = ""


class GaitUpload(_Body):
    """A gait picture (PNG) or animation (GIF) of one robot, base64-encoded."""

    media_type: Literal["image/png", "image/gif"]
    data_base64: Annotated[str, Field(min_length=8, max_length=(GAIT_MAX_BYTES * 4) // 3 + 8)]

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"media_type": "image/gif", "data_base64": "R0lGODlhAQABAAAAACw="}]},
    )


class GaitPublic(BaseModel):
    """A stored gait image's metadata (``url`` serves the bytes)."""

    robot_id: int
    campaign_id: int
    media_type: str
    size_bytes: int
    width: int
    height: int
    sha256: str
    uploaded_by: str
    uploaded_at: datetime
    url: str


class CrossEvaluationUpload(_Body):
    """Table I: ``rewards[i][j]`` is robot ``robot_ids[i]``'s best controller on robot ``robot_ids[j]``'s
    morphology (rows: controllers, columns: morphologies); each reward is within ``±REWARD_BOUND``."""

    robot_ids: Annotated[
        list[Annotated[int, Field(ge=1, le=ROW_ID_MAX)]], Field(min_length=2, max_length=CROSS_MAX)
    ]
    rewards: Annotated[
        list[Annotated[list[Reward], Field(min_length=2, max_length=CROSS_MAX)]],
        Field(min_length=2, max_length=CROSS_MAX),
    ]
    notes: Notes = ""

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        json_schema_extra={
            "examples": [{"robot_ids": [12, 7], "rewards": [[3.1, 2.0], [1.4, 2.6]], "notes": "sim, 3 seeds"}]
        },
    )

    @field_validator("robot_ids")
    @classmethod
    def _unique(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v):
            raise ValueError("robot_ids must not repeat a robot")
        return v


class CrossEvaluationPublic(BaseModel):
    """A stored Table I with the paper's relative figures.

    ``relative_pct[i][j] = 100 (R(m_j, c_i) - R(m_j, c_j)) / |R(m_j, c_j)|`` (``None`` where the
    diagonal reward is 0).
    """

    campaign_id: int
    robot_ids: list[int]
    rewards: list[list[float]]
    relative_pct: list[list[float | None]]
    notes: str
    uploaded_by: str
    computed_at: datetime
