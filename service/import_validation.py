"""The checks a campaign import passes as a whole before anything is written (docs/reliability.md §3,
"Export and import").

An import document is read as the lab's data, and held to what the live server could have written:

- **Values**: every morphology within the campaign's morphology space and every controller within its
  controller space (``Space.validate``, the one bounds check and tolerance of the service); every
  trial as a worker could have posted it (``schemas.TrialReport``: finite numbers, rewards and metrics
  within ``schemas.REWARD_BOUND``, its provenance, ``wall_s``) and of a provenance the campaign admits;
  finite numbers and no NUL in free-form JSON (a trial's provenance, an event's data); texts without
  control characters (tab and line breaks allowed in notes and reasons, none in names); timestamps
  with a time zone.
- **Capacities**: wafers numbered 0 to n-1, at most ``wafer_budget`` of them not cancelled and at most
  one open; slots below ``wafer_capacity``; trial indices unique per robot, a worker's below
  ``trials_per_robot`` (plus ``sim_trials_per_robot``) and any below that plus the robot's trial count
  (staff manual trials take the next index); with a sim pass, a robot's worker trials of each fidelity
  within that fidelity's budget (``schemas.trial_budget``), and sim-pass claims only on such a campaign; ``attempts`` at most ``max_attempts`` and ``failures`` at most
  ``max_failures``; a robot's ``epoch`` is the number of its claims, numbered 1 to ``epoch``.
- **States**: a proposed or ordered wafer's robots await fabrication; a fabricated wafer has no claimed
  or done robot; a fabricated or testing wafer has no robot awaiting fabrication and at least one that
  is not terminal (else it would have completed); a complete or cancelled wafer's robots are all
  terminal; a complete or cancelled campaign has no open wafer; a robot is ``claimed`` exactly when it
  has one active claim, of its current epoch; a ``done`` robot has trials (a physical trial when the
  campaign's results fidelity is ``physical``); a robot awaiting fabrication has none. Each trial's
  ``claim_epoch`` names a claim of its robot.
- **Counts and bests** are not trusted: a robot's ``n_trials``, ``best_reward_any``, ``best_reward`` and
  ``best_trial_id`` are recomputed from its trials by :func:`recounted` (the bests only on a ``done``
  robot, as the server sets them when a robot finishes, over the trials of the campaign's results
  fidelity), whatever the document says. A trial's ``fidelity``, when given, agrees with its provenance. The campaign's
  counts are always computed from its rows.

A refusal is :class:`~service.errors.ImportInvalid` (422 ``import_invalid``) naming the wafer index,
slot and trial index it is about.
"""

from __future__ import annotations

import math
import re
import uuid
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ValidationError

from optimizer import Space
from service import repository
from service.errors import ImportInvalid
from service.models import TERMINAL_ROBOT_STATES, ControllerTrial
from service.schemas import (
    EVALUATOR_KINDS,
    FIDELITY_OF,
    PROVENANCE_OF,
    CampaignCreate,
    CampaignStatus,
    ClaimStatus,
    Fidelity,
    RobotStatus,
    TrialReport,
    WaferStatus,
    check_controller,
    optimizer_space,
    trial_budget,
)

if TYPE_CHECKING:
    from service.exports import CampaignExport, ClaimExport, RobotExport, TrialExport, WaferExport

