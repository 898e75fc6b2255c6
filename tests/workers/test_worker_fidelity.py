"""Fidelity in the workers (issue 15): which trials the search sees, and at which fidelity.

The rule (workers/controller_search.py, docs/algorithm.md §9 "In the workers"): the search targets the
fidelity the worker measures at. A physical worker tells physical trials as physical and simulated ones
as simulated; a simulated worker tells simulated trials as its target ("physical" to the search) and
leaves physical ones out. A campaign of one fidelity tells the search what it did before.
"""

from __future__ import annotations

import itertools
import logging
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
from worker_fakes import FakeEvaluator, FakeService, robot_run

from optimizer import ControllerSearch
from service.schemas import ClaimGranted, Provenance, TrialPublic, optimizer_space, ucb_settings
from workers.client import ServiceClient
from workers.controller_search import (
    Fidelity,
    RobotTuner,
    UnknownFidelity,
    evaluator_fidelity,
    search_fidelity,
    trial_fidelity,
)
from workers.evaluators import TrialOutcome, TrialSpec
from workers.logs import LOGGER_NAME
from workers.loop import RobotOutcome, RobotRun

_ids = itertools.count(1000)
MORPH = {1: [1.0, 1.1, 0.9], 2: [0.8, 1.2, 1.0], 3: [1.3, 0.9, 1.1]}


def _row(
    robot_id: int, index: int, u: float, reward: float, kind: str | None = "sim", **extra: Any
) -> dict[str, Any]:
    controller = [1.0 + 44.0 * u, -3.0 + 6.0 * u, 0.4 * u, 0.4 * (1 - u), 0.1, 0.2 * u, 0.5 + 0.5 * u, 0.7]
    return {
        "id": next(_ids),
        "trial_id": uuid.uuid4(),
        "robot_id": robot_id,
        "campaign_id": 1,
        "index": index,
        "controller": controller,
        "morphology": MORPH[robot_id],
        "reward": reward,
        "phase": "init",
        "provenance": {} if kind is None else {"kind": kind},
        "metrics": {},
        "created_at": datetime.now(UTC),
        **extra,
    }


def _trial(robot_id: int, index: int, u: float, reward: float, kind: str | None = "sim") -> TrialPublic:
    return TrialPublic.model_validate(_row(robot_id, index, u, reward, kind))


def _unchecked(robot_id: int, index: int, u: float, reward: float, kind: str) -> TrialPublic:
    """A trial with no ``fidelity`` and a provenance kind the wire schema may refuse (not validated)."""
    return TrialPublic.model_construct(**_row(robot_id, index, u, reward, kind))


class _SentFidelity(TrialPublic):
    """A trial as a server that sends ``fidelity`` answers it (whether or not the schema has the field yet)."""

    fidelity: str | None = None


def _sibling_trials(kind: str, n: int = 6, *, scale: float = 1.0, offset: float = 0.0) -> list[TrialPublic]:
    """``n`` trials on each of robots 2 and 3, reward a smooth bump of the controller."""
    out = []
    for robot_id in (2, 3):
        for i in range(n):
            u = (i + 0.5 * (robot_id - 2)) / n
            out.append(_trial(robot_id, i, u, offset + scale * (1.0 - (u - 0.4) ** 2), kind))
    return out


@pytest.fixture
def contextual(service: FakeService) -> FakeService:
    """Robot 1 ready in a contextual campaign whose robots 2 and 3 are done."""
    service.contextual = True
    service.strategy = "hpc-bbo-contextual"
    for robot_id in (2, 3):
        service.add_robot(robot_id, MORPH[robot_id]).status = "done"
    return service


def _grant(client: ServiceClient, own: list[TrialPublic] | None = None) -> ClaimGranted:
    grant = client.claim(worker_name="w")
    assert grant is not None
    return grant if own is None else grant.model_copy(update={"trials": own})


# ------------------------------------------------------------------------------------------ the mapping


