"""Whole-campaign export (versioned JSON, or CSV per level) and import.

The JSON document holds the campaign's config, seed and code version, every wafer, robot, trial and
claim, and the event log, with rows referring to each other by position (wafer ``index``, robot
``slot``, claim ``epoch``) rather than by database id. Importing it creates a new campaign, after the
document passed every check of :mod:`service.import_validation` as a whole (nothing is written
otherwise). An import is a copy, not a live lease; its export equals the original one except for:

- the ``id`` fields (new rows get new ids) and ``exported_at``;
- ``trial_id``/``best_trial_id``, only when the importing database already holds those trial ids (an
  import into the database it came from): they are then remapped with ``uuid5(original, campaign id)``;
- the robots' counts and bests, recomputed from their trials (equal, for an export of this server);
- the leases: an active claim is imported ``released`` (``end_reason`` :data:`IMPORT_END_REASON`, ended at
  the import), and its ``claimed`` robot ``ready`` with the attempt given back, as a release does; the
  worker holding it on the source server cannot reach this one;
- the events: each imported event keeps its kind, time, actor and data, and its data gains
  ``"imported": true`` (:data:`IMPORTED_MARK`), which no event of this server's own has; and the log
  gains one ``campaign_imported`` event by whoever imported it, naming the source campaign (name, id),
  its export time and code version, and the leases ended.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Annotated, Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import select
from sqlalchemy.exc import DataError, IntegrityError
from sqlalchemy.orm import Session

from service import campaigns, repository
from service.auth import Principal
from service.config import code_version
from service.context import ServiceContext
from service.errors import ImportInvalid, InvalidInput
from service.import_validation import check_document, recounted
from service.models import Campaign, Claim, ControllerTrial, Event, Robot, Wafer
from service.schemas import (
    DEFAULT_PRECISION_MM,
    EVALUATOR_KINDS,
    CampaignCreate,
    CampaignPublic,
    CampaignStatus,
    ClaimStatus,
    EvaluatorKind,
    Fidelity,
    ResultsFidelity,
    Reward,
    RobotStatus,
    TrialPhase,
    WaferStatus,
    fidelity_of,
)
from service.spreadsheet import cell
from service.views import document

EXPORT_FORMAT: Final = "fabloop-campaign"
EXPORT_VERSION: Final = 1
#: The key an imported event's data carries (``true``): the event was copied from an export, not made
#: by this server.
IMPORTED_MARK: Final = "imported"
#: Why an imported active claim is ended (``end_reason`` of the ``released`` claim).
IMPORT_END_REASON: Final = "imported: the lease stays with the server it was exported from"

_Strict = ConfigDict(extra="forbid", allow_inf_nan=False)
#: Every integer of a document fits the database's INTEGER (SQLite would store more, PostgreSQL not), so
#: an out-of-range value is a 422 on both. Rewards and metrics are held to ``schemas.REWARD_BOUND``, as
#: in every other request.
Int32 = Annotated[int, Field(ge=0, le=2**31 - 1)]
Positive32 = Annotated[int, Field(ge=1, le=2**31 - 1)]


class TrialExport(BaseModel):
    """One trial of an exported robot."""

    model_config = _Strict
    id: Int32 | None = None
    trial_id: uuid.UUID
    index: Int32
    controller: list[float] = Field(max_length=64)
    reward: Reward
    phase: TrialPhase
    provenance: dict[str, Any]
    #: Derived from ``provenance.kind`` (``schemas.FIDELITY_OF``); an import checks that it agrees.
    #: Absent from an export made before fidelities: derived from the provenance.
    fidelity: Fidelity | None = None
    metrics: dict[str, Reward] = Field(max_length=64)
    wall_s: float = Field(ge=0)
    worker: str | None = Field(default=None, max_length=200)
    notes: str = Field(default="", max_length=4000)
    claim_epoch: Positive32 | None = None
    created_at: datetime


class RobotExport(BaseModel):
    """One exported robot with its trials."""

    model_config = _Strict
    id: Int32 | None = None
    slot: int = Field(ge=0, le=1000)
    morphology: list[float] = Field(max_length=64)
    status: RobotStatus
    attempts: int = Field(ge=0, le=10_000)
    #: Absent from an export made before failure budgets: 0.
    failures: int = Field(default=0, ge=0, le=10_000)
    epoch: Int32
    best_reward: Reward | None
    best_reward_any: Reward | None
    best_trial_id: uuid.UUID | None
    n_trials: Int32
    claimed_by: str | None = Field(default=None, max_length=200)
    ready_at: datetime | None
    done_at: datetime | None
    trials: list[TrialExport]


class WaferExport(BaseModel):
    """One exported wafer with its robots."""

    model_config = _Strict
    id: Int32 | None = None
    index: int = Field(ge=0, le=100_000)
    status: WaferStatus
    notes: str = Field(max_length=100_000)
    #: Absent from an export made before purchase orders: none.
    po: str = Field(default="", max_length=64)
    proposed_at: datetime
    ordered_at: datetime | None
    fabricated_at: datetime | None
    completed_at: datetime | None
    cancelled_at: datetime | None
    robots: list[RobotExport] = Field(max_length=64)


class ClaimExport(BaseModel):
    """One exported claim (lease history)."""

    model_config = _Strict
    id: Int32 | None = None
    wafer_index: int = Field(ge=0, le=100_000)
    slot: int = Field(ge=0, le=1000)
    worker: str = Field(max_length=200)
    epoch: Positive32
    attempt: Positive32
    status: ClaimStatus
    claimed_at: datetime
    lease_expires_at: datetime
    heartbeat_at: datetime | None
    ended_at: datetime | None
    end_reason: str = Field(max_length=4000)
    #: Granted for its robot's sim pass (absent from an export made before sim passes: none was).
    sim_pass: bool = False


class EventExport(BaseModel):
    """One exported event of the audit log."""

    model_config = _Strict
    id: Int32 | None = None
    at: datetime
    kind: str = Field(max_length=48)
    wafer_index: Annotated[int, Field(ge=0, le=100_000)] | None
    #: ``[wafer index, slot]`` of the event's robot.
    robot_at: tuple[Annotated[int, Field(ge=0, le=100_000)], Annotated[int, Field(ge=0, le=1000)]] | None
    actor: str = Field(max_length=200)
    data: dict[str, Any]


class CampaignConfigExport(BaseModel):
    """The exported campaign row."""

    model_config = _Strict
    id: Int32 | None = None
    name: str
    strategy: str
    status: CampaignStatus
    morphology_space: list[dict[str, Any]]
    controller_space: list[dict[str, Any]]
    ucb: dict[str, Any]
    wafer_capacity: Positive32
    wafer_budget: Positive32
    trials_per_robot: Positive32
    n_init_controllers: Int32
    init_design: str
    seed: int = Field(ge=0, le=2**63 - 1)
    auto_fabricate: bool
    lease_s: float
    max_attempts: Positive32
    #: Absent from an export made before evaluator policies: every kind (what such a campaign admitted).
    evaluators: list[EvaluatorKind] | None = None
    max_failures: Positive32 = 3
    #: Absent from an export made before results fidelities: ``any`` when it admits ``sim`` (its
    #: simulated trials counted), the default of its evaluators otherwise.
    results_fidelity: ResultsFidelity | None = None
    #: Absent from an export made before sim passes: 0, none.
    sim_trials_per_robot: int = Field(default=0, ge=0, le=10_000)
    #: Absent from an export made before fabrication settings: the defaults of its morphology space.
    nominal_dimensions_mm: dict[str, float] | None = None
    fabrication_precision_mm: float = DEFAULT_PRECISION_MM
    notes: str
    code_version: str
    created_at: datetime
    completed_at: datetime | None


class CampaignExport(BaseModel):
    """A whole campaign, as ``GET /campaigns/{id}/export`` returns it and ``POST /campaigns/import`` takes it."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": []})
    format: Literal["fabloop-campaign"] = EXPORT_FORMAT
    version: Literal[1] = EXPORT_VERSION
    code_version: str
    exported_at: datetime
    campaign: CampaignConfigExport
    wafers: list[WaferExport]
    claims: list[ClaimExport]
    events: list[EventExport]