#: Wafer states in which a wafer is open (the planner proposes the next one only when none is).
OPEN_WAFER_STATES = frozenset(
    {WaferStatus.PROPOSED, WaferStatus.ORDERED, WaferStatus.FABRICATED, WaferStatus.TESTING}
)
#: Robot states each wafer state admits (besides the checks on the whole wafer).
_ROBOTS_OF: dict[WaferStatus, frozenset[RobotStatus]] = {
    WaferStatus.PROPOSED: frozenset({RobotStatus.AWAITING_FABRICATION}),
    WaferStatus.ORDERED: frozenset({RobotStatus.AWAITING_FABRICATION}),
    # the first claim moves a fabricated wafer to testing, so it has no claimed or done robot
    WaferStatus.FABRICATED: frozenset(RobotStatus)
    - {RobotStatus.AWAITING_FABRICATION, RobotStatus.CLAIMED, RobotStatus.DONE},
    WaferStatus.TESTING: frozenset(RobotStatus) - {RobotStatus.AWAITING_FABRICATION},
    WaferStatus.COMPLETE: frozenset(TERMINAL_ROBOT_STATES),
    WaferStatus.CANCELLED: frozenset(TERMINAL_ROBOT_STATES),
}
#: Free text (notes, reasons): no control characters but tab and line breaks (``schemas.Notes``).
_TEXT = re.compile(r"^[^\x00-\x08\x0b\x0c\x0e-\x1f\x7f]*$")
#: Names (workers, actors): no control characters at all (``schemas.Name``).
_NAME = re.compile(r"^[^\x00-\x1f\x7f]*$")
_NAME_FIELDS = frozenset({"worker", "actor", "claimed_by", "po", "name", "strategy", "init_design"})
#: An event kind as the server writes them (``robot_done``).
_KIND = re.compile(r"^[a-z][a-z0-9_]*$")
#: Deepest nesting of free-form JSON (provenance, event data) an import may hold.
_JSON_DEPTH_MAX = 16


def check_document(doc: CampaignExport) -> CampaignCreate:
    """Check an export document as a whole (the module's rules) before anything is written.

    Returns:
        The campaign's settings as a new campaign would have them (fabrication defaults filled in).

    Raises:
        ImportInvalid: naming the first rule the document breaks, by wafer index, slot and trial index.
    """
    settings = _settings(doc)
    _check_fields(doc)
    _check_wafers(doc, settings)
    claims = _claims_by_robot(doc)
    m_space = optimizer_space(settings.morphology_space)
    c_space = optimizer_space(settings.controller_space)
    trial_ids: set[uuid.UUID] = set()
    for w in doc.wafers:
        for r in w.robots:
            where = f"wafer {w.index} slot {r.slot}"
            _check_point(m_space, r.morphology, f"{where}: morphology")
            robot_claims = claims.pop((w.index, r.slot), [])
            _check_robot(doc, w, r, robot_claims, where)
            _check_budgets(doc, r, robot_claims, where)
            for t in r.trials:
                _check_trial(doc, settings, c_space, r, t, f"{where} trial {t.index}")
                if t.trial_id in trial_ids:
                    raise ImportInvalid(f"{where} trial {t.index}: trial_id {t.trial_id} repeats")
                trial_ids.add(t.trial_id)
            if (
                r.status == RobotStatus.DONE
                and recounted(r, str(settings.results_fidelity))["best_reward"] is None
            ):
                raise ImportInvalid(
                    f"{where}: the robot is done but has no physical trial, and the campaign's results use "
                    "physical trials only"
                )
    if claims:
        w_index, slot = next(iter(claims))
        raise ImportInvalid(f"claim of unknown robot (wafer {w_index}, slot {slot})")
    _check_events(doc)
    return settings


def recounted(r: RobotExport, results_fidelity: str) -> dict[str, Any]:
    """A robot's counts and bests recomputed from its trials (never the document's): ``n_trials``,
    ``best_reward_any``, and ``best_reward`` / ``best_trial_id`` on a ``done`` robot (``None`` on others,
    whose best is not final yet), as ``repository.best_of_trials`` computes them when a robot finishes:
    over the trials of the campaign's ``results_fidelity``."""
    rows = [
        ControllerTrial(
            index=t.index,
            reward=t.reward,
            phase=t.phase.value,
            trial_id=t.trial_id,
            provenance_kind=_kind(t),
        )
        for t in r.trials
    ]
    best, best_id, best_any = repository.best_of_trials(rows, results_fidelity)
    done = r.status == RobotStatus.DONE
    return {
        "n_trials": len(rows),
        "best_reward_any": best_any,
        "best_reward": best if done else None,
        "best_trial_id": best_id if done else None,
    }


# ----------------------------------------------------------------------------- the parts


def _kind(t: TrialExport) -> str:
    """A trial's provenance kind as the import stores it (``sim`` when the document names none)."""
    return str(t.provenance.get("kind", "sim"))


