"""What the dashboard pages show, read with one query per level (campaign, wafers, robots, trials).

``campaign_data`` is the JSON the campaign page polls; it is rebuilt only when :func:`state_tag` (one
aggregate query over the trial and event logs, which every visible change appends to) moves. Plotted
series are reduced to what a chart can show: best-so-far curves keep only the points where the best
changes (a step line through them is exact), and the learning curves keep the newest robots.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict, defaultdict
from collections.abc import Sequence
from datetime import datetime
from typing import Any, overload

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from service import repository
from service.dashboard import todo
from service.dashboard.attachments import cross_public, gait_url
from service.dashboard.correlation import CORRELATIONS, CorrelationCache
from service.dashboard.gp_slices import SLICES, SliceCache
from service.errors import CampaignNotFound
from service.models import Campaign, ControllerTrial, CrossEvaluation, Event, Robot, RobotGait, Wafer
from service.schemas import (
    PHYSICAL_EVALUATORS,
    RobotStatus,
    WaferStatus,
    counts_toward_results,
    fidelity_of,
)

#: Bumped when the data's layout changes (part of the ETag, so browsers drop old copies).
DATA_FORMAT = 3
#: Learning curves of at most this many robots (the newest) are sent.
CURVE_ROBOTS_MAX = 240
#: The unit of a reward: a distance walked along the heading, ``dx - 0.1 |dy|`` (docs/algorithm.md §2).
REWARD_UNIT = "m"
#: Events that put a robot in ``needs_attention`` (their ``reason`` says why).
_ATTENTION_EVENTS = ("robot_needs_attention", "claim_expired", "claim_quarantined")
_DONE = RobotStatus.DONE.value
_CANCELLED = WaferStatus.CANCELLED.value
_COMPLETE = WaferStatus.COMPLETE.value


def _mixed(evaluators: Sequence[str]) -> bool:
    """Whether a campaign is mixed-fidelity: it admits ``sim`` and a physical evaluator kind."""
    return "sim" in evaluators and any(k in PHYSICAL_EVALUATORS for k in evaluators)


def _iso(value: datetime | None) -> str | None:
    return value.isoformat() if value is not None else None


@overload
def _f(value: float, digits: int = 6) -> float: ...
@overload
def _f(value: float | None, digits: int = 6) -> float | None: ...
def _f(value: float | None, digits: int = 6) -> float | None:
    return None if value is None else float(f"{value:.{digits}g}")


class ResponseCache:
    """The last few rendered data answers by ETag, so several open pages cost one build per change.

    Only answers whose GP slices are fresh are stored (a pending one must be rebuilt once the fit lands).
    """

    def __init__(self, size: int = 32) -> None:
        self.size = size
        self._items: OrderedDict[tuple[str, str], bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, database: str, etag: str) -> bytes | None:
        """The answer stored for ``etag`` of the database at URL ``database``, if any."""
        with self._lock:
            body = self._items.get((database, etag))
            if body is not None:
                self._items.move_to_end((database, etag))
            return body

    def put(self, database: str, etag: str, body: bytes) -> None:
        """Store an answer (the least recently used one goes when full)."""
        with self._lock:
            self._items[database, etag] = body
            self._items.move_to_end((database, etag))
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def clear(self) -> None:
        """Forget every answer."""
        with self._lock:
            self._items.clear()


#: The process-wide cache of data answers.
RESPONSES = ResponseCache()


# ----------------------------------------------------------------------------- the campaign list


def campaign_rows(session: Session, *, before: int | None, limit: int) -> list[dict[str, Any]]:
    """One page of the campaign list, newest first (three queries for the whole page)."""
    campaigns = repository.list_campaigns(session, before=before, limit=limit)
    ids = [c.id for c in campaigns]
    complete: dict[int, int] = {}
    best: dict[int, float | None] = {}
    done: dict[int, int] = {}
    if ids:
        complete = dict(
            session.execute(
                select(Wafer.campaign_id, func.count())
                .where(Wafer.campaign_id.in_(ids), Wafer.status == WaferStatus.COMPLETE.value)
                .group_by(Wafer.campaign_id)
            ).all()
        )
        for cid, top, n in session.execute(
            select(Robot.campaign_id, func.max(Robot.best_reward), func.count())
            .where(Robot.campaign_id.in_(ids), Robot.status == RobotStatus.DONE.value)
            .group_by(Robot.campaign_id)
        ).all():
            best[cid], done[cid] = top, n
    return [
        {
            "id": c.id,
            "name": c.name,
            "status": c.status,
            "strategy": c.strategy,
            "wafers_complete": complete.get(c.id, 0),
            "wafer_budget": c.wafer_budget,
            "robots_done": done.get(c.id, 0),
            "best_reward": best.get(c.id),
            "created_at": c.created_at,
        }
        for c in campaigns
    ]


# ----------------------------------------------------------------------------- the campaign page


def state_tag(session: Session, campaign_id: int) -> str:
    """A short digest that changes whenever anything the campaign page shows changes.

    Raises:
        CampaignNotFound: if there is no such campaign.
    """
    trials = select(func.count(ControllerTrial.id), func.max(ControllerTrial.id)).where(
        ControllerTrial.campaign_id == campaign_id
    )
    n_trials, last_trial = session.execute(trials).one()
    row = session.execute(
        select(
            select(Campaign.status).where(Campaign.id == campaign_id).scalar_subquery(),
            select(Campaign.created_at).where(Campaign.id == campaign_id).scalar_subquery(),
            select(func.max(Event.id)).where(Event.campaign_id == campaign_id).scalar_subquery(),
        )
    ).one()
    status, created_at, last_event = row
    if status is None:
        raise CampaignNotFound(f"campaign {campaign_id} does not exist")
    # created_at tells a campaign from another one reusing its id (a database rebuilt under the server).
    raw = f"{DATA_FORMAT}:{campaign_id}:{created_at}:{status}:{n_trials}:{last_trial}:{last_event}"
    return hashlib.sha256(raw.encode()).hexdigest()[:20]


def campaign_header(session: Session, campaign_id: int) -> dict[str, Any]:
    """The static part of the campaign page (what does not change while it is open).

    Raises:
        CampaignNotFound.
    """
    c = repository.get(session, Campaign, campaign_id)
    return {
        "id": c.id,
        "name": c.name,
        "status": c.status,
        "strategy": c.strategy,
        "notes": c.notes,
        "wafer_capacity": c.wafer_capacity,
        "wafer_budget": c.wafer_budget,
        "trials_per_robot": c.trials_per_robot,
        "auto_fabricate": c.auto_fabricate,
        "evaluators": list(c.evaluators),
        "max_failures": c.max_failures,
        "results_fidelity": c.results_fidelity,
        "sim_trials_per_robot": c.sim_trials_per_robot,
        "mixed_fidelity": _mixed(c.evaluators),
        "seed": c.seed,
        "created_at": c.created_at,
        "morphology_space": list(c.morphology_space),
        "controller_space": list(c.controller_space),
    }


def _running_best(values: Sequence[tuple[int, float]]) -> list[list[float]]:
    """The points ``[x, best so far]`` where the best changes, plus the last point."""
    out: list[list[float]] = []
    best: float | None = None
    for x, v in values:
        if best is None or v > best:
            best = v
            out.append([x, _f(v)])
    if values and out and out[-1][0] != values[-1][0]:
        out.append([values[-1][0], out[-1][1]])  # the best so far is the last change's
    return out


def models_fresh(data: dict[str, Any]) -> bool:
    """Whether the display models of a :func:`campaign_data` answer are fitted for its state (the GP
    slices, and the learned correlation when the campaign has one): only then may it be cached."""
    correlation = data.get("correlation") or {}
    return bool(data["gp"].get("fresh", True) and correlation.get("fresh", True))


def campaign_data(
    session: Session,
    campaign_id: int,
    *,
    tag: str,
    slices: SliceCache = SLICES,
    gp_wait_s: float = 0.0,
    correlations: CorrelationCache = CORRELATIONS,
) -> dict[str, Any]:
    """Everything the campaign page draws: the to-do strip, wafer cards, Fig. 3 curves, Fig. 4 slices,
    learning curves, the best robot (its gait and controller), Table I, the order sheet and the choices
    of the staff forms (the last three and the counters from :mod:`service.dashboard.todo`).

    A mixed-fidelity campaign (it admits ``sim`` and a physical kind) also gets each robot's trials of
    each fidelity (``n_simulated``, ``n_physical``), its sim pass progress when the campaign has one
    (``sim_pass``: ``done`` of ``budget``, docs/runbook.md "A mixed-fidelity campaign"), and the learned
    correlation of its simulated and physical rewards (``correlation``,
    :mod:`service.dashboard.correlation`; ``None`` on a campaign of one fidelity).

    Raises:
        CampaignNotFound.
    """
    c = repository.get(session, Campaign, campaign_id)
    wafers = session.execute(
        select(
            Wafer.id,
            Wafer.index,
            Wafer.status,
            Wafer.notes,
            Wafer.proposed_at,
            Wafer.ordered_at,
            Wafer.fabricated_at,
            Wafer.completed_at,
            Wafer.cancelled_at,
        )
        .where(Wafer.campaign_id == campaign_id)
        .order_by(Wafer.index)
    ).all()
    robots = session.execute(
        select(
            Robot.id,
            Robot.wafer_id,
            Robot.slot,
            Robot.morphology,
            Robot.status,
            Robot.claimed_by,
            Robot.n_trials,
            Robot.best_reward,
            Robot.best_reward_any,
            Robot.attempts,
            Robot.failures,
            Robot.best_trial_id,
            Robot.done_at,
        )
        .where(Robot.campaign_id == campaign_id)
        .order_by(Robot.id)
    ).all()
    # Thousands of rows: read them as plain tuples on the session's connection (no ORM row handling).
    trials = (
        session.connection()
        .execute(
            select(
                ControllerTrial.robot_id,
                ControllerTrial.index,
                ControllerTrial.reward,
                ControllerTrial.provenance_kind,
            )
            .where(ControllerTrial.campaign_id == campaign_id)
            .order_by(ControllerTrial.id)
        )
        .all()
    )
    # The curves and the running bests are the campaign's results: its results fidelity's trials only;
    # the others are counted per robot and marked (``n_simulated``).
    results_trials = [t for t in trials if counts_toward_results(t[3], c.results_fidelity)]
    n_simulated: defaultdict[int, int] = defaultdict(int)
    for t in trials:
        if fidelity_of(t[3]) == "simulated":
            n_simulated[t[0]] += 1
    mixed = _mixed(c.evaluators)
    correlation = None
    if mixed:
        total_simulated = sum(n_simulated.values())
        correlation = correlations.lookup(
            session,
            campaign_id,
            [*c.morphology_space, *c.controller_space],
            n_simulated=total_simulated,
            n_physical=len(trials) - total_simulated,
            wait_s=gp_wait_s,
        )
    gaits = {
        r.robot_id: r
        for r in session.execute(
            select(RobotGait.robot_id, RobotGait.width, RobotGait.height, RobotGait.sha256).where(
                RobotGait.campaign_id == campaign_id
            )
        ).all()
    }
    cross = session.get(CrossEvaluation, campaign_id)

    # ``Row.index`` is also the tuple method, so the column is read by name.
    wafer_index: dict[int, int] = {w.id: int(w._mapping["index"]) for w in wafers}
    by_wafer: dict[int, list[Any]] = defaultdict(list)
    for r in robots:
        by_wafer[r.wafer_id].append(r)
    params = list(c.morphology_space)

    sim_budget = c.sim_trials_per_robot

    def robot_json(r: Any) -> dict[str, Any]:
        simulated = n_simulated.get(r.id, 0)
        sim_pass = None
        if sim_budget > 0:
            sim_pass = {"done": min(simulated, sim_budget), "budget": sim_budget}
        return {
            "id": r.id,
            "slot": r.slot,
            "morphology": [_f(v) for v in r.morphology],
            "status": r.status,
            "claimed_by": r.claimed_by,
            "n_trials": r.n_trials,
            "n_simulated": simulated,
            "n_physical": r.n_trials - simulated,
            "sim_pass": sim_pass,
            "best_reward": _f(r.best_reward),
            "best_reward_any": _f(r.best_reward_any),
            "attempts": r.attempts,
            "failures": r.failures,
            "label": todo.robot_label(wafer_index[r.wafer_id], r.slot),
            "gait_url": f"{gait_url(r.id)}?v={gaits[r.id].sha256[:12]}" if r.id in gaits else None,
        }

    wafer_cards = [
        {
            "id": w.id,
            "index": w.index,
            "status": w.status,
            "notes": w.notes,
            "proposed_at": _iso(w.proposed_at),
            "ordered_at": _iso(w.ordered_at),
            "fabricated_at": _iso(w.fabricated_at),
            "completed_at": _iso(w.completed_at),
            "cancelled_at": _iso(w.cancelled_at),
            "robots": [robot_json(r) for r in sorted(by_wafer[w.id], key=lambda r: r.slot)],
            "order_sheet_csv": f"/dashboard/campaigns/{campaign_id}/wafers/{w.index}/order-sheet.csv",
            "order_sheet_json": f"/dashboard/campaigns/{campaign_id}/wafers/{w.index}/order-sheet.json",
            "order_sheet_html": f"/dashboard/campaigns/{campaign_id}/wafers/{w.index}/order-sheet.html",
        }
        for w in wafers
    ]

    # Fig. 3: best-so-far against fabrication cycles, morphologies and experiments.
    done = [r for r in robots if r.status == _DONE and r.best_reward is not None]
    cycles: list[list[float]] = []
    best = None
    cycle = 0
    for w in wafers:
        if w.status == _CANCELLED:
            continue  # not fabricated, not counted against the budget
        cycle += 1
        tuned = [r.best_reward for r in by_wafer[w.id] if r.status == _DONE]
        tuned = [v for v in tuned if v is not None]
        if tuned:
            best = max(tuned) if best is None else max(best, *tuned)
        if best is not None and (tuned or w.status == _COMPLETE):
            cycles.append([cycle, _f(best)])
    by_done = sorted(done, key=lambda r: (r.done_at is None, r.done_at or datetime.min, r.id))
    morphologies = _running_best(
        [(k + 1, r.best_reward) for k, r in enumerate(by_done) if r.best_reward is not None]
    )
    experiments = _running_best([(k + 1, t[2]) for k, t in enumerate(results_trials)])

    # Per-robot controller learning curves (best so far against the trial index).
    per_robot: dict[int, list[tuple[int, float]]] = defaultdict(list)
    for robot_id, index, reward, _kind in results_trials:
        per_robot[robot_id].append((index, reward))
    curve_robots = [r for r in robots if per_robot.get(r.id)][-CURVE_ROBOTS_MAX:]
    curves = [
        {
            "robot_id": r.id,
            "wafer_index": wafer_index.get(r.wafer_id),
            "slot": r.slot,
            "status": r.status,
            "points": _running_best(sorted(per_robot[r.id])),
        }
        for r in curve_robots
    ]

    # Fig. 4: the morphology GP on (morphology, best reward) of the done robots, by id.
    X = [[float(v) for v in r.morphology] for r in done]
    y = [float(r.best_reward) for r in done]
    gp = slices.lookup(campaign_id, params, X, y, wait_s=gp_wait_s)

    best_robot = max(done, key=lambda r: (r.best_reward, -r.id)) if done else None
    best_json = None
    if best_robot is not None:
        best_json = {
            **robot_json(best_robot),
            "wafer_index": wafer_index.get(best_robot.wafer_id),
            "reward": _f(best_robot.best_reward),
            "reward_unit": REWARD_UNIT,
            "controller": _controller(session, best_robot.best_trial_id, c.controller_space),
            "fidelity": _fidelity(session, best_robot.best_trial_id),
        }

    cross_json = None
    if cross is not None:
        pub = cross_public(cross)
        labels = {r.id: f"w{wafer_index.get(r.wafer_id)}·s{r.slot}" for r in robots}
        cross_json = {
            **pub.model_dump(mode="json"),
            "labels": [labels.get(rid, f"robot {rid}") for rid in pub.robot_ids],
        }

    latest = wafer_cards[-1] if wafer_cards else None
    counts: defaultdict[str, int] = defaultdict(int)
    for r in robots:
        counts[r.status] += 1
    wafer_rows = [todo.WaferRow(index=wafer_index[w.id], status=w.status) for w in wafers]
    attention = _attention_reasons(session, [r.id for r in robots if r.status == RobotStatus.NEEDS_ATTENTION])
    robot_rows = [
        todo.RobotRow(
            wafer_index=wafer_index[r.wafer_id],
            slot=r.slot,
            status=r.status,
            n_trials=r.n_trials,
            attention=attention.get(r.id, ""),
        )
        for r in sorted(robots, key=lambda r: (wafer_index[r.wafer_id], r.slot))
    ]
    return {
        "version": tag,
        "campaign": {
            "id": c.id,
            "name": c.name,
            "status": c.status,
            "strategy": c.strategy,
            "wafer_capacity": c.wafer_capacity,
            "wafer_budget": c.wafer_budget,
            "wafers_complete": sum(1 for w in wafers if w.status == _COMPLETE),
            "trials_per_robot": c.trials_per_robot,
            "n_init_controllers": c.n_init_controllers,
            "morphology_space": params,
            "controller_space": list(c.controller_space),
            "robots": len(robots),
            "robots_done": len(done),
            "robots_by_status": dict(counts),
            "robot_counts": todo.robot_counts(wafer_rows, robot_rows),
            "trials": len(trials),
            "results_fidelity": c.results_fidelity,
            "mixed_fidelity": mixed,
            "sim_trials_per_robot": sim_budget,
            "best": best_json,
            "reward_unit": REWARD_UNIT,
            "completed_at": _iso(c.completed_at),
        },
        "todo": todo.todo(c.status, wafer_rows, robot_rows),
        "wafers": wafer_cards,
        "progress": {"cycles": cycles, "morphologies": morphologies, "experiments": experiments},
        "curves": curves,
        "gp": gp,
        "correlation": correlation,
        "gait": (
            {"robot_id": best_robot.id, "url": robot_json(best_robot)["gait_url"]}
            if best_robot is not None
            else {"robot_id": None, "url": None}
        ),
        "cross_evaluation": cross_json,
        "order_sheet": None
        if latest is None
        else {
            "wafer_id": latest["id"],
            "wafer_index": latest["index"],
            "status": latest["status"],
            "csv_url": latest["order_sheet_csv"],
            "json_url": latest["order_sheet_json"],
            "html_url": latest["order_sheet_html"],
            "rows": [
                {"slot": r["slot"], "label": r["label"], "status": r["status"], "morphology": r["morphology"]}
                for r in latest["robots"]
            ],
        },
        "choices": todo.choices(c.status, wafer_rows, robot_rows),
    }


def _fidelity(session: Session, trial_id: Any) -> str | None:
    """The fidelity of a trial, ``simulated`` or ``physical`` (``None`` if not found)."""
    trial = None if trial_id is None else repository.find_trial(session, trial_id)
    return None if trial is None else fidelity_of(trial.provenance_kind)


def _controller(session: Session, trial_id: Any, space: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The controller of a trial as ``{name, value, unit}`` per parameter (``[]`` if not found)."""
    if trial_id is None:
        return []
    trial = repository.find_trial(session, trial_id)
    if trial is None:
        return []
    return [
        {"name": p["name"], "value": _f(float(v)), "unit": p.get("unit", "")}
        for p, v in zip(space, trial.controller, strict=False)
    ]


def _attention_reasons(session: Session, robot_ids: Sequence[int]) -> dict[int, str]:
    """Why each of these ``needs_attention`` robots needs attention (its latest such event's reason)."""
    if not robot_ids:
        return {}
    rows = session.execute(
        select(Event.robot_id, Event.kind, Event.data)
        .where(Event.robot_id.in_(list(robot_ids)), Event.kind.in_(_ATTENTION_EVENTS))
        .order_by(Event.id)
    ).all()
    out: dict[int, str] = {}
    for robot_id, kind, data in rows:
        data = data or {}
        if kind == "claim_expired" and data.get("requeued_as") != RobotStatus.NEEDS_ATTENTION.value:
            continue
        reason = str(data.get("reason") or "")
        if kind == "robot_needs_attention":
            failures = data.get("failures")
            tail = f" ({failures} failed evaluations)" if failures else ""
            out[robot_id] = f"{reason or 'its evaluations failed'}{tail}"
        elif kind == "claim_expired":
            out[robot_id] = f"its lease lapsed {data.get('attempts', 'too many')} times"
        else:
            out[robot_id] = reason or "its claim was quarantined"
    return out