# ----------------------------------------------------------------------------- export


#: Rows per page of a streamed export: claims and events are read this many at a time; wafers one at a
#: time, each with its robots and their trials.
EXPORT_PAGE_ROWS: Final = 1000


@dataclass
class _Places:
    """Where each row of a campaign is in the lab's terms: wafer ids → index, robot ids → (wafer index,
    slot), claim ids → epoch (small integer maps; the documents themselves are read in pages)."""

    wafer_index: dict[int, int]
    robot_at: dict[int, tuple[int, int]]
    claim_epoch: dict[int, int]


def _places(session: Session, campaign_id: int) -> _Places:
    wafers = dict(
        session.execute(select(Wafer.id, Wafer.index).where(Wafer.campaign_id == campaign_id)).all()
    )
    robots = session.execute(
        select(Robot.id, Robot.wafer_id, Robot.slot).where(Robot.campaign_id == campaign_id)
    ).all()
    epochs = session.execute(select(Claim.id, Claim.epoch).where(Claim.campaign_id == campaign_id)).all()
    return _Places(
        wafer_index=wafers,
        robot_at={rid: (wafers[wid], slot) for rid, wid, slot in robots},
        claim_epoch=dict(epochs),
    )


def _wafer_docs(session: Session, campaign_id: int, places: _Places) -> Iterator[WaferExport]:
    """The campaign's wafers by index, one at a time, each with its robots and their trials."""
    for w in repository.list_wafers(session, campaign_id):
        robots = repository.robots_of_wafers(session, [w.id])[w.id]
        trials: dict[int, list[ControllerTrial]] = {}
        stmt = (
            select(ControllerTrial)
            .where(ControllerTrial.robot_id.in_([r.id for r in robots]))
            .order_by(ControllerTrial.robot_id, ControllerTrial.index)
        )
        for t in session.scalars(stmt):
            trials.setdefault(t.robot_id, []).append(t)
        robot_docs = [
            document(
                RobotExport,
                r,
                trials=[
                    document(
                        TrialExport,
                        t,
                        claim_epoch=places.claim_epoch.get(t.claim_id) if t.claim_id else None,
                        fidelity=fidelity_of(t.provenance_kind),
                    )
                    for t in trials.get(r.id, [])
                ],
            )
            for r in robots
        ]
        yield document(WaferExport, w, robots=robot_docs)
        session.expunge_all()  # a page read is a page forgotten