def _settings(doc: CampaignExport) -> CampaignCreate:
    c = doc.campaign
    evaluators = c.evaluators or list(EVALUATOR_KINDS)
    results_fidelity = c.results_fidelity
    if results_fidelity is None and "sim" in evaluators:
        results_fidelity = "any"  # an export made before the setting: its simulated trials counted
    try:
        return CampaignCreate(
            name=c.name,
            strategy=c.strategy,
            morphology_space=c.morphology_space,
            controller_space=c.controller_space,
            wafer_capacity=c.wafer_capacity,
            wafer_budget=c.wafer_budget,
            trials_per_robot=c.trials_per_robot,
            n_init_controllers=c.n_init_controllers,
            init_design=c.init_design,
            ucb=c.ucb,
            seed=c.seed,
            auto_fabricate=c.auto_fabricate,
            lease_s=c.lease_s,
            max_attempts=c.max_attempts,
            evaluators=evaluators,
            max_failures=c.max_failures,
            results_fidelity=results_fidelity,
            sim_trials_per_robot=c.sim_trials_per_robot,
            nominal_dimensions_mm=c.nominal_dimensions_mm,
            fabrication_precision_mm=c.fabrication_precision_mm,
            notes=c.notes,
        )
    except ValidationError as exc:
        raise ImportInvalid(f"campaign config is invalid: {exc.errors()[0]['msg']}") from None


def _label(model: BaseModel) -> str:
    """The lab's name of one part of a document, for the messages of :func:`_check_fields`."""
    name = type(model).__name__
    if name == "WaferExport":
        return f"wafer {model.index}"  # type: ignore[attr-defined]
    if name == "RobotExport":
        return f"slot {model.slot}"  # type: ignore[attr-defined]
    if name == "TrialExport":
        return f"trial {model.index}"  # type: ignore[attr-defined]
    if name == "ClaimExport":
        return f"claim of wafer {model.wafer_index} slot {model.slot} epoch {model.epoch}"  # type: ignore[attr-defined]
    if name == "EventExport":
        return f"event {model.kind!r} at {model.at.isoformat()}"  # type: ignore[attr-defined]
    if name == "CampaignConfigExport":
        return "campaign"
    return "document"


def _walk(model: BaseModel, where: str) -> Iterator[tuple[str, str, Any]]:
    """``(where, field, value)`` of every scalar field of a document, nested parts included."""
    for field in type(model).model_fields:
        value = getattr(model, field)
        items = value if isinstance(value, list) else [value]
        for item in items:
            if isinstance(item, BaseModel):
                yield from _walk(item, f"{where} {_label(item)}".strip())
            else:
                yield where, field, item


def _check_fields(doc: CampaignExport) -> None:
    """Texts without control characters, timestamps with a zone that UTC can hold, finite free JSON."""
    for where, field, value in _walk(doc, ""):
        at = f"{where or 'document'}: {field}"
        if isinstance(value, str):
            pattern = _NAME if field in _NAME_FIELDS else _TEXT
            if not pattern.match(value):
                raise ImportInvalid(f"{at} holds a control character")
        elif isinstance(value, datetime):
            if value.tzinfo is None:
                raise ImportInvalid(f"{at} has no time zone")
            try:
                value.astimezone(UTC)
            except OverflowError:
                raise ImportInvalid(f"{at} is out of range") from None
        elif isinstance(value, dict | list | float):
            _check_json(value, at, 0)


def _check_json(value: Any, at: str, depth: int) -> None:
    """Free-form JSON as the database stores it on both backends: finite numbers, no NUL, bounded depth."""
    if depth > _JSON_DEPTH_MAX:
        raise ImportInvalid(f"{at} nests deeper than {_JSON_DEPTH_MAX} levels")
    if isinstance(value, float) and not math.isfinite(value):
        raise ImportInvalid(f"{at} holds a number that is not finite ({value})")
    if isinstance(value, str) and "\x00" in value:
        raise ImportInvalid(f"{at} holds a NUL character")
    if isinstance(value, dict):
        for k, v in value.items():
            _check_json(k, at, depth + 1)
            _check_json(v, at, depth + 1)
    elif isinstance(value, list | tuple):
        for v in value:
            _check_json(v, at, depth + 1)


