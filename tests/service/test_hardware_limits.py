"""Hardware-safe limits (issue 12 item 8): a physical campaign narrows the controller box to what its
stand can take, the worker's search never proposes outside it even when the reward keeps rising past its
edge, and the server refuses a trial outside it with nothing written. On SQLite and PostgreSQL.
"""

from __future__ import annotations

import uuid
from typing import Any

from service_helpers import Api, db_session, small_campaign
from sqlalchemy import func, select

from service.models import ControllerTrial
from service.schemas import PAPER_CONTROLLER_SPEC, ClaimGranted, TrialPublic
from workers.controller_search import RobotTuner

#: A stand that takes at most 10 rad/s and small strokes: every parameter narrowed from the paper's box.
NARROW = {
    "cpg_freq": (2.0, 10.0),
    "phase_offset": (-1.0, 1.0),
    "amp_vert": (0.05, 0.15),
    "amp_horiz": (0.05, 0.2),
    "offset_vert": (0.0, 0.1),
    "offset_horiz": (0.0, 0.1),
    "gain_left": (0.7, 0.9),
    "gain_right": (0.7, 0.9),
}


def _narrow_space() -> list[dict[str, Any]]:
    return [
        {"name": p.name, "low": NARROW[p.name][0], "high": NARROW[p.name][1], "unit": p.unit}
        for p in PAPER_CONTROLLER_SPEC
    ]


def _reward(controller: list[float]) -> float:
    """Rises along every parameter of the paper's box: the best point is the paper box's upper corner,
    far outside the stand's box, so a search that leaked would be drawn out."""
    return sum((x - p.low) / (p.high - p.low) for x, p in zip(controller, PAPER_CONTROLLER_SPEC, strict=True))


def _trial_count(api: Api) -> int:
    with db_session(api) as s:
        return s.scalar(select(func.count()).select_from(ControllerTrial)) or 0


def test_the_search_stays_inside_a_narrowed_controller_box(api: Api) -> None:
    body = small_campaign(
        name="stand box",
        controller_space=_narrow_space(),
        wafer_capacity=1,
        trials_per_robot=10,
        n_init_controllers=3,
        evaluators=["command"],
    )
    r = api.post("/api/v1/campaigns", body)
    assert r.status_code == 201, r.text
    r = api.post("/api/v1/claims", {"worker_name": "stand-1", "evaluator": "command"}, role="worker")
    assert r.status_code == 201, r.text
    grant = r.json()
    tuner = RobotTuner(ClaimGranted.model_validate(grant))
    names = [p["name"] for p in grant["campaign"]["controller_space"]]
    proposed = []
    for index in range(10):
        controller, phase = tuner.ask()
        proposed.append(controller)
        trial = {
            "epoch": grant["epoch"],
            "trial_id": str(uuid.uuid4()),
            "index": index,
            "controller": controller,
            "reward": _reward(controller),
            "phase": phase.value,
            "provenance": {"kind": "real", "station": "stand-1"},
        }
        r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", trial, role="worker")
        assert r.status_code == 201, r.text
        tuner.tell_own([TrialPublic.model_validate(r.json())])
    for controller in proposed:
        for name, value in zip(names, controller, strict=True):
            low, high = NARROW[name]
            assert low <= value <= high, (name, value)
    # the search did reach for the edge the reward points past (it is not stuck in the middle)
    top = max(proposed, key=_reward)
    assert top[names.index("cpg_freq")] > 8.0


def test_a_trial_outside_the_narrowed_box_is_refused_and_nothing_written(api: Api) -> None:
    body = small_campaign(name="stand box", controller_space=_narrow_space(), evaluators=["command"])
    assert api.post("/api/v1/campaigns", body).status_code == 201
    grant = api.post(
        "/api/v1/claims", {"worker_name": "stand-1", "evaluator": "command"}, role="worker"
    ).json()
    inside = [(lo + hi) / 2 for lo, hi in (NARROW[p.name] for p in PAPER_CONTROLLER_SPEC)]
    outside = list(inside)
    outside[0] = 30.0  # cpg_freq: inside the paper's box, outside the stand's
    before = _trial_count(api)
    trial = {
        "epoch": grant["epoch"],
        "trial_id": str(uuid.uuid4()),
        "index": 0,
        "controller": outside,
        "reward": 1.0,
        "phase": "init",
        "provenance": {"kind": "real", "station": "stand-1"},
    }
    r = api.post(f"/api/v1/claims/{grant['claim_id']}/trials", trial, role="worker")
    assert r.status_code == 422 and r.json()["code"] == "controller_out_of_space", r.text
    assert "cpg_freq" in r.json()["message"]
    assert _trial_count(api) == before