def _paged(session: Session, model: type[Claim] | type[Event], campaign_id: int) -> Iterator[Any]:
    """A campaign's claims or events by id, read :data:`EXPORT_PAGE_ROWS` at a time."""
    after = 0
    while True:
        stmt = (
            select(model)
            .where(model.campaign_id == campaign_id, model.id > after)
            .order_by(model.id)
            .limit(EXPORT_PAGE_ROWS)
        )
        page: list[Claim | Event] = list(session.scalars(stmt))
        yield from page
        if len(page) < EXPORT_PAGE_ROWS:
            return
        after = page[-1].id
        session.expunge_all()


def _claim_docs(session: Session, campaign_id: int, places: _Places) -> Iterator[ClaimExport]:
    for cl in _paged(session, Claim, campaign_id):
        w_index, slot = places.robot_at[cl.robot_id]
        yield document(ClaimExport, cl, wafer_index=w_index, slot=slot)


def _event_docs(session: Session, campaign_id: int, places: _Places) -> Iterator[EventExport]:
    for e in _paged(session, Event, campaign_id):
        yield document(
            EventExport,
            e,
            wafer_index=places.wafer_index.get(e.wafer_id) if e.wafer_id else None,
            robot_at=places.robot_at.get(e.robot_id) if e.robot_id else None,
        )


def _head(session: Session, campaign_id: int, now: datetime | None) -> CampaignExport:
    """The document without its rows (empty ``wafers``, ``claims`` and ``events``).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    return CampaignExport(
        code_version=code_version(),
        exported_at=now or datetime.now(UTC),
        campaign=document(CampaignConfigExport, repository.get(session, Campaign, campaign_id)),
        wafers=[],
        claims=[],
        events=[],
    )


def build_export(session: Session, campaign_id: int, now: datetime | None = None) -> CampaignExport:
    """Gather a campaign into its export document (in memory; :func:`stream_export` streams it).

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    head = _head(session, campaign_id, now)
    places = _places(session, campaign_id)
    return head.model_copy(
        update={
            "wafers": list(_wafer_docs(session, campaign_id, places)),
            "claims": list(_claim_docs(session, campaign_id, places)),
            "events": list(_event_docs(session, campaign_id, places)),
        }
    )