def _check_wafers(doc: CampaignExport, settings: CampaignCreate) -> None:
    c = doc.campaign
    indices = sorted(w.index for w in doc.wafers)
    if len(set(indices)) != len(indices):
        raise ImportInvalid("wafer indices repeat")
    if indices != list(range(len(indices))):
        raise ImportInvalid(
            f"the wafers are numbered {indices}; a campaign's {len(indices)} wafers are numbered 0 to "
            f"{len(indices) - 1}"
        )
    kept = [w.index for w in doc.wafers if w.status != WaferStatus.CANCELLED]
    if len(kept) > settings.wafer_budget:
        raise ImportInvalid(
            f"{len(kept)} wafers are not cancelled; the campaign's wafer budget is {settings.wafer_budget}"
        )
    open_ = sorted((w.index, w.status.value) for w in doc.wafers if w.status in OPEN_WAFER_STATES)
    if len(open_) > 1:
        raise ImportInvalid(
            f"wafers {' and '.join(str(i) for i, _ in open_)} are all open; a campaign has at most one "
            "open wafer (proposed, ordered, fabricated or testing)"
        )
    if open_ and c.status != CampaignStatus.ACTIVE:
        raise ImportInvalid(f"the campaign is {c.status.value} but wafer {open_[0][0]} is {open_[0][1]}")
    for w in doc.wafers:
        allowed = _ROBOTS_OF[w.status]
        for r in sorted(w.robots, key=lambda r: r.slot):
            if r.slot >= settings.wafer_capacity:
                raise ImportInvalid(
                    f"wafer {w.index} slot {r.slot}: the campaign's wafers have {settings.wafer_capacity} "
                    f"slots (0 to {settings.wafer_capacity - 1})"
                )
            if r.status not in allowed:
                raise ImportInvalid(
                    f"wafer {w.index} slot {r.slot}: a robot cannot be {r.status.value} "
                    f"on a {w.status.value} wafer"
                )
        if w.status in (WaferStatus.FABRICATED, WaferStatus.TESTING) and all(
            r.status in TERMINAL_ROBOT_STATES for r in w.robots
        ):
            raise ImportInvalid(
                f"wafer {w.index} is {w.status.value} but has no robot left to test (it would have completed)"
            )


def _claims_by_robot(doc: CampaignExport) -> dict[tuple[int, int], list[ClaimExport]]:
    out: dict[tuple[int, int], list[ClaimExport]] = {}
    for cl in doc.claims:
        out.setdefault((cl.wafer_index, cl.slot), []).append(cl)
    return out


def _check_robot(
    doc: CampaignExport, w: WaferExport, r: RobotExport, claims: Sequence[ClaimExport], where: str
) -> None:
    c = doc.campaign
    seen = set()
    for t in r.trials:
        if t.index in seen:
            raise ImportInvalid(f"{where} trial {t.index}: the index repeats")
        seen.add(t.index)
    if r.attempts > c.max_attempts:
        raise ImportInvalid(f"{where}: {r.attempts} attempts, but the campaign allows {c.max_attempts}")
    if r.failures > c.max_failures:
        raise ImportInvalid(f"{where}: {r.failures} failures, but the campaign allows {c.max_failures}")
    epochs = sorted(cl.epoch for cl in claims)
    if len(epochs) != r.epoch or epochs != list(range(1, r.epoch + 1)):
        raise ImportInvalid(
            f"{where}: epoch {r.epoch}, but its claims have epochs {epochs} "
            "(each claim raises a robot's epoch by one, from 1)"
        )
    active = [cl for cl in claims if cl.status == ClaimStatus.ACTIVE]
    if r.status == RobotStatus.CLAIMED and (len(active) != 1 or active[0].epoch != r.epoch):
        raise ImportInvalid(f"{where}: the robot is claimed, but has no active claim of its epoch {r.epoch}")
    if r.status != RobotStatus.CLAIMED and active:
        raise ImportInvalid(
            f"{where}: the robot is {r.status.value}, but its claim of epoch {active[0].epoch} is active"
        )
    if r.status == RobotStatus.DONE and not r.trials:
        raise ImportInvalid(f"{where}: the robot is done but has no trial")
    if r.status == RobotStatus.AWAITING_FABRICATION and r.trials:
        raise ImportInvalid(f"{where}: the robot awaits fabrication but has trials")


