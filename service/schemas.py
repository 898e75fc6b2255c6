"""The wire contract of the fabloop REST API (``/api/v1``), shared by the server and the workers.

It imports pydantic, the standard library and the optimizer's value types (``optimizer.Space``,
``UcbSettings``, the paper's spaces), nothing of the server, so a worker that imports it pulls in no
database or web framework (an import-linter contract keeps it so). It also holds the one converter
between the wire contract and the optimizer (:func:`optimizer_space`, :func:`ucb_settings`,
:func:`check_controller`), used by the server and by the workers alike.

Request models forbid extra fields and non-finite floats; strings and lists are bounded; rewards and
metrics are held to one accepted range, ``|x| <= REWARD_BOUND``. Physical
quantities travel in physical units, in the order of their space.

Names follow one convention: ``<Noun>Create`` for requests that create, ``<Noun>Public`` for what the
server returns, ``<Nouns>Public`` for paginated lists, and verbs (``ClaimRequest``, ``TrialReport``,
``Heartbeat``) where there is no noun.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime
from enum import StrEnum
from typing import Annotated, Any, Literal, cast
from uuid import UUID

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from optimizer import PAPER_CONTROLLER_SPACE, PAPER_MORPHOLOGY_SPACE, Param, Space, UcbSettings

#: Longest accepted name (campaign, worker, parameter, operator, station...).
NAME_MAX = 200
#: Longest accepted free-text notes.
NOTES_MAX = 4000
#: Most parameters a space may have.
SPACE_MAX = 64
#: Most entries of a trial's ``metrics`` mapping.
METRICS_MAX = 64
#: Largest page a list route returns.
PAGE_MAX = 1000
#: Largest row id: ids are 32-bit INTEGER keys, so a larger one names no row (and PostgreSQL refuses
#: to compare an INTEGER column with it).
ROW_ID_MAX = 2**31 - 1
#: Most robot ids a claim may ask the server to pass over.
EXCLUDE_MAX = 1000
#: Longest lifetime a token may be given at creation, in days (ten years).
TOKEN_EXPIRY_DAYS_MAX = 3650
#: The accepted range of every reward and metric a request carries: ``|x| <= REWARD_BOUND`` (worker
#: trials, manual trials, the dashboard's form, imports, Table I). Beyond it the request is refused
#: (422) and nothing is written. The database stores any finite value of this range (its CHECK,
#: ``models.REWARD_MAX``, is only the backstop against ±inf and NaN), and the optimizer stays finite on
#: it (tests/service/test_reward_range.py feeds it ±1e12; rewards of 1e308 overflow its arithmetic).
REWARD_BOUND = 1.0e12


def _json_number(value: Any) -> Any:
    """Refuse strings, booleans and null where a number is expected (pydantic's lax mode coerces them)."""
    if value is None or isinstance(value, str | bytes | bool):
        raise ValueError(f"must be a JSON number, got {type(value).__name__}")
    return value


#: A finite float given as a JSON number (not ``"1.0"``, ``true``, ``NaN``, ``Infinity`` or ``1e309``).
FiniteFloat = Annotated[float, BeforeValidator(_json_number), Field(allow_inf_nan=False)]
#: A reward or a metric: a finite JSON number within ``±REWARD_BOUND``.
Reward = Annotated[
    float,
    BeforeValidator(_json_number),
    Field(ge=-REWARD_BOUND, le=REWARD_BOUND, allow_inf_nan=False),
]
Name = Annotated[str, Field(min_length=1, max_length=NAME_MAX, pattern=r"^[^\x00-\x1f\x7f]+$")]
ShortText = Annotated[str, Field(max_length=NAME_MAX, pattern=r"^[^\x00-\x1f\x7f]*$")]
Notes = Annotated[str, Field(max_length=NOTES_MAX, pattern=r"^[^\x00-\x08\x0b\x0c\x0e-\x1f\x7f]*$")]
Vector = Annotated[list[FiniteFloat], Field(min_length=1, max_length=SPACE_MAX)]
Index = Annotated[int, BeforeValidator(_json_number), Field(ge=0, le=2**31 - 1)]
Epoch = Annotated[int, BeforeValidator(_json_number), Field(ge=1, le=2**31 - 1)]


class _Request(BaseModel):
    """Base of every request body: unknown fields are an error and floats must be finite."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _examples(examples: list[Any]) -> ConfigDict:
    """A request model's config: its base's (no unknown fields, finite floats) plus OpenAPI examples."""
    return ConfigDict(json_schema_extra={"examples": examples})


class _Response(BaseModel):
    """Base of every response body (built from rows by ``service.views.document``)."""


# --------------------------------------------------------------------------------------------- enums


class Strategy(StrEnum):
    """How a campaign chooses morphologies and tunes controllers."""

    #: HPC-BBO with one controller GP over [controller, morphology] shared by the campaign.
    HPC_BBO_CONTEXTUAL = "hpc-bbo-contextual"
    #: HPC-BBO with one controller GP per robot.
    HPC_BBO = "hpc-bbo"
    #: Every wafer a uniform random draw; controllers tuned non-contextually.
    RANDOM = "random"


class CampaignStatus(StrEnum):
    """Lifecycle of a campaign."""

    #: Wafers are being proposed, fabricated and tested.
    ACTIVE = "active"
    #: The wafer budget is spent; the best robot is final.
    COMPLETE = "complete"
    #: Stopped by staff before the budget was spent.
    CANCELLED = "cancelled"


class WaferStatus(StrEnum):
    """Lifecycle of a wafer (one fabrication cycle)."""

    #: Morphologies chosen by the optimizer, awaiting staff review.
    PROPOSED = "proposed"
    #: Sent to the fab.
    ORDERED = "ordered"
    #: Arrived; per-slot yield recorded; good robots ready to tune.
    FABRICATED = "fabricated"
    #: At least one robot claimed by a worker.
    TESTING = "testing"
    #: Every robot terminal; the planner proposes the next wafer (or completes the campaign).
    COMPLETE = "complete"
    #: Cancelled by staff; its robots are left out of the model.
    CANCELLED = "cancelled"


class RobotStatus(StrEnum):
    """Lifecycle of a robot (one morphology in one wafer slot)."""

    #: Its wafer is proposed or ordered.
    AWAITING_FABRICATION = "awaiting_fabrication"
    #: Fabricated and good; a worker may claim it.
    READY = "ready"
    #: Held by a worker under a lease.
    CLAIMED = "claimed"
    #: Tuned; its best reward is final.
    DONE = "done"
    #: Came out of fabrication broken; left out of the model.
    DEFECTIVE = "defective"
    #: Given up (its wafer was cancelled, or a worker reported it broken).
    FAILED = "failed"
    #: Its lease lapsed ``max_attempts`` times; never re-offered automatically.
    NEEDS_ATTENTION = "needs_attention"


class ClaimStatus(StrEnum):
    """Lifecycle of one claim (lease) on a robot."""

    #: The lease is held (it may have lapsed but not yet been reaped).
    ACTIVE = "active"
    #: The worker posted ``complete``.
    COMPLETED = "completed"
    #: The worker gave the robot back.
    RELEASED = "released"
    #: The lease lapsed and the reaper re-queued the robot.
    EXPIRED = "expired"


class TrialPhase(StrEnum):
    """Which part of the controller search produced a trial."""

    #: One of the initial random/Sobol controllers.
    INIT = "init"
    #: Chosen by GP-UCB.
    BO = "bo"


class Role(StrEnum):
    """What an API token may do."""

    #: Everything, including tokens.
    ADMIN = "admin"
    #: Lab staff: campaigns, wafer orders, fabrication records, manual real-stand trials.
    STAFF = "staff"
    #: Worker daemons: claims, heartbeats, trial posts.
    WORKER = "worker"


# --------------------------------------------------------------------------------------------- spaces


class ParamSpec(_Request):
    """One named, bounded parameter of a search space."""

    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")]
    low: FiniteFloat
    high: FiniteFloat
    unit: Annotated[str, Field(max_length=32, pattern=r"^[^\x00-\x1f\x7f]*$")] = ""

    model_config = _examples([{"name": "leg_scale_front", "low": 0.7, "high": 1.4, "unit": ""}])

    @model_validator(mode="after")
    def _check_bounds(self) -> ParamSpec:
        if not self.low < self.high:
            raise ValueError(f"parameter {self.name!r}: low ({self.low}) must be below high ({self.high})")
        if not math.isfinite(self.high - self.low):
            raise ValueError(f"parameter {self.name!r}: the range is too wide")
        return self


SpaceSpec = Annotated[list[ParamSpec], Field(min_length=1, max_length=SPACE_MAX)]


def _specs(space: Space) -> list[ParamSpec]:
    return [ParamSpec(name=p.name, low=p.low, high=p.high, unit=p.unit) for p in space.params]


#: The paper's morphology space: 3 leg-pair scales in [0.7, 1.4] (docs/algorithm.md §1).
PAPER_MORPHOLOGY_SPEC: tuple[ParamSpec, ...] = tuple(_specs(PAPER_MORPHOLOGY_SPACE))
#: The paper's controller space: the 8 CPG parameters (docs/algorithm.md §1).
PAPER_CONTROLLER_SPEC: tuple[ParamSpec, ...] = tuple(_specs(PAPER_CONTROLLER_SPACE))

# --------------------------------------------------------------------------------------------- fabrication

#: The paper microrobot's nominal leg length, mm: the authors' scene is 100 times the microrobot and has
#: 0.37 m legs (docs/algorithm.md §7). A leg-scale ratio of 1.0 is a leg of this length.
PAPER_NOMINAL_LEG_MM = 3.7
#: The nominal size of each of the paper's morphology parameters (each scales one leg pair), mm.
PAPER_NOMINAL_DIMENSIONS_MM: dict[str, float] = {p.name: PAPER_NOMINAL_LEG_MM for p in PAPER_MORPHOLOGY_SPEC}
#: Units of a morphology parameter that is a dimensionless scale of a nominal length (a nominal size
#: applies to it); any other unit is already absolute or not a length.
SCALE_UNITS = ("ratio", "")
#: Largest nominal size, mm (a 10 m part is no microrobot's).
NOMINAL_MM_MAX = 10_000.0
#: The fabrication precision's range, mm: 0.1 µm (finer than any lithography) to 1 mm; it is a multiple
#: of the finest, so the order sheet prints it and the dimensions rounded to it exactly.
PRECISION_MM_MIN = 0.0001
PRECISION_MM_MAX = 1.0
#: The precision a campaign fabricates to when it says none, mm.
DEFAULT_PRECISION_MM = 0.01
#: Longest purchase-order reference.
PO_MAX = 64

NominalMm = Annotated[
    float, BeforeValidator(_json_number), Field(gt=0, le=NOMINAL_MM_MAX, allow_inf_nan=False)
]
PrecisionMm = Annotated[
    float,
    BeforeValidator(_json_number),
    Field(ge=PRECISION_MM_MIN, le=PRECISION_MM_MAX, allow_inf_nan=False),
]
#: A purchase-order reference (``PO-4711``): short, one line.
PurchaseOrder = Annotated[str, Field(max_length=PO_MAX, pattern=r"^[^\x00-\x1f\x7f]*$")]


def default_nominal_dimensions(space: Iterable[ParamSpec | Mapping[str, Any]]) -> dict[str, float]:
    """The nominal sizes a campaign gets when it states none: the paper robot's leg for each of the
    paper's leg-scale parameters the space has (as a dimensionless scale); none for any other."""
    out: dict[str, float] = {}
    for p in space:
        name, unit = (p.name, p.unit) if isinstance(p, ParamSpec) else (p["name"], p.get("unit", ""))
        if name in PAPER_NOMINAL_DIMENSIONS_MM and unit in SCALE_UNITS:
            out[name] = PAPER_NOMINAL_DIMENSIONS_MM[name]
    return out


def check_fabrication(
    space: Sequence[ParamSpec], nominal: Mapping[str, float] | None, precision_mm: float
) -> tuple[dict[str, float], float]:
    """A campaign's fabrication settings checked against its morphology space.

    Returns:
        ``(nominal sizes, in space order, precision)``: the paper robot's sizes when ``nominal`` is
        ``None``, and the precision on its 0.0001 mm grid.

    Raises:
        ValueError: a name that is not a morphology parameter, a parameter that is not a dimensionless
            scale (a length in mm is already absolute, an angle is no length) or whose range reaches 0 or
            below (no length), or a precision off the 0.0001 mm grid (each message names it).
    """
    steps = precision_mm / PRECISION_MM_MIN
    if abs(steps - round(steps)) > 1e-6:
        raise ValueError(
            f"fabrication_precision_mm must be a multiple of {PRECISION_MM_MIN} mm, got {precision_mm}"
        )
    precision_mm = round(round(steps) * PRECISION_MM_MIN, 4)
    if nominal is None:
        return default_nominal_dimensions(space), precision_mm
    by_name = {p.name: p for p in space}
    for name in nominal:
        p = by_name.get(name)
        if p is None:
            raise ValueError(
                f"nominal_dimensions_mm names {name!r}, which is not a morphology parameter "
                f"(they are {', '.join(by_name)})"
            )
        if p.unit not in SCALE_UNITS:
            raise ValueError(
                f"nominal_dimensions_mm: parameter {name!r} is in {p.unit!r}, not a ratio; a nominal size "
                "scales only a dimensionless ratio"
            )
        if p.low <= 0:
            raise ValueError(
                f"nominal_dimensions_mm: parameter {name!r} reaches {p.low}; a length ratio must be positive"
            )
    return {p.name: float(nominal[p.name]) for p in space if p.name in nominal}, precision_mm


def _check_unique_names(space: list[ParamSpec], label: str) -> list[ParamSpec]:
    names = [p.name for p in space]
    if len(set(names)) != len(names):
        raise ValueError(f"{label}: parameter names must be unique, got {names}")
    return space


class UcbSpec(_Request):
    """GP-UCB exploration settings (docs/algorithm.md §5: beta schedule, ``paper_compat``)."""

    beta_schedule: Literal["brochu", "constant"] = "brochu"
    nu: Annotated[float, BeforeValidator(_json_number), Field(gt=0, le=100, allow_inf_nan=False)] = 0.1
    delta: Annotated[float, BeforeValidator(_json_number), Field(gt=0, lt=1, allow_inf_nan=False)] = 0.1
    #: sqrt(beta) for the ``constant`` schedule (ignored by ``brochu``).
    sqrt_beta: Annotated[float, BeforeValidator(_json_number), Field(gt=0, le=100, allow_inf_nan=False)] = 2.0
    paper_compat: StrictBool = False

    model_config = _examples(
        [{"beta_schedule": "brochu", "nu": 0.1, "delta": 0.1, "sqrt_beta": 2.0, "paper_compat": False}]
    )


# --------------------------------------------------------------------------------------------- the optimizer

#: How a campaign draws its wafer 0 (and how the ``random`` strategy draws every wafer).
InitDesign = Literal["sobol", "random"]

#: What produces a trial's reward: ``sim`` (the PyBullet model), or a physical robot on a test stand,
#: ``manual`` (an operator types the measurement) or ``command`` (a driver program measures it).
EvaluatorKind = Literal["sim", "manual", "command"]
EVALUATOR_KINDS: tuple[EvaluatorKind, ...] = ("sim", "manual", "command")
#: The evaluator kinds that run a physical robot (their trials have provenance ``real``).
PHYSICAL_EVALUATORS: tuple[EvaluatorKind, ...] = ("manual", "command")
#: The provenance kind of a trial from each evaluator kind.
PROVENANCE_OF: dict[str, str] = {"sim": "sim", "manual": "real", "command": "real"}

#: A trial's fidelity: ``simulated`` (the PyBullet model) or ``physical`` (a robot on a test stand).
Fidelity = Literal["simulated", "physical"]
#: The fidelity of a trial of each provenance kind (``Provenance.kind``, ``ControllerTrial.provenance_kind``):
#: the one mapping of the service, so ``sim`` evaluators make ``simulated`` trials and ``manual`` and
#: ``command`` evaluators ``physical`` ones (through :data:`PROVENANCE_OF`). A trial's fidelity is derived
#: from its provenance, never sent by a client.
FIDELITY_OF: dict[str, Fidelity] = {"sim": "simulated", "real": "physical"}
#: Which trials a campaign's results (robots' bests, the morphology model, the reports) use: ``physical``
#: trials only, or ``any`` trial.
ResultsFidelity = Literal["physical", "any"]
RESULTS_FIDELITIES: tuple[ResultsFidelity, ...] = ("physical", "any")


def fidelity_of(provenance_kind: str) -> Fidelity:
    """The fidelity of a trial of provenance ``provenance_kind`` (``sim`` or ``real``).

    Raises:
        KeyError: for another provenance kind (none is stored: the database CHECKs it).
    """
    return FIDELITY_OF[provenance_kind]


def default_results_fidelity(evaluators: Iterable[str]) -> ResultsFidelity:
    """The results fidelity of a campaign that states none: ``physical`` when it admits a physical
    evaluator (``manual`` or ``command``), ``any`` when it admits only ``sim``."""
    return "physical" if any(k in PHYSICAL_EVALUATORS for k in evaluators) else "any"


def trial_budget(
    trials_per_robot: int, sim_trials_per_robot: int, fidelity: Fidelity
) -> tuple[int, Fidelity | None]:
    """The budget a robot's worker trials of ``fidelity`` count against, and the fidelity counted toward
    it (``None``: every trial, whatever its fidelity).

    A campaign with a sim pass (``sim_trials_per_robot > 0``, docs/runbook.md "A mixed-fidelity
    campaign") gives each robot two budgets: ``sim_trials_per_robot`` simulated trials and
    ``trials_per_robot`` physical ones. Any other campaign has one budget, ``trials_per_robot``, that
    every trial counts toward. The server checks worker posts with it (``service.trials``) and the
    worker sizes its run with it (``workers.controller_search``): one rule on both sides.
    """
    if sim_trials_per_robot <= 0:
        return trials_per_robot, None
    return (sim_trials_per_robot if fidelity == "simulated" else trials_per_robot), fidelity


def check_sim_pass(sim_trials_per_robot: int, evaluators: Iterable[str], results_fidelity: str) -> None:
    """Refuse a sim pass budget on a campaign that cannot have a sim pass: one needs ``sim`` and a
    physical evaluator admitted and physical results (a sim pass is the stand's prior; on any other
    campaign a sim worker's trials are the results themselves).

    Raises:
        PydanticCustomError: code ``sim_pass_not_applicable`` (a 422 of that code on the API).
    """
    kinds = list(evaluators)
    if sim_trials_per_robot <= 0:
        return
    if "sim" in kinds and any(k in PHYSICAL_EVALUATORS for k in kinds) and results_fidelity == "physical":
        return
    message = (
        f"sim_trials_per_robot ({sim_trials_per_robot}) needs a campaign that admits sim and a physical "
        f"evaluator (manual or command) with results_fidelity 'physical'; this one admits "
        f"{', '.join(kinds)} with results_fidelity {results_fidelity!r}: use 0, or admit both kinds"
    )
    raise PydanticCustomError("sim_pass_not_applicable", message.replace("{", "(").replace("}", ")"))


def counts_toward_results(provenance_kind: str, results_fidelity: str) -> bool:
    """Whether a trial of ``provenance_kind`` counts toward the results (bests, the morphology model,
    the reports) of a campaign whose results fidelity is ``results_fidelity``."""
    return results_fidelity == "any" or fidelity_of(provenance_kind) == results_fidelity


def optimizer_space(params: Iterable[ParamSpec | Mapping[str, Any]]) -> Space:
    """The optimizer's :class:`~optimizer.Space` of a wire space (``ParamSpec`` models or the dicts a
    campaign row stores), in the space's order."""
    return Space(
        tuple(
            Param(p.name, p.low, p.high, p.unit)
            if isinstance(p, ParamSpec)
            else Param(p["name"], p["low"], p["high"], p.get("unit", ""))
            for p in params
        )
    )


def ucb_settings(ucb: UcbSpec | Mapping[str, Any]) -> UcbSettings:
    """The optimizer's :class:`~optimizer.UcbSettings` of a campaign's ``UcbSpec`` (or its stored dict)."""
    return UcbSettings.from_dict(ucb.model_dump() if isinstance(ucb, UcbSpec) else ucb)


def init_design(value: str) -> InitDesign:
    """A stored ``init_design`` as the optimizer's literal.

    Raises:
        ValueError: if it is neither ``sobol`` nor ``random``.
    """
    if value not in ("sobol", "random"):
        raise ValueError(f"init_design must be 'sobol' or 'random', got {value!r}")
    return cast(InitDesign, value)


def check_controller(space: Space, values: Sequence[float]) -> list[float]:
    """Check a point against a space with the optimizer's bounds check (one tolerance everywhere).

    Returns:
        The values as floats, clipped onto the bounds when within the tolerance outside them.

    Raises:
        ValueError: wrong length, a non-finite value, or a value outside its bounds (naming it).
    """
    if len(values) != space.dim:
        raise ValueError(
            f"controller has {len(values)} values; the campaign's space has {space.dim} "
            f"({', '.join(space.names)})"
        )
    return [float(v) for v in space.validate(values)]


# --------------------------------------------------------------------------------------------- campaigns


class CampaignCreate(_Request):
    """A new co-design campaign. Creating it proposes wafer 0."""

    name: Name
    strategy: Strategy = Strategy.HPC_BBO_CONTEXTUAL
    morphology_space: SpaceSpec = Field(default_factory=lambda: list(PAPER_MORPHOLOGY_SPEC))
    controller_space: SpaceSpec = Field(default_factory=lambda: list(PAPER_CONTROLLER_SPEC))
    #: K, robots per wafer.
    wafer_capacity: Annotated[int, BeforeValidator(_json_number), Field(ge=1, le=64)] = 5
    #: Wafers (fabrication cycles) the campaign may spend, the first one included.
    wafer_budget: Annotated[int, BeforeValidator(_json_number), Field(ge=1, le=1000)] = 6
    #: Controller trials per robot (the paper's N_c); with a sim pass, its physical trials.
    trials_per_robot: Annotated[int, BeforeValidator(_json_number), Field(ge=1, le=10_000)] = 30
    #: The sim pass: simulated trials per robot that sim workers run before the stand tunes it (0: none).
    #: Only on a campaign that admits ``sim`` and a physical evaluator with ``results_fidelity``
    #: ``physical`` (:func:`check_sim_pass`); then ``trials_per_robot`` counts physical trials only.
    sim_trials_per_robot: Annotated[int, BeforeValidator(_json_number), Field(ge=0, le=10_000)] = 0
    #: Initial random controllers before the model-based search (the paper's init_uc); when not given,
    #: 5 or ``trials_per_robot``, whichever is smaller.
    n_init_controllers: Annotated[int, BeforeValidator(_json_number), Field(ge=0, le=10_000)] = 5
    init_design: InitDesign = "sobol"
    ucb: UcbSpec = Field(default_factory=UcbSpec)
    seed: Annotated[int, BeforeValidator(_json_number), Field(ge=0, le=2**63 - 1)] = 0
    #: Order and fabricate each proposed wafer at once, all good (simulation campaigns).
    auto_fabricate: StrictBool = False
    #: Lease L of a claim, seconds; workers heartbeat every L/3.
    lease_s: Annotated[
        float, BeforeValidator(_json_number), Field(ge=0.5, le=86_400, allow_inf_nan=False)
    ] = 60.0
    #: Claims a robot may get before it becomes ``needs_attention``.
    max_attempts: Annotated[int, BeforeValidator(_json_number), Field(ge=1, le=100)] = 3
    #: The evaluator kinds whose trials the campaign admits. When not given: ``["sim"]`` for an
    #: auto-fabricated campaign, ``["manual", "command"]`` (a physical robot) otherwise.
    evaluators: Annotated[list[EvaluatorKind], Field(min_length=1, max_length=3)] | None = None
    #: Evaluation failures (a driver's error or timeout, an operator's "broken") a robot may have before
    #: it becomes ``needs_attention``.
    max_failures: Annotated[int, BeforeValidator(_json_number), Field(ge=1, le=100)] = 3
    #: Which trials the campaign's results use (robots' bests, the morphology model, the reports):
    #: ``physical`` trials only, or ``any``. When not given: ``physical`` for a campaign that admits a
    #: physical evaluator (``manual`` or ``command``), ``any`` for one that admits only ``sim``
    #: (:func:`default_results_fidelity`). ``physical`` needs a physical evaluator.
    results_fidelity: ResultsFidelity | None = None
    #: The length, mm, that a ratio of 1.0 of each named morphology parameter stands for: the order
    #: sheet's absolute dimension is ratio x nominal. When not given: the paper robot's 3.7 mm leg for
    #: each of the paper's leg-scale parameters (``PAPER_NOMINAL_DIMENSIONS_MM``).
    nominal_dimensions_mm: (
        Annotated[dict[Annotated[str, Field(max_length=64)], NominalMm], Field(max_length=SPACE_MAX)] | None
    ) = None
    #: What the fab resolves, mm: the order sheet rounds every absolute dimension to it.
    fabrication_precision_mm: PrecisionMm = DEFAULT_PRECISION_MM
    notes: Notes = ""

    model_config = _examples(
        [
            {
                "name": "hexapod-paper-repro",
                "strategy": "hpc-bbo-contextual",
                "wafer_capacity": 5,
                "wafer_budget": 6,
                "trials_per_robot": 30,
                "n_init_controllers": 5,
                "init_design": "sobol",
                "seed": 1,
                "auto_fabricate": True,
                "lease_s": 60,
                "max_attempts": 3,
                "evaluators": ["sim"],
                "max_failures": 3,
                "nominal_dimensions_mm": {
                    "leg_scale_front": 3.7,
                    "leg_scale_mid": 3.7,
                    "leg_scale_rear": 3.7,
                },
                "fabrication_precision_mm": 0.01,
                "notes": "paper settings",
            }
        ]
    )

    @field_validator("morphology_space")
    @classmethod
    def _morphology_names(cls, v: list[ParamSpec]) -> list[ParamSpec]:
        return _check_unique_names(v, "morphology_space")

    @field_validator("controller_space")
    @classmethod
    def _controller_names(cls, v: list[ParamSpec]) -> list[ParamSpec]:
        return _check_unique_names(v, "controller_space")

    @model_validator(mode="after")
    def _check_budget(self) -> CampaignCreate:
        if "n_init_controllers" not in self.model_fields_set:
            # the default must not refuse a short campaign (3 trials per robot on a test stand)
            self.n_init_controllers = min(self.n_init_controllers, self.trials_per_robot)
        if self.n_init_controllers > self.trials_per_robot:
            raise ValueError(
                f"n_init_controllers ({self.n_init_controllers}) exceeds trials_per_robot ({self.trials_per_robot})"
            )
        if self.evaluators is None:
            self.evaluators = ["sim"] if self.auto_fabricate else list(PHYSICAL_EVALUATORS)
        if len(set(self.evaluators)) != len(self.evaluators):
            raise ValueError("evaluators must not repeat a kind")
        self.evaluators = [k for k in EVALUATOR_KINDS if k in self.evaluators]
        if self.results_fidelity is None:
            self.results_fidelity = default_results_fidelity(self.evaluators)
        elif self.results_fidelity == "physical" and default_results_fidelity(self.evaluators) != "physical":
            raise ValueError(
                f"results_fidelity 'physical' needs a physical evaluator (manual or command), but the "
                f"campaign admits {', '.join(self.evaluators)} only; use 'any' or admit a physical kind"
            )
        check_sim_pass(self.sim_trials_per_robot, self.evaluators, self.results_fidelity)
        self.nominal_dimensions_mm, self.fabrication_precision_mm = check_fabrication(
            self.morphology_space, self.nominal_dimensions_mm, self.fabrication_precision_mm
        )
        return self


class BestRobot(_Response):
    """The best robot of a campaign so far."""

    robot_id: int
    morphology: list[float]
    controller: list[float] | None
    reward: float


class CampaignCounts(_Response):
    """Row counts of a campaign."""

    wafers: int = 0
    robots: int = 0
    robots_done: int = 0
    trials: int = 0


class CampaignPublic(_Response):
    """A campaign as the server reports it."""

    id: int
    name: str
    strategy: Strategy
    status: CampaignStatus
    morphology_space: list[ParamSpec]
    controller_space: list[ParamSpec]
    wafer_capacity: int
    wafer_budget: int
    trials_per_robot: int
    n_init_controllers: int
    init_design: InitDesign
    ucb: UcbSpec
    seed: int
    auto_fabricate: bool
    lease_s: float
    max_attempts: int
    #: The evaluator kinds whose trials the campaign admits.
    evaluators: list[EvaluatorKind]
    max_failures: int
    #: Which trials its results use: ``physical`` only, or ``any`` (older servers: every trial).
    results_fidelity: ResultsFidelity = "any"
    #: Simulated trials per robot of its sim pass before the stand (0: no sim pass; older servers: 0).
    sim_trials_per_robot: int = 0
    #: mm per unit ratio of each morphology parameter that has a nominal size (the order sheet's
    #: absolute dimension is ratio x nominal).
    nominal_dimensions_mm: dict[str, float] = Field(default_factory=dict)
    #: The order sheet rounds absolute dimensions to this, mm.
    fabrication_precision_mm: float = DEFAULT_PRECISION_MM
    notes: str
    best: BestRobot | None = None
    counts: CampaignCounts = Field(default_factory=CampaignCounts)
    created_at: datetime
    completed_at: datetime | None = None


class CampaignsPublic(_Response):
    """One page of campaigns, newest first; pass ``next_cursor`` as ``after`` for the next page."""

    items: list[CampaignPublic]
    next_cursor: int | None = None


class CampaignSettings(_Response):
    """What a worker needs to tune a robot of a campaign."""

    id: int
    strategy: Strategy
    morphology_space: list[ParamSpec]
    controller_space: list[ParamSpec]
    trials_per_robot: int
    n_init_controllers: int
    ucb: UcbSpec
    seed: int
    #: One controller GP shared by the campaign (``hpc-bbo-contextual``).
    contextual: bool
    #: The evaluator kinds whose trials the campaign admits.
    evaluators: list[EvaluatorKind] = Field(default_factory=lambda: list(EVALUATOR_KINDS))
    #: Which trials count toward a robot's best: ``physical`` only, or ``any`` (older servers: every
    #: trial). A worker's trials of another fidelity are stored and listed, but a robot with none of
    #: this fidelity cannot be completed (409 ``no_physical_trials``).
    results_fidelity: ResultsFidelity = "any"
    #: Simulated trials per robot of its sim pass (0: none; :func:`trial_budget`).
    sim_trials_per_robot: int = 0


# --------------------------------------------------------------------------------------------- wafers, robots


class RobotPublic(_Response):
    """One robot: a morphology in a wafer slot."""

    id: int
    wafer_id: int
    campaign_id: int
    slot: int
    #: Physical units, morphology-space order.
    morphology: list[float]
    status: RobotStatus
    attempts: int
    #: Evaluation failures so far (``needs_attention`` at the campaign's ``max_failures``).
    failures: int = 0
    #: Max over ``bo`` trials (over all trials if none is ``bo``) of the campaign's results fidelity
    #: (``CampaignPublic.results_fidelity``); the value the morphology GP sees.
    best_reward: float | None = None
    #: Max over every trial of the campaign's results fidelity.
    best_reward_any: float | None = None
    best_trial_id: UUID | None = None
    n_trials: int = 0
    #: Worker name holding the active claim, if any.
    claimed_by: str | None = None


class WaferPublic(_Response):
    """One wafer (fabrication cycle) with its robots."""

    id: int
    campaign_id: int
    index: int
    status: WaferStatus
    robots: list[RobotPublic]
    notes: str = ""
    #: The purchase-order reference staff gave when they ordered it ("" if none).
    po: str = ""
    proposed_at: datetime
    ordered_at: datetime | None = None
    fabricated_at: datetime | None = None
    completed_at: datetime | None = None
    cancelled_at: datetime | None = None


class WafersPublic(_Response):
    """The wafers of a campaign, by index."""

    items: list[WaferPublic]
    next_cursor: int | None = None


class WaferOrder(_Request):
    """Staff place the order of a proposed wafer, with the purchase order's reference."""

    #: The purchase order (printed on the order sheet).
    po: PurchaseOrder = ""
    notes: Notes = ""

    model_config = _examples([{"po": "PO-4411", "notes": "fab run 17"}])


class FabricationReport(_Request):
    """Staff record that an ordered wafer arrived, with its per-slot yield."""

    #: Slots (0-based) whose robot came out broken; left out of the model.
    defective_slots: Annotated[list[Index], Field(max_length=64)] = Field(default_factory=list)
    notes: Notes = ""

    model_config = _examples([{"defective_slots": [3], "notes": "slot 3 leg snapped at release"}])

    @field_validator("defective_slots")
    @classmethod
    def _unique_slots(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v):
            raise ValueError("defective_slots must not repeat a slot")
        return sorted(v)


class FabricationAmend(_Request):
    """Staff correct a wafer's fabrication record (which slots are defective) while no robot of it has a
    trial, saying why."""

    #: The corrected set of defective slots (0-based), replacing the recorded one.
    defective_slots: Annotated[list[Index], Field(max_length=64)] = Field(default_factory=list)
    reason: Annotated[str, Field(min_length=1, max_length=4000, pattern=r"\S")]

    model_config = _examples([{"defective_slots": [3], "reason": "slots 0-2 and 4 were typed by mistake"}])

    @field_validator("defective_slots")
    @classmethod
    def _unique_slots(cls, v: list[int]) -> list[int]:
        if len(set(v)) != len(v):
            raise ValueError("defective_slots must not repeat a slot")
        return sorted(v)


class RobotBroken(_Request):
    """Staff mark a robot broken during testing (its trials are kept), saying why."""

    reason: Annotated[str, Field(min_length=1, max_length=4000, pattern=r"\S")]

    model_config = _examples([{"reason": "front-left leg snapped on stand 2"}])


class RobotReturn(_Request):
    """Staff return a ``needs_attention`` robot to service (the cause is fixed), saying why."""

    reason: Annotated[str, Field(min_length=1, max_length=4000, pattern=r"\S")]

    model_config = _examples([{"reason": "stand 2 driver fixed (loose USB cable)"}])


class WaferCancel(_Request):
    """Staff cancel a wafer that is not complete."""

    reason: Notes = ""

    model_config = _examples([{"reason": "fab line down"}])


# --------------------------------------------------------------------------------------------- trials


class Provenance(_Request):
    """Where a trial's reward came from."""

    kind: Literal["sim", "real"] = "sim"
    #: Hash of the simulator configuration (``SimConfig``), for sim trials.
    config_hash: ShortText | None = None
    #: Test stand, for real trials.
    station: ShortText | None = None
    #: Person who ran a real trial.
    operator: ShortText | None = None


Metrics = Annotated[
    dict[Annotated[str, Field(min_length=1, max_length=64)], Reward], Field(max_length=METRICS_MAX)
]


class TrialReport(_Request):
    """A worker posts one controller trial on its claimed robot (idempotent by ``trial_id``)."""

    #: Fencing epoch of the claim; a stale epoch gets 409.
    epoch: Epoch
    #: Client-made idempotency key: a retry with the same key and payload returns the stored row.
    trial_id: UUID
    #: 0-based position of the trial within the robot.
    index: Index
    #: Physical units, controller-space order.
    controller: Vector
    reward: Reward
    phase: TrialPhase
    provenance: Provenance = Field(default_factory=Provenance)
    #: Extra finite figures (dx, dy, final_height, saturation...), each within ``±REWARD_BOUND``.
    metrics: Metrics = Field(default_factory=dict)
    wall_s: Annotated[
        float, BeforeValidator(_json_number), Field(ge=0, le=86_400 * 30, allow_inf_nan=False)
    ] = 0.0

    model_config = _examples(
        [
            {
                "epoch": 1,
                "trial_id": "0b8f7a64-3c1e-4f7e-9a51-2f4f7d7e0c11",
                "index": 0,
                "controller": [20.0, 0.5, 0.1, 0.1, 0.05, 0.05, 0.8, 0.8],
                "reward": 1.23,
                "phase": "init",
                "provenance": {"kind": "sim", "config_hash": "3f2a9c"},
                "metrics": {"dx": 1.23, "dy": -0.04},
                "wall_s": 2.1,
            }
        ]
    )


class ManualTrial(_Request):
    """Staff post a trial run by hand on a real test stand (provenance ``real``)."""

    #: Optional idempotency key; the server makes one when absent.
    trial_id: UUID | None = None
    controller: Vector
    reward: Reward
    phase: TrialPhase = TrialPhase.BO
    operator: Name
    station: ShortText = ""
    metrics: Metrics = Field(default_factory=dict)
    notes: Notes = ""

    model_config = _examples(
        [
            {
                "controller": [20.0, 0.5, 0.1, 0.1, 0.05, 0.05, 0.8, 0.8],
                "reward": 0.41,
                "operator": "A. Liao",
                "station": "stand-2",
                "notes": "tethered, 20 s",
            }
        ]
    )


class TrialPublic(_Response):
    """One stored controller trial."""

    #: Server row id; also the cursor of ``GET /campaigns/{id}/trials?after=``.
    id: int
    trial_id: UUID
    robot_id: int
    campaign_id: int
    index: int
    controller: list[float]
    #: The robot's morphology (physical units), so contextual workers need no extra lookup.
    morphology: list[float]
    reward: float
    phase: TrialPhase
    provenance: dict[str, Any]
    #: ``simulated`` or ``physical``, derived from ``provenance.kind`` (:data:`FIDELITY_OF`; from an older
    #: server that sends none, derived here the same way).
    fidelity: Fidelity
    metrics: dict[str, float]
    wall_s: float = 0.0
    worker: str | None = None
    created_at: datetime

    @model_validator(mode="before")
    @classmethod
    def _derive_fidelity(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("fidelity") is None:
            kind = (data.get("provenance") or {}).get("kind", "sim")
            if kind in FIDELITY_OF:
                data = {**data, "fidelity": FIDELITY_OF[kind]}
        return data


class TrialsPage(_Response):
    """One page of trials in id order; pass ``next_cursor`` as ``after`` for the next page."""

    items: list[TrialPublic]
    next_cursor: int | None = None


# --------------------------------------------------------------------------------------------- claims


class ClaimRequest(_Request):
    """A worker asks for the next ready robot."""

    #: Defaults to the token's name.
    worker_name: Name | None = None
    #: Only claim robots of this campaign.
    campaign_id: Annotated[int, BeforeValidator(_json_number), Field(ge=1, le=ROW_ID_MAX)] | None = None
    #: The worker's id for this request, repeated on a retry: the same token and id get the same grant
    #: while its lease holds, never a second claim (docs/reliability.md §1).
    request_id: UUID | None = None
    #: What the worker evaluates with; only robots of campaigns that admit it are granted.
    evaluator: EvaluatorKind = "sim"
    #: Robots not to grant this time (an operator skipped them earlier in the session).
    exclude_robot_ids: (
        Annotated[
            list[Annotated[int, BeforeValidator(_json_number), Field(ge=1, le=ROW_ID_MAX)]],
            Field(max_length=EXCLUDE_MAX),
        ]
        | None
    ) = None

    model_config = _examples(
        [
            {
                "worker_name": "lab-pc-3/1",
                "request_id": "7b0d5c1e-2f4a-4c8e-9d3b-1a2b3c4d5e6f",
                "evaluator": "sim",
            }
        ]
    )


class ClaimGranted(_Response):
    """The answer to a successful claim: the robot, its campaign, the lease and the trials so far."""

    claim_id: int
    #: Fencing epoch; every later write of this claim carries it.
    epoch: int
    lease_expires_at: datetime
    lease_s: float
    #: Heartbeat every this many seconds (lease / 3).
    heartbeat_s: float
    robot: RobotPublic
    campaign: CampaignSettings
    #: This robot's trials already posted (a robot resumes after a worker crash).
    trials: list[TrialPublic]
    #: Active claims one token may hold at once (the server's ``FABLOOP_MAX_ACTIVE_CLAIMS``).
    max_active_claims: int | None = None
    #: The lab's names of the part: its campaign's name and its wafer's index (``None`` from older servers).
    campaign_name: str | None = None
    wafer_index: int | None = None
    #: Granted for the robot's sim pass (a sim worker on a campaign with ``sim_trials_per_robot > 0``):
    #: it runs the robot's simulated budget, and completing it gives the robot back for its physical pass.
    sim_pass: bool = False


class Heartbeat(_Request):
    """Extend the lease of a claim."""

    epoch: Epoch

    model_config = _examples([{"epoch": 1}])


class LeaseStatus(_Response):
    """The lease after a heartbeat."""

    claim_id: int
    epoch: int
    lease_expires_at: datetime


class ClaimComplete(_Request):
    """Close a claim: the robot is tuned and its best reward becomes final."""

    epoch: Epoch

    model_config = _examples([{"epoch": 1}])


class ClaimRelease(_Request):
    """Give a robot back (shutdown, lost stand...). ``failed=True`` marks the robot broken instead;
    ``evaluation_failed=True`` gives it back as a failed evaluation, which counts against the campaign's
    ``max_failures`` (then ``needs_attention``)."""

    epoch: Epoch
    reason: Notes = ""
    failed: StrictBool = False
    #: The evaluation failed (a driver's error or timeout, an operator's "broken"): counted.
    evaluation_failed: StrictBool = False

    model_config = _examples(
        [
            {"epoch": 1, "reason": "worker shutting down", "failed": False},
            {"epoch": 2, "reason": "driver exited with code 3", "evaluation_failed": True},
        ]
    )

    @model_validator(mode="after")
    def _one_outcome(self) -> ClaimRelease:
        if self.failed and self.evaluation_failed:
            raise ValueError(
                "failed (the robot is broken) and evaluation_failed (retry it) exclude each other"
            )
        return self


# --------------------------------------------------------------------------------------------- tokens, errors


class TokenCreate(_Request):
    """Admin creates an API token, optionally expiring ``expires_in_days`` days from now."""

    role: Role
    name: Name
    #: Whole days until the token stops working; omitted or ``null``: it never expires.
    expires_in_days: (
        Annotated[int, BeforeValidator(_json_number), Field(ge=1, le=TOKEN_EXPIRY_DAYS_MAX)] | None
    ) = None

    model_config = _examples(
        [
            {"role": "worker", "name": "lab-pc-3"},
            {"role": "staff", "name": "visiting-student", "expires_in_days": 90},
        ]
    )


class TokenPublic(_Response):
    """A token's metadata (the secret is shown only once, at creation, in ``token``)."""

    id: int
    name: str
    role: Role
    created_at: datetime
    revoked_at: datetime | None = None
    #: When the token stops working; ``None``: never.
    expires_at: datetime | None = None
    token: str | None = None


class ErrorBody(BaseModel):
    """The body of every 4xx (and 5xx) answer."""

    #: Stable snake_case code, e.g. ``stale_epoch``, ``validation_error``, ``not_found``.
    code: str
    message: str
    detail: Any | None = None

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"code": "stale_epoch", "message": "claim 12 is at epoch 3, the request carried 2"}]
        }
    )


class HealthPublic(_Response):
    """Liveness and readiness."""

    status: Literal["ok", "degraded"]
    database: bool
    version: str