#: How the head of a document ends: its three row lists, empty.
_EMPTY_ROWS: Final = '"wafers":[],"claims":[],"events":[]}'


def stream_export(ctx: ServiceContext, campaign_id: int) -> Iterator[str]:
    """The JSON export, byte for byte the one :func:`build_export` makes, in pieces: the head, then one
    wafer at a time and :data:`EXPORT_PAGE_ROWS` claims or events at a time, all read in one snapshot
    of the database (``Database.snapshot``) held while the pieces are sent.

    Raises:
        CampaignNotFound: if there is no such campaign (at once, before any piece is made).
    """
    ctx.db.read(lambda s: repository.get(s, Campaign, campaign_id))
    return _pieces(ctx, campaign_id)


def _pieces(ctx: ServiceContext, campaign_id: int) -> Iterator[str]:
    with ctx.db.snapshot() as session:
        head = _head(session, campaign_id, None).model_dump_json()
        assert head.endswith(_EMPTY_ROWS)
        places = _places(session, campaign_id)
        yield head[: -len(_EMPTY_ROWS)]
        parts = (
            ("wafers", _wafer_docs(session, campaign_id, places)),
            ("claims", _claim_docs(session, campaign_id, places)),
            ("events", _event_docs(session, campaign_id, places)),
        )
        for i, (name, docs) in enumerate(parts):
            yield f'{"," if i else ""}"{name}":['
            for j, doc in enumerate(docs):
                yield ("," if j else "") + doc.model_dump_json()
            yield "]"
        yield "}"


#: The CSV levels of an export.
CSV_LEVELS: Final = ("wafers", "robots", "trials", "claims", "events")
#: Rows of CSV per piece of a streamed CSV export.
CSV_PIECE_ROWS: Final = 500


def _check_level(level: str) -> None:
    if level not in CSV_LEVELS:
        raise InvalidInput(f"unknown export level {level!r}", code="invalid_level")


def _csv_pieces(rows: Iterator[dict[str, Any]]) -> Iterator[str]:
    """CSV text of ``rows`` (the first row's keys are the header), :data:`CSV_PIECE_ROWS` rows a piece;
    every cell neutralised for spreadsheets (``spreadsheet.cell``). No rows: no text at all."""
    first = next(rows, None)
    if first is None:
        return
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(first), lineterminator="\n")
    writer.writeheader()
    n = 0
    for row in itertools.chain((first,), rows):
        writer.writerow({k: cell(v) for k, v in row.items()})
        n += 1
        if n % CSV_PIECE_ROWS == 0:
            yield buf.getvalue()
            buf.seek(0)
            buf.truncate()
    if buf.tell():
        yield buf.getvalue()