def test_a_trial_s_fidelity_is_its_field_else_its_provenance() -> None:
    assert trial_fidelity(_trial(2, 0, 0.5, 1.0, "sim")) == "simulated"
    assert trial_fidelity(_trial(2, 0, 0.5, 1.0, "real")) == "physical"
    assert trial_fidelity(_trial(2, 0, 0.5, 1.0, None)) == "simulated"  # Provenance's default kind
    for kind in ("manual", "command"):  # an evaluator kind reads as the provenance it produces
        assert trial_fidelity(_unchecked(2, 0, 0.5, 1.0, kind)) == "physical"
    # The server's field wins over the provenance.
    sent = _SentFidelity.model_validate(_row(2, 0, 0.5, 1.0, "sim", fidelity="physical"))
    assert trial_fidelity(sent) == "physical"
    sent = _SentFidelity.model_validate(_row(2, 0, 0.5, 1.0, "real", fidelity="simulated"))
    assert trial_fidelity(sent) == "simulated"
    # Unknown: a clear error naming what a worker knows (the tuner skips such a trial, see below).
    with pytest.raises(UnknownFidelity, match=r"'hil'.*'sim' and 'real'"):
        trial_fidelity(_unchecked(2, 0, 0.5, 1.0, "hil"))
    with pytest.raises(UnknownFidelity, match=r"'low'.*'simulated' and 'physical'"):
        trial_fidelity(_SentFidelity.model_validate(_row(2, 0, 0.5, 1.0, "sim", fidelity="low")))
    assert [evaluator_fidelity(k) for k in ("sim", "manual", "command")] == [
        "simulated",
        "physical",
        "physical",
    ]
    # How the search sees each trial: the target's as "physical"; a simulated target drops physical ones.
    assert search_fidelity("physical", "physical") == "physical"
    assert search_fidelity("simulated", "physical") == "simulated"
    assert search_fidelity("simulated", "simulated") == "physical"
    assert search_fidelity("physical", "simulated") is None


def test_an_unreadable_trial_counts_toward_the_budget_but_is_not_guessed(
    service: FakeService, client: ServiceClient
) -> None:
    unknown = _unchecked(1, 0, 0.3, 9.0, "hil")
    tuner = RobotTuner(_grant(client, [unknown, _trial(1, 1, 0.6, 0.5)]), target="simulated")
    assert tuner.n_done == 2 and tuner.next_index == 2
    assert tuner.search.n_own == 1 and tuner.n_left_out == 1
    assert tuner.best_reward == 0.5  # the unreadable trial's 9.0 is no reward of this fidelity


def test_without_a_target_the_tuner_is_fidelity_blind(service: FakeService, client: ServiceClient) -> None:
    """As before issue 15 (the worker loop always passes its evaluator's fidelity)."""
    tuner = RobotTuner(_grant(client, [_trial(1, 0, 0.2, 0.3, "real"), _trial(1, 1, 0.6, 0.5, "sim")]))
    assert tuner.target is None and (tuner.search.n_own, tuner.search.n_simulated) == (2, 0)
    tuner.tell_posted(_trial(1, 2, 0.4, 0.1, "sim"))
    assert tuner.target is None and tuner.search.n_own == 3 and tuner.best_reward == 0.5


def _with_sim_pass(grant: ClaimGranted, sim_budget: int, *, sim_pass: bool) -> ClaimGranted:
    campaign = grant.campaign.model_copy(update={"sim_trials_per_robot": sim_budget})
    return grant.model_copy(update={"campaign": campaign, "sim_pass": sim_pass})


def test_on_a_campaign_with_a_sim_pass_each_claim_counts_its_own_fidelity(
    service: FakeService, client: ServiceClient
) -> None:
    """The sim pass (``sim_trials_per_robot``): a sim-pass claim runs the simulated budget, the stand's
    claim the physical one (``trials_per_robot`` = 4 here), each counting only its fidelity's trials."""
    own = [_trial(1, 0, 0.2, 0.3, "sim"), _trial(1, 1, 0.6, 0.5, "sim"), _trial(1, 2, 0.4, 0.2, "real")]
    grant = _grant(client, own)
    sim = RobotTuner(_with_sim_pass(grant, 3, sim_pass=True), target="simulated")
    assert (sim.sim_pass, sim.budget, sim.n_done, sim.remaining, sim.next_index) == (True, 3, 2, 1, 3)
    stand = RobotTuner(_with_sim_pass(grant, 3, sim_pass=False), target="physical")
    assert (stand.sim_pass, stand.budget, stand.n_done, stand.remaining, stand.next_index) == (
        False,
        4,
        1,
        3,
        3,
    )
    stand.tell_posted(_trial(1, 3, 0.5, 0.4, "real"))
    assert stand.n_done == 2 and stand.next_index == 4
    # without a sim pass every trial counts toward the one budget, as before
    plain = RobotTuner(grant, target="physical")
    assert (plain.budget, plain.n_done, plain.remaining) == (4, 3, 1)


