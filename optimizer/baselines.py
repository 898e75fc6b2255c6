"""Joint-space baselines of the paper (docs/algorithm.md §6), all with one ask/tell shape.

Each optimises over one space (for the paper: ``PAPER_CONTROLLER_SPACE.concat(PAPER_MORPHOLOGY_SPACE)``,
11 dims); one evaluation = one fabrication cycle = one morphology = one experiment.

    opt = CmaEs(space, rng)
    for _ in range(budget):
        x = opt.ask()          # (d,) physical units
        opt.tell(x, reward(x))
"""

from __future__ import annotations

from typing import Any

import numpy as np

from optimizer.acquisition import UcbAcquisition, beta
from optimizer.gp import GaussianProcess
from optimizer.maximize import maximize_acquisition
from optimizer.settings import GpFitSettings, UcbSettings
from optimizer.space import Space
from optimizer.types import FloatArray

#: Asked and told points closer than this (max-norm, unit cube) are the same point.
_MATCH_TOL = 1e-9


class _AskTell:
    """Shared bookkeeping: validated tells, history and ``best()``."""

    def __init__(self, space: Space, rng: np.random.Generator) -> None:
        if not isinstance(space, Space):
            raise ValueError(f"space must be a Space, got {type(space).__name__}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.space = space
        self._rng = rng
        self._X = np.zeros((0, space.dim))  # unit cube
        self._y = np.zeros(0)

    @property
    def n_told(self) -> int:
        """Evaluations told so far."""
        return int(self._y.size)

    def _check_tell(self, x: Any, y: Any) -> tuple[FloatArray, float]:
        xv = self.space.validate(x)
        if np.ndim(xv) != 1:
            raise ValueError(f"tell takes one ({self.space.dim},) point at a time, got shape {np.shape(x)}")
        try:
            yv = float(y)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"reward must be a number, got {y!r:.80}") from exc
        if not np.isfinite(yv):
            raise ValueError(f"reward is {yv}; rewards must be finite")
        return self.space.to_unit(xv), yv

    def _record(self, u: FloatArray, y: float) -> None:
        self._X = np.vstack([self._X, u])
        self._y = np.append(self._y, y)

    def best(self) -> tuple[FloatArray, float] | None:
        """Best told point ``((d,) physical, reward)``, or ``None`` before any tell."""
        if self.n_told == 0:
            return None
        i = int(np.argmax(self._y))
        return self.space.from_unit(self._X[i]), float(self._y[i])


class RandomSearch(_AskTell):
    """Uniform random search over the box (the authors' ``random``, run for the full budget)."""

    def ask(self) -> FloatArray:
        """A uniform random point, ``(d,)`` physical units."""
        return self.space.from_unit(self._rng.random(self.space.dim))

    def tell(self, x: FloatArray, y: float) -> None:
        """Record the reward ``y`` of point ``x`` ``(d,)``."""
        self._record(*self._check_tell(x, y))