def _csv_rows(session: Session, campaign_id: int, level: str) -> Iterator[dict[str, Any]]:
    """One level's CSV rows, read a wafer or :data:`EXPORT_PAGE_ROWS` claims or events at a time.

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    head = _head(session, campaign_id, None)
    places = _places(session, campaign_id)
    m_names = [p["name"] for p in head.campaign.morphology_space]
    c_names = [p["name"] for p in head.campaign.controller_space]
    if level == "wafers":
        for w in _wafer_docs(session, campaign_id, places):
            yield {
                "wafer_index": w.index,
                "status": w.status.value,
                "po": w.po,
                "robots": len(w.robots),
                "proposed_at": w.proposed_at.isoformat(),
                "completed_at": w.completed_at.isoformat() if w.completed_at else "",
                "notes": w.notes,
            }
    elif level == "robots":
        for w in _wafer_docs(session, campaign_id, places):
            for r in w.robots:
                row = {
                    "wafer_index": w.index,
                    "slot": r.slot,
                    "status": r.status.value,
                    "attempts": r.attempts,
                }
                row |= {f"m_{n}": repr(v) for n, v in zip(m_names, r.morphology)}
                row |= {
                    "best_reward": "" if r.best_reward is None else repr(r.best_reward),
                    "best_reward_any": "" if r.best_reward_any is None else repr(r.best_reward_any),
                    "n_trials": r.n_trials,
                }
                yield row
    elif level == "trials":
        for w in _wafer_docs(session, campaign_id, places):
            for r in w.robots:
                for t in r.trials:
                    row = {
                        "wafer_index": w.index,
                        "slot": r.slot,
                        "index": t.index,
                        "trial_id": str(t.trial_id),
                        "phase": t.phase.value,
                        "reward": repr(t.reward),
                    }
                    row |= {f"m_{n}": repr(v) for n, v in zip(m_names, r.morphology)}
                    row |= {f"c_{n}": repr(v) for n, v in zip(c_names, t.controller)}
                    row |= {
                        "provenance": t.provenance.get("kind", ""),
                        "fidelity": t.fidelity or "",
                        "worker": t.worker or "",
                        "wall_s": repr(t.wall_s),
                        "metrics": json.dumps(t.metrics, sort_keys=True),
                        "created_at": t.created_at.isoformat(),
                    }
                    yield row
    elif level == "claims":
        for cl in _claim_docs(session, campaign_id, places):
            yield {
                k: (v.isoformat() if isinstance(v, datetime) else v if v is not None else "")
                for k, v in cl.model_dump(exclude={"id"}).items()
            }
    elif level == "events":
        for e in _event_docs(session, campaign_id, places):
            yield {
                "at": e.at.isoformat(),
                "kind": e.kind,
                "wafer_index": "" if e.wafer_index is None else e.wafer_index,
                "robot_at": "" if e.robot_at is None else f"{e.robot_at[0]}/{e.robot_at[1]}",
                "actor": e.actor,
                "data": json.dumps(e.data, sort_keys=True),
            }


def stream_csv(ctx: ServiceContext, campaign_id: int, level: str) -> Iterator[str]:
    """One level of the export as CSV, in pieces of :data:`CSV_PIECE_ROWS` rows, all read in one
    snapshot of the database held while the pieces are sent (as :func:`stream_export`).

    Raises:
        CampaignNotFound, InvalidInput: at once, before any piece is made.
    """
    _check_level(level)
    ctx.db.read(lambda s: repository.get(s, Campaign, campaign_id))
    return _csv_snapshot(ctx, campaign_id, level)


def _csv_snapshot(ctx: ServiceContext, campaign_id: int, level: str) -> Iterator[str]:
    with ctx.db.snapshot() as session:
        yield from _csv_pieces(_csv_rows(session, campaign_id, level))


def export_campaign(session: Session, campaign_id: int, *, fmt: str, level: str) -> tuple[str, str]:
    """The export as ``(body, media_type)`` in memory: the JSON document, or one level as CSV (the
    same text :func:`stream_export` and :func:`stream_csv` send in pieces).

    Raises:
        CampaignNotFound, InvalidInput.
    """
    if fmt == "json":
        return build_export(session, campaign_id).model_dump_json(), "application/json"
    if fmt == "csv":
        _check_level(level)
        return "".join(_csv_pieces(_csv_rows(session, campaign_id, level))), "text/csv"
    raise InvalidInput(f"format must be json or csv, got {fmt!r}", code="invalid_format")


# ----------------------------------------------------------------------------- import


def _write_import(
    session: Session, doc: CampaignExport, settings: CampaignCreate, now: datetime, actor: str
) -> int:
    c = doc.campaign
    evaluators = c.evaluators or list(EVALUATOR_KINDS)
    campaign = Campaign(
        **c.model_dump(exclude={"id"})
        | {
            "status": c.status.value,
            "evaluators": list(evaluators),
            "results_fidelity": settings.results_fidelity,
            "nominal_dimensions_mm": dict(settings.nominal_dimensions_mm or {}),
            "fabrication_precision_mm": settings.fabrication_precision_mm,
        }
    )
    session.add(campaign)
    session.flush()
    all_ids = [t.trial_id for w in doc.wafers for r in w.robots for t in r.trials]
    clash = bool(all_ids) and any(
        session.scalars(
            select(ControllerTrial.id).where(ControllerTrial.trial_id.in_(all_ids[i : i + 500]))
        ).first()
        for i in range(0, len(all_ids), 500)
    )

    def tid(value: uuid.UUID | None) -> uuid.UUID | None:
        if value is None or not clash:
            return value
        return uuid.uuid5(value, f"fabloop-import:{campaign.id}")

    robot_ids: dict[tuple[int, int], int] = {}
    wafer_ids: dict[int, int] = {}
    ended: list[tuple[int, int]] = []
    pending_trials: list[tuple[Robot, TrialExport]] = []
    for w in doc.wafers:
        wafer = Wafer(
            campaign_id=campaign.id, **w.model_dump(exclude={"id", "robots"}) | {"status": w.status.value}
        )
        session.add(wafer)
        session.flush()
        wafer_ids[w.index] = wafer.id
        for r in w.robots:
            fields = (
                r.model_dump(exclude={"id", "trials"})
                | recounted(r, campaign.results_fidelity)
                | {"status": r.status.value}
            )
            if r.status == RobotStatus.CLAIMED:
                # its lease stays with the source server: ready again, the attempt given back
                fields |= {
                    "status": RobotStatus.READY.value,
                    "claimed_by": None,
                    "attempts": max(0, r.attempts - 1),
                    "ready_at": now,
                }
                ended.append((w.index, r.slot))
            robot = Robot(wafer_id=wafer.id, campaign_id=campaign.id, **fields)
            robot.best_trial_id = tid(robot.best_trial_id)
            session.add(robot)
            session.flush()
            robot_ids[(w.index, r.slot)] = robot.id
            pending_trials.extend((robot, t) for t in r.trials)
    claim_ids: dict[tuple[int, int], int] = {}
    for cl in doc.claims:
        rid = robot_ids[(cl.wafer_index, cl.slot)]
        fields = cl.model_dump(exclude={"id", "wafer_index", "slot"}) | {"status": cl.status.value}
        if cl.status == ClaimStatus.ACTIVE:
            fields |= {"status": ClaimStatus.RELEASED.value, "ended_at": now, "end_reason": IMPORT_END_REASON}
        claim = Claim(robot_id=rid, campaign_id=campaign.id, token_id=None, **fields)
        session.add(claim)
        session.flush()
        claim_ids[(rid, cl.epoch)] = claim.id
    for robot, t in pending_trials:
        session.add(
            ControllerTrial(
                robot_id=robot.id,
                campaign_id=campaign.id,
                trial_id=tid(t.trial_id),
                claim_id=claim_ids.get((robot.id, t.claim_epoch)) if t.claim_epoch else None,
                provenance_kind=str(t.provenance.get("kind", "sim")),
                **t.model_dump(exclude={"id", "trial_id", "claim_epoch", "fidelity"})
                | {"phase": t.phase.value},
            )
        )
    for e in doc.events:
        session.add(
            Event(
                campaign_id=campaign.id,
                at=e.at,
                kind=e.kind,
                actor=e.actor,
                data=e.data | {IMPORTED_MARK: True},
                wafer_id=wafer_ids.get(e.wafer_index) if e.wafer_index is not None else None,
                robot_id=robot_ids.get((e.robot_at[0], e.robot_at[1])) if e.robot_at is not None else None,
            )
        )
    session.flush()
    repository.add_event(
        session,
        campaign_id=campaign.id,
        kind="campaign_imported",
        at=now,
        actor=actor,
        source_campaign=c.name,
        source_campaign_id=c.id,
        exported_at=doc.exported_at.isoformat(),
        code_version=doc.code_version,
        trial_ids_remapped=clash,
        leases_ended=[list(at) for at in ended],
    )
    session.flush()
    return campaign.id


def import_campaign(ctx: ServiceContext, doc: CampaignExport, principal: Principal) -> CampaignPublic:
    """Create a new campaign from an export document (one transaction; nothing written on error).

    The document is checked as a whole first (:func:`service.import_validation.check_document`); its
    counts and bests are recomputed, its active leases ended and its events marked imported (the
    module's docstring).

    Raises:
        ImportInvalid: if the document is inconsistent, breaks a database constraint or holds a value
            the database cannot store.
    """
    settings = check_document(doc)

    def write(session: Session) -> CampaignPublic:
        try:
            with session.begin_nested():
                campaign_id = _write_import(session, doc, settings, ctx.clock.now(), principal.actor)
        except (IntegrityError, DataError) as exc:
            # DataError: a value the column cannot hold (an integer above INTEGER, a NUL in text on
            # PostgreSQL) is the document's fault, not the server's
            raise ImportInvalid(f"the document breaks a constraint: {type(exc.orig).__name__}") from None
        return campaigns.campaign_public(session, campaign_id)

    imported = ctx.db.write(write)
    ctx.wake_planner()  # an active campaign imported without an open wafer gets its next one
    return imported