# ------------------------------------------------------------------------------------------ one fidelity


@pytest.mark.parametrize(("kind", "target"), [("sim", "simulated"), ("real", "physical")])
def test_a_campaign_of_one_fidelity_tells_the_search_as_before(
    contextual: FakeService, client: ServiceClient, kind: str, target: Fidelity
) -> None:
    """Proposals with a fixed seed equal those of a search fed as the worker fed it before issue 15
    (own trials ``tell(x, y)``, siblings ``tell(x, y, morphology=m)``, all physical)."""
    own = [_trial(1, 0, 0.2, 0.3, kind), _trial(1, 1, 0.7, 0.6, kind)]
    shared = _sibling_trials(kind, n=3)
    grant = _grant(client, own)
    tuner = RobotTuner(grant, target=target)
    assert tuner.tell_shared(shared) == len(shared)
    c = grant.campaign
    before = ControllerSearch(
        controller_space=optimizer_space(c.controller_space),
        morphology_space=optimizer_space(c.morphology_space),
        morphology=np.asarray(grant.robot.morphology, dtype=float),
        contextual=True,
        n_init=c.n_init_controllers,
        ucb=ucb_settings(c.ucb),
        rng=np.random.default_rng([c.seed, grant.robot.id, grant.robot.attempts, len(grant.trials)]),
    )
    for t in own:
        before.tell(np.asarray(t.controller), t.reward)
    for t in shared:
        before.tell(np.asarray(t.controller), t.reward, morphology=np.asarray(t.morphology))
    for index in (2, 3):
        x, _ = tuner.ask()
        np.testing.assert_array_equal(x, before.ask())
        posted = _trial(1, index, 0.5, 0.4, kind).model_copy(update={"controller": x})
        tuner.tell_posted(posted)
        before.tell(np.asarray(x), 0.4)
    assert tuner.target == target and tuner.search.n_simulated == 0 and tuner.correlation is None
    assert (tuner.search.n_own, tuner.search.n_shared) == (4, 6)


# ------------------------------------------------------------------------------------------ two fidelities


def test_a_physical_worker_starts_from_the_simulated_siblings(
    contextual: FakeService, client: ServiceClient
) -> None:
    own = [_trial(1, 0, 0.2, 0.3 * 2 - 1, "real"), _trial(1, 1, 0.7, 0.8 * 2 - 1, "real")]
    tuner = RobotTuner(_grant(client, own), target="physical")
    sims = _sibling_trials("sim")
    assert tuner.tell_shared(sims) == len(sims)
    s = tuner.search
    assert (s.n_own, s.n_shared, s.n_simulated) == (2, 0, len(sims))
    assert tuner.correlation is None  # no model fitted yet
    _, phase = tuner.ask()
    assert phase.value == "bo"
    rho = tuner.correlation
    assert rho is not None and -1.0 < rho < 1.0 and rho == s.correlation


def test_a_sim_worker_leaves_the_stand_s_trials_out(contextual: FakeService, client: ServiceClient) -> None:
    """A simulation pass stays reproducible whatever the stand measured: the same proposals with or
    without the campaign's physical trials, and none of them in the search."""
    own = [_trial(1, 0, 0.2, 0.3), _trial(1, 1, 0.7, 0.6)]
    sims, reals = _sibling_trials("sim", n=3), _sibling_trials("real", n=3, scale=3.0, offset=-2.0)
    with_stand = RobotTuner(_grant(client, own), target="simulated")
    sim_only = RobotTuner(with_stand.claim, target="simulated")
    assert with_stand.tell_shared([*reals[:3], *sims, *reals[3:]]) == len(sims)
    assert sim_only.tell_shared(sims) == len(sims)
    assert with_stand.n_left_out == len(reals)
    s = with_stand.search
    assert (s.n_own, s.n_shared, s.n_simulated) == (2, len(sims), 0)
    for index in (2, 3):
        x, _ = with_stand.ask()
        np.testing.assert_array_equal(x, sim_only.ask()[0])
        for tuner in (with_stand, sim_only):
            tuner.tell_posted(_trial(1, index, 0.5, 0.4).model_copy(update={"controller": x}))
    # An own physical trial (the robot was on the stand) counts toward the budget, not the search.
    with_stand.tell_own([_trial(1, 4, 0.9, 5.0, "real")])
    assert with_stand.n_done == 5 and with_stand.search.n_own == 4 and with_stand.best_reward == 0.6