class CmaEs(_AskTell):
    """pycma CMA-ES (minimising ``-reward``) with a one-point-at-a-time ask/tell.

    The population of each generation is buffered: ``ask`` hands out its members in order and the
    generation is passed to pycma once all of them have been told (in any order). The Gaussian draws
    come from a ``numpy.random.Generator`` seeded from ``rng`` (pycma's ``randn`` option), so global
    numpy random state is neither used nor touched.

    Args:
        space: Search space.
        rng: Source of randomness (the CMA-ES seed and, with ``paper_compat``, the random ``x0``).
        sigma0: Initial step size in unit-cube coordinates (the default search runs on ``[0, 1]^d``
            from ``x0 = 0.5``).
        popsize: Population size; ``None`` for pycma's ``4 + floor(3 ln d)``.
        paper_compat: The authors' setting (docs/algorithm.md §6): variables on ``[0, 100]``,
            ``sigma0 = 0.6`` and a uniform random ``x0`` (``sigma0`` is then ignored).
    """

    def __init__(
        self,
        space: Space,
        rng: np.random.Generator,
        *,
        sigma0: float = 0.25,
        popsize: int | None = None,
        paper_compat: bool = False,
    ) -> None:
        super().__init__(space, rng)
        if (
            isinstance(sigma0, bool)
            or not isinstance(sigma0, int | float)
            or not np.isfinite(sigma0)
            or sigma0 <= 0
        ):
            raise ValueError(f"sigma0 must be a finite number > 0, got {sigma0!r}")
        if popsize is not None and (isinstance(popsize, bool) or not isinstance(popsize, int) or popsize < 2):
            raise ValueError(f"popsize must be None or an integer >= 2, got {popsize!r}")
        d = space.dim
        if d < 2:
            raise ValueError("CMA-ES needs at least 2 dimensions (pycma does not support d = 1)")
        self.paper_compat = paper_compat
        self._scale = 100.0 if paper_compat else 1.0
        x0 = rng.uniform(0.0, self._scale, d) if paper_compat else np.full(d, 0.5)
        sigma = 0.6 if paper_compat else float(sigma0)
        normal = np.random.default_rng(int(rng.integers(1, 2**31 - 1)))
        opts: dict[str, Any] = {
            "bounds": [0.0, self._scale],
            "verbose": -9,
            "seed": np.nan,  # "do nothing" to numpy's global RNG; draws come from `randn`
            "randn": lambda lam, n: normal.standard_normal((lam, n)),
        }
        if popsize is not None:
            opts["popsize"] = popsize
        import cma  # imported here: cma pulls in scipy.stats and matplotlib (~1.5 s), needed by CMA-ES only

        self._es = cma.CMAEvolutionStrategy(x0, sigma, opts)
        self._asked: list[FloatArray] = []  # solutions of the current generation, pycma scale
        self._handed = 0  # how many of them ask() has returned
        self._told: dict[int, float] = {}  # index in the generation -> -reward

    @property
    def popsize(self) -> int:
        """Population size of the strategy."""
        return int(self._es.popsize)

    def ask(self) -> FloatArray:
        """The next member of the current generation, ``(d,)`` physical units.

        Raises:
            RuntimeError: if the whole generation has been handed out but not all of it told.
        """
        if not self._asked:
            self._asked = [np.asarray(s, dtype=float) for s in self._es.ask()]
            self._handed, self._told = 0, {}
        if self._handed >= len(self._asked):
            missing = len(self._asked) - len(self._told)
            raise RuntimeError(
                f"CMA-ES generation fully asked; tell the {missing} outstanding point(s) first"
            )
        u = np.clip(self._asked[self._handed] / self._scale, 0.0, 1.0)
        self._handed += 1
        return self.space.from_unit(u)

    def tell(self, x: FloatArray, y: float) -> None:
        """Record the reward of a point returned by :meth:`ask`.

        Raises:
            ValueError: if ``x`` is not an outstanding asked point, or on a bad reward.
        """
        u, yv = self._check_tell(x, y)
        for i in range(self._handed):
            if i not in self._told:
                asked_u = np.clip(self._asked[i] / self._scale, 0.0, 1.0)
                if float(np.max(np.abs(asked_u - u))) <= _MATCH_TOL:
                    break
        else:
            raise ValueError("tell(x, y): x is not an outstanding point returned by ask()")
        self._told[i] = -yv
        self._record(u, yv)
        if len(self._told) == len(self._asked):
            self._es.tell(self._asked, [self._told[j] for j in range(len(self._asked))])
            self._asked = []


class StandardBo(_AskTell):
    """Sequential GP-UCB over the joint space (the authors' ``bayesopt``): ``n_init`` random points,
    then one UCB maximiser per step, with the GP refitted (warm-started) after every tell.

    Args:
        space: Search space.
        rng: Source of randomness.
        n_init: Random initial points.
        ucb: GP-UCB schedule (``t`` = points told, ``d`` = space.dim).
        n_candidates: Sobol candidates of the acquisition maximiser.
        gp_settings: Hyperparameter fit of the GP (default ``GpFitSettings()``).
    """

    def __init__(
        self,
        space: Space,
        rng: np.random.Generator,
        *,
        n_init: int = 5,
        ucb: UcbSettings | None = None,
        n_candidates: int = 2048,
        gp_settings: GpFitSettings | None = None,
    ) -> None:
        super().__init__(space, rng)
        if isinstance(n_init, bool) or not isinstance(n_init, int) or n_init < 1:
            raise ValueError(f"n_init must be a positive integer, got {n_init!r}")
        self.n_init = n_init
        self.ucb = ucb if ucb is not None else UcbSettings()
        if not isinstance(self.ucb, UcbSettings):
            raise ValueError(f"ucb must be UcbSettings, got {type(self.ucb).__name__}")
        self.n_candidates = n_candidates
        self._gp = GaussianProcess(settings=gp_settings)

    def ask(self) -> FloatArray:
        """The next point, ``(d,)`` physical units."""
        d = self.space.dim
        if self.n_told < self.n_init:
            return self.space.from_unit(self._rng.random(d))
        gp = self._gp.fit(self._X, self._y, rng=self._rng)
        acq = UcbAcquisition(gp, beta(self.n_told, d, self.ucb), variance=self.ucb.paper_compat)
        seeds = self._X[np.argsort(-self._y, kind="stable")[:5]]
        u = maximize_acquisition(
            acq, d, self._rng, n_candidates=self.n_candidates, x_seeds=seeds, f_grad=acq.value_and_grad
        )
        return self.space.from_unit(u)

    def tell(self, x: FloatArray, y: float) -> None:
        """Record the reward ``y`` of point ``x`` ``(d,)``."""
        self._record(*self._check_tell(x, y))