def _check_point(space: Space, values: Sequence[float], where: str) -> None:
    try:
        check_controller(space, values)
    except ValueError as exc:
        message = str(exc).replace("controller has", "it has").replace(" of point #0", "")
        raise ImportInvalid(f"{where}: {message}") from None


def _check_trial(
    doc: CampaignExport,
    settings: CampaignCreate,
    c_space: Space,
    r: RobotExport,
    t: TrialExport,
    where: str,
) -> None:
    try:
        TrialReport(
            epoch=t.claim_epoch or 1,
            trial_id=t.trial_id,
            index=t.index,
            controller=t.controller,
            reward=t.reward,
            phase=t.phase,
            provenance=t.provenance,
            metrics=t.metrics,
            wall_s=t.wall_s,
        )
    except ValidationError as exc:
        error = exc.errors()[0]
        loc = ".".join(str(p) for p in error["loc"])
        raise ImportInvalid(f"{where}: {loc}: {error['msg']}") from None
    _check_point(c_space, t.controller, f"{where}: controller")
    kind = _kind(t)
    admitted = settings.evaluators or list(EVALUATOR_KINDS)
    if not any(PROVENANCE_OF[e] == kind for e in admitted):
        raise ImportInvalid(
            f"{where}: a {kind} trial, but the campaign admits {', '.join(admitted)} evaluators only"
        )
    if t.fidelity is not None and t.fidelity != FIDELITY_OF[kind]:
        raise ImportInvalid(
            f"{where}: fidelity {t.fidelity!r}, but a trial of provenance {kind!r} is {FIDELITY_OF[kind]!r}"
        )
    budget = doc.campaign.trials_per_robot + doc.campaign.sim_trials_per_robot
    named = "trials_per_robot" + (" + sim_trials_per_robot" if doc.campaign.sim_trials_per_robot else "")
    if t.claim_epoch is not None:
        if t.claim_epoch > r.epoch:
            raise ImportInvalid(f"{where}: claim_epoch {t.claim_epoch} names no claim of the robot")
        if t.index >= budget:
            raise ImportInvalid(f"{where}: a worker's trial index is below the campaign's {named} ({budget})")
    if t.index >= budget + len(r.trials):
        raise ImportInvalid(
            f"{where}: the index is past {named} ({budget}) plus the robot's {len(r.trials)} trials"
        )


def _check_budgets(doc: CampaignExport, r: RobotExport, claims: Sequence[ClaimExport], where: str) -> None:
    """A campaign with a sim pass: a robot's worker trials of each fidelity within that fidelity's budget
    (``schemas.trial_budget``), as the server holds worker posts to it; only such a campaign has
    sim-pass claims."""
    c = doc.campaign
    if c.sim_trials_per_robot <= 0:
        if any(cl.sim_pass for cl in claims):
            raise ImportInvalid(f"{where}: a claim is marked sim_pass, but the campaign has no sim pass")
        return
    counts: dict[Fidelity, int] = {}
    for t in r.trials:
        if t.claim_epoch is not None:
            kind = FIDELITY_OF[_kind(t)]
            counts[kind] = counts.get(kind, 0) + 1
    for fidelity, n in sorted(counts.items()):
        limit, _counted = trial_budget(c.trials_per_robot, c.sim_trials_per_robot, fidelity)
        if n > limit:
            setting = "sim_trials_per_robot" if fidelity == "simulated" else "trials_per_robot"
            raise ImportInvalid(
                f"{where}: {n} {fidelity} worker trials, past the campaign's {setting} ({limit})"
            )


def _check_events(doc: CampaignExport) -> None:
    slots = {(w.index, r.slot) for w in doc.wafers for r in w.robots}
    indices = {w.index for w in doc.wafers}
    for e in doc.events:
        if not _KIND.match(e.kind):
            raise ImportInvalid(f"event {e.kind!r} at {e.at.isoformat()}: not an event kind")
        if e.robot_at is not None and tuple(e.robot_at) not in slots:
            raise ImportInvalid(f"event of unknown robot {list(e.robot_at)}")
        if e.wafer_index is not None and e.wafer_index not in indices:
            raise ImportInvalid(f"event of unknown wafer {e.wafer_index}")
