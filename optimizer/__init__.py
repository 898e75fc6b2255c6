"""fabloop's optimizer: pure numerics (numpy, scipy, cma) for HPC-BBO (Liao et al., ICRA 2019).

Arrays in, arrays out; no I/O, no environment reads, no global random state (every random function
takes a ``numpy.random.Generator``). Layout: ``space`` (boxes, designs) -> ``kernels``/``gp`` (model)
-> ``acquisition`` (GP-UCB) -> ``maximize`` (inner optimiser) -> ``batch`` (one wafer) -> ``engine``
(the ask/tell API the service, workers and benchmarks use); ``fidelity`` (the cross-fidelity model of
simulated and physical trials, issue 15) feeds the engine; ``baselines`` for the comparisons.
"""

from optimizer.acquisition import beta, ucb
from optimizer.baselines import CmaEs, RandomSearch, StandardBo
from optimizer.batch import propose_batch
from optimizer.engine import ControllerSearch, propose_wafer
from optimizer.fidelity import (
    PHYSICAL,
    SIMULATED,
    CrossFidelityGP,
    CrossFidelityHyperparameters,
    PhysicalPosterior,
    fidelity_codes,
)
from optimizer.gp import GaussianProcess, GpHyperparameters
from optimizer.kernels import Matern52
from optimizer.maximize import maximize_acquisition
from optimizer.settings import ControllerSearchSettings, GpFitSettings, UcbSettings
from optimizer.space import PAPER_CONTROLLER_SPACE, PAPER_MORPHOLOGY_SPACE, Param, Space, initial_design
from optimizer.training_set import TrainingSelection, select_training_set
from optimizer.types import FidelityLike, FidelityName, PosteriorModel

__all__ = [
    "PAPER_CONTROLLER_SPACE",
    "PAPER_MORPHOLOGY_SPACE",
    "PHYSICAL",
    "SIMULATED",
    "CmaEs",
    "ControllerSearch",
    "ControllerSearchSettings",
    "CrossFidelityGP",
    "CrossFidelityHyperparameters",
    "FidelityLike",
    "FidelityName",
    "GaussianProcess",
    "GpFitSettings",
    "GpHyperparameters",
    "Matern52",
    "Param",
    "PhysicalPosterior",
    "PosteriorModel",
    "RandomSearch",
    "Space",
    "StandardBo",
    "TrainingSelection",
    "UcbSettings",
    "beta",
    "fidelity_codes",
    "initial_design",
    "maximize_acquisition",
    "propose_batch",
    "propose_wafer",
    "select_training_set",
    "ucb",
]