def test_a_driver_reporting_sim_moves_the_target_and_rebuilds(
    contextual: FakeService, client: ServiceClient
) -> None:
    tuner = RobotTuner(_grant(client, [_trial(1, 0, 0.2, 0.3)]), target="physical")  # a command worker
    tuner.tell_shared(_sibling_trials("sim", n=2))
    assert (tuner.search.n_own, tuner.search.n_simulated) == (0, 5)
    tuner.tell_posted(_trial(1, 1, 0.6, 0.5))  # its driver wraps a simulator
    assert tuner.target == "simulated" and tuner.n_done == 2 and tuner.best_reward == 0.5
    assert (tuner.search.n_own, tuner.search.n_shared, tuner.search.n_simulated) == (2, 4, 0)


# ------------------------------------------------------------------------------------------ the loop


class _StandEvaluator(FakeEvaluator):
    """The fake evaluator, measuring on a stand: provenance ``real``, reward 3 x the simulated - 1."""

    def evaluate(self, trial: TrialSpec, *, cancel: Any) -> TrialOutcome:
        out = super().evaluate(trial, cancel=cancel)
        return TrialOutcome(
            reward=3.0 * out.reward - 1.0,
            provenance=Provenance(kind="real", station="s"),
            metrics=out.metrics,
        )


@pytest.fixture
def events() -> Iterator[list[dict[str, Any]]]:
    """The worker's log events, as ``{"event": ..., **fields}``."""
    got: list[dict[str, Any]] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            got.append({"event": record.getMessage(), **getattr(record, "fields", {})})

    logger = logging.getLogger(LOGGER_NAME)
    handler, level = Collect(), logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield got
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def _run(client: ServiceClient, fake: FakeEvaluator, **settings: object) -> RobotRun:
    grant = client.claim(worker_name="w")
    assert grant is not None
    with robot_run(client, grant, fake, **settings) as run:
        assert run.run() is RobotOutcome.COMPLETED
    return run


def test_a_stand_worker_logs_the_learned_correlation(
    contextual: FakeService, client: ServiceClient, events: list[dict[str, Any]]
) -> None:
    for robot_id in (2, 3):
        for i in range(4):
            contextual.add_trial(
                robot_id, i, _row(robot_id, i, i / 4, 0.0)["controller"], 1.0 - (i / 4 - 0.4) ** 2
            )
    run = _run(client, _StandEvaluator(), evaluator="manual")
    assert run.target == "physical"
    posted = [e for e in events if e["event"] == "trial_posted"]
    assert [e["phase"] for e in posted] == ["init", "init", "bo", "bo"]
    assert all("correlation" not in e for e in posted[:2])  # random phase: no model yet
    for e in posted[2:]:
        assert -1.0 < e["correlation"] < 1.0 and e["n_simulated"] == 8
    assert [e["fidelity"] for e in events if e["event"] == "claimed"] == ["physical"]


def test_a_command_worker_whose_driver_simulates_tunes_in_simulation(
    service: FakeService, client: ServiceClient, events: list[dict[str, Any]]
) -> None:
    run = _run(client, FakeEvaluator(), evaluator="command", command="drive --stand sim")
    assert run.target == "simulated"  # the slot's next robot starts there
    assert [e["phase"] for e in events if e["event"] == "trial_posted"] == ["init", "init", "bo", "bo"]
    assert [(e["was"], e["now"]) for e in events if e["event"] == "fidelity_target_moved"] == [
        ("physical", "simulated")
    ]
