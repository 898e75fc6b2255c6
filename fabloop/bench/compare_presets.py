"""Budgets of the paper comparison (``fabloop bench compare --preset ...``), docs/algorithm.md §3, §6.

A preset fixes everything a run's numbers depend on except the method and the seed: the wafer budget
of HPC-BBO, the controller budget per robot, the evaluation budget of the joint-space baselines and the
episode length. Accounting (docs/algorithm.md §6): for HPC-BBO one fabrication cycle is one wafer of ``wafer_size``
morphologies; for the baselines one evaluation is one cycle, one morphology and one experiment.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

#: The paper's methods (docs/algorithm.md §6) plus the workers' parallel contextual schedule, in report order.
METHODS: tuple[str, ...] = (
    "hpc-bbo-contextual",
    "hpc-bbo",
    "hpc-bbo-contextual-parallel",
    "standard-bo",
    "cma-es",
    "random",
)
#: Methods that fabricate wafers of ``wafer_size`` robots and tune each robot's controller.
HPC_METHODS: frozenset[str] = frozenset({"hpc-bbo-contextual", "hpc-bbo", "hpc-bbo-contextual-parallel"})
#: Methods searching the joint 11-d (controller, morphology) box, one new morphology per evaluation.
BASELINE_METHODS: frozenset[str] = frozenset({"standard-bo", "cma-es", "random"})


@dataclass(frozen=True)
class Preset:
    """One comparison budget.

    Attributes:
        name: ``quick``, ``reduced`` or ``paper``.
        n_wafers: Fabrication cycles of HPC-BBO (the first wafer is the initial design).
        wafer_size: Robots per wafer, ``K``.
        n_ctrl_iters: Model-based controller trials per robot (the BO phase whose maximum is ``R*``).
        n_ctrl_init: Random controllers that start a controller GP (contextual: once per campaign,
            i.e. only the first robot; non-contextual: every robot), as in the authors' code.
        baseline_evals: Evaluations (= cycles = morphologies = experiments) of each joint-space baseline.
        standard_bo_init: Random initial points of standard BO (the code's ``init_uc``).
        n_seeds: Default number of seeds (``0..n_seeds-1``).
        n_control_steps: Simulated control steps per episode (401 = the source's 20.05 s).
        share_every: Parallel contextual: rounds between two exchanges of the sibling robots' new trials
            (the workers' ``sync_every``, 3 by default).
    """

    name: str
    n_wafers: int
    wafer_size: int
    n_ctrl_iters: int
    n_ctrl_init: int
    baseline_evals: int
    standard_bo_init: int
    n_seeds: int
    n_control_steps: int
    share_every: int

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name != "name" and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
                raise ValueError(f"Preset.{f.name} must be an integer >= 1, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready field mapping."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Preset:
        """Inverse of :meth:`to_dict`."""
        return cls(**data)

    def n_experiments(self, method: str) -> int:
        """Controller evaluations (episodes) one run of ``method`` performs.

        The contextual methods run ``n_ctrl_init`` random controllers once (parallel: once per robot of
        the first wafer, which starts with an empty shared GP, as the workers do; an upper bound when
        ``share_every < n_ctrl_init``, since siblings' shared trials then end the random phase early).
        """
        robots = self.n_wafers * self.wafer_size
        if method == "hpc-bbo-contextual":
            return self.n_ctrl_init + robots * self.n_ctrl_iters
        if method == "hpc-bbo-contextual-parallel":
            return self.wafer_size * self.n_ctrl_init + robots * self.n_ctrl_iters
        if method == "hpc-bbo":
            return robots * (self.n_ctrl_init + self.n_ctrl_iters)
        if method in BASELINE_METHODS:
            return self.baseline_evals
        raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")


PRESETS: dict[str, Preset] = {
    # CI-sized: seconds per run, short episodes, exercises every code path.
    "quick": Preset(
        name="quick",
        n_wafers=2,
        wafer_size=3,
        n_ctrl_iters=4,
        n_ctrl_init=2,
        baseline_evals=10,
        standard_bo_init=3,
        n_seeds=2,
        n_control_steps=60,
        share_every=2,
    ),
    # docs/algorithm.md §3 reduced reproduction; baselines get >= 100 evaluations to see where they cross.
    "reduced": Preset(
        name="reduced",
        n_wafers=6,
        wafer_size=5,
        n_ctrl_iters=30,
        n_ctrl_init=5,
        baseline_evals=100,
        standard_bo_init=5,
        n_seeds=5,
        n_control_steps=401,
        share_every=3,
    ),
    # The paper's budget (docker example "5 5 5 50 100"): 21 wafers x 5 robots x 50 iterations.
    "paper": Preset(
        name="paper",
        n_wafers=21,
        wafer_size=5,
        n_ctrl_iters=50,
        n_ctrl_init=5,
        baseline_evals=200,
        standard_bo_init=5,
        n_seeds=5,
        n_control_steps=401,
        share_every=3,
    ),
}
