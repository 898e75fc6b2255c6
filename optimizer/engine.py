"""The HPC-BBO ask/tell engine (docs/algorithm.md §3, §4, §9): the next wafer, and the next controller of one robot.

No I/O and no state beyond the objects themselves: the service calls :func:`propose_wafer` with the
campaign's (morphology, best reward) pairs; a worker builds one :class:`ControllerSearch` per robot
from the trials the service hands it (physical, and optionally simulated) and loops ``ask`` ->
evaluate -> ``tell``.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from optimizer.acquisition import UcbAcquisition, beta
from optimizer.batch import propose_batch
from optimizer.fidelity import (
    PHYSICAL,
    SIMULATED,
    CrossFidelityGP,
    CrossFidelityHyperparameters,
    PhysicalPosterior,
    fidelity_codes,
)
from optimizer.gp import GaussianProcess, GpHyperparameters
from optimizer.maximize import ranked_maxima
from optimizer.settings import ControllerSearchSettings, GpFitSettings, UcbSettings
from optimizer.signal import sees_signal
from optimizer.space import Space, initial_design, sobol_points
from optimizer.training_set import select_training_set
from optimizer.trust_region import TrustRegion
from optimizer.types import FidelityLike, FloatArray, PosteriorModel


def propose_wafer(
    *,
    space: Space,
    X_done: FloatArray | None,
    y_done: FloatArray | None,
    K: int,
    rng: np.random.Generator,
    X_pending: FloatArray | None = None,
    init_design: Literal["sobol", "random"] = "sobol",
    ucb: UcbSettings | None = None,
) -> FloatArray:
    """The morphologies of the next wafer.

    Args:
        space: Morphology space.
        X_done: ``(n, d)`` morphologies of the campaign's finished robots (physical units); ``None``
            or ``n = 0`` for the first wafer. Defective robots are simply not passed.
        y_done: ``(n,)`` their best rewards, finite.
        K: Robots per wafer (>= 1).
        rng: Source of randomness.
        X_pending: ``(m, d)`` morphologies of robots still being tuned (hallucinated, never repeated).
        init_design: First wafer: ``"sobol"`` (scrambled Sobol) or ``"random"`` (uniform, as the
            authors' code).
        ucb: GP-UCB schedule (``t`` = n, ``d`` = space.dim).

    Returns:
        ``(K, d)`` morphologies, physical units, inside the space.

    Raises:
        ValueError: on a NaN/inf reward, an out-of-bounds morphology, mismatched shapes, bad ``K`` or
            an unknown ``init_design``.
    """
    if not isinstance(space, Space):
        raise ValueError(f"space must be a Space, got {type(space).__name__}")
    if isinstance(K, bool) or not isinstance(K, int | np.integer) or K < 1:
        raise ValueError(f"K (robots per wafer) must be a positive integer, got {K!r}")
    if init_design not in ("sobol", "random"):
        raise ValueError(f"init_design must be 'sobol' or 'random', got {init_design!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    X, y = _done_data(space, X_done, y_done)
    pending = None
    if X_pending is not None and np.size(X_pending) > 0:
        pending = np.atleast_2d(space.validate(X_pending))
    if X.shape[0] == 0:
        return space.from_unit(initial_design(int(K), space.dim, rng, kind=init_design))
    return propose_batch(X, y, space.bounds, int(K), rng, pending=pending, ucb=ucb)


def _done_data(space: Space, X_done: Any, y_done: Any) -> tuple[FloatArray, FloatArray]:
    if X_done is None or np.size(X_done) == 0:
        if y_done is not None and np.size(y_done) > 0:
            raise ValueError(f"y_done has {np.size(y_done)} rewards but X_done is empty")
        return np.zeros((0, space.dim)), np.zeros(0)
    X = np.atleast_2d(space.validate(X_done))
    try:
        y = np.asarray(y_done, dtype=float).reshape(-1) if y_done is not None else np.zeros(0)
    except (TypeError, ValueError) as exc:
        raise ValueError("y_done must be numeric") from exc
    if y.shape != (X.shape[0],):
        raise ValueError(f"y_done must have one reward per morphology ({X.shape[0]}), got {y.size}")
    bad = ~np.isfinite(y)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"reward of morphology #{i} is {y[i]}; rewards must be finite")
    return X, y


class ControllerSearch:
    """Per-robot controller BO, optionally contextual over the campaign's morphologies (docs/algorithm.md §4).

    Non-contextual: a GP over the robot's own trials (controller, 8 dims). Contextual: one GP over
    ``[controller (unit), morphology (unit)]`` (11 dims) with the campaign's other trials, the
    acquisition maximised over the controller with the morphology fixed at this robot's.

    Random initialisation (as the authors' code): non-contextual, uniform random controllers while
    the robot has fewer than ``n_init`` own trials; contextual, while own + shared trials number fewer
    than ``n_init`` (so only the campaign's first robot gets random ones).

    Scale: the model uses a bounded training set (``ControllerSearchSettings``, see
    ``optimizer.training_set``). It is re-selected and the hyperparameters refitted (warm-started)
    at the first model-based ``ask`` and then every ``refit_every`` own trials; in between, new own
    trials enter by an O(n^2) Cholesky extension, and shared trials told in between wait for the next
    refit. ``UcbSettings.paper_compat`` changes the acquisition only; the authors' refit after every
    trial is ``ControllerSearchSettings(refit_every=1)``.

    Multi-fidelity (issue 15, docs/algorithm.md §9): ``tell(..., fidelity="simulated")`` adds simulated
    trials, of this robot (no ``morphology``) or of other morphologies (kept only when contextual).
    Trials are physical by default, and without simulated trials nothing changes. With them, each
    refit fits a :class:`optimizer.fidelity.CrossFidelityGP` over both fidelities (up to
    ``max_simulated_points`` simulated trials besides the physical selection) and every rule runs on
    its physical posterior (:class:`optimizer.fidelity.PhysicalPosterior`): the no-signal test, the
    trust region, the Thompson draws (or GP-UCB), the incumbent (the best physical trial, else the
    model's best guess) and the near-duplicate rule; the robot's best simulated trials join the
    candidates' seeds. Everything counted in trials (``n_init``, ``refit_every``, the trust region,
    duplicates, :meth:`best`) counts physical trials only. The learned sim-to-physical correlation is
    :attr:`correlation` (and in :meth:`model_info`).

    Args:
        controller_space: Controller space (``d_c`` dims).
        morphology_space: Morphology space (``d_m`` dims).
        morphology: ``(d_m,)`` this robot's morphology, physical units.
        contextual: Share one model across morphologies.
        n_init: Random initial controllers (see above).
        ucb: GP-UCB schedule; ``t`` is the number of real observations in the GP, ``d = d_c``.
        rng: Source of randomness.
        settings: Training-set caps and refit schedule.
        warm_start: Hyperparameters to start the first fit from (e.g. the previous robot's):
            :class:`optimizer.gp.GpHyperparameters` for the physical-only model, or
            :class:`optimizer.fidelity.CrossFidelityHyperparameters` for the cross-fidelity one.
    """

    def __init__(
        self,
        *,
        controller_space: Space,
        morphology_space: Space,
        morphology: FloatArray,
        contextual: bool,
        n_init: int = 5,
        ucb: UcbSettings | None = None,
        rng: np.random.Generator,
        settings: ControllerSearchSettings | None = None,
        warm_start: GpHyperparameters | CrossFidelityHyperparameters | None = None,
    ) -> None:
        for name, sp in (("controller_space", controller_space), ("morphology_space", morphology_space)):
            if not isinstance(sp, Space):
                raise ValueError(f"{name} must be a Space, got {type(sp).__name__}")
        if not isinstance(contextual, bool):
            raise ValueError(f"contextual must be a bool, got {contextual!r}")
        if isinstance(n_init, bool) or not isinstance(n_init, int | np.integer) or n_init < 0:
            raise ValueError(f"n_init must be a non-negative integer, got {n_init!r}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        self.ucb = ucb if ucb is not None else UcbSettings()
        self.settings = settings if settings is not None else ControllerSearchSettings()
        if not isinstance(self.ucb, UcbSettings):
            raise ValueError(f"ucb must be UcbSettings, got {type(self.ucb).__name__}")
        if not isinstance(self.settings, ControllerSearchSettings):
            raise ValueError(f"settings must be ControllerSearchSettings, got {type(self.settings).__name__}")
        if warm_start is not None and not isinstance(
            warm_start, GpHyperparameters | CrossFidelityHyperparameters
        ):
            raise ValueError(
                "warm_start must be GpHyperparameters or CrossFidelityHyperparameters, got "
                f"{type(warm_start).__name__}"
            )
        if np.ndim(morphology) != 1:
            raise ValueError(
                f"morphology must be one ({morphology_space.dim},) vector, got shape {np.shape(morphology)}"
            )
        self.controller_space = controller_space
        self.morphology_space = morphology_space
        self.morphology = morphology_space.validate(morphology)
        self.contextual = contextual
        self.n_init = int(n_init)
        self._rng = rng
        self._u_morph = morphology_space.to_unit(self.morphology)
        d_c, d_m = controller_space.dim, morphology_space.dim
        self._own_X = np.zeros((0, d_c))  # unit controllers
        self._own_y = np.zeros(0)
        self._shared = _RowBuffer(d_c + d_m + 1)  # [unit controller, unit morphology, reward] rows
        self._sim_own = _RowBuffer(d_c + 1)  # simulated trials of this robot: [unit controller, reward]
        self._sim_shared = _RowBuffer(d_c + d_m + 1)  # simulated trials of other morphologies
        self._model: GaussianProcess | CrossFidelityGP | None = None
        self._post: PosteriorModel | None = None  # the model, or its physical view
        self._hyper = warm_start if isinstance(warm_start, GpHyperparameters) else None
        self._cf_hyper = warm_start if isinstance(warm_start, CrossFidelityHyperparameters) else None
        self._own_in_model = 0  # own trials already in the model (or deliberately left out)
        self._own_at_refit = 0
        self.n_refits = 0
        self._fill: FloatArray | None = None  # the space-filling sequence of the no-signal fallback
        self._fill_next = 0
        s = self.settings
        self._tr = TrustRegion(
            length=s.tr_length_init,
            length_init=s.tr_length_init,
            length_min=s.tr_length_min,
            length_max=s.tr_length_max,
            success_tol=s.tr_success_tol,
            failure_tol=s.tr_failure_tol or max(4, d_c),
        )

    # -- data ---------------------------------------------------------------------------------------
    @property
    def n_own(self) -> int:
        """Trials of this robot told so far."""
        return int(self._own_y.size)

    @property
    def n_shared(self) -> int:
        """Other robots' physical trials kept (always 0 when not contextual)."""
        return len(self._shared)

    @property
    def n_simulated(self) -> int:
        """Simulated trials kept: this robot's, plus other morphologies' when contextual."""
        return len(self._sim_own) + len(self._sim_shared)

    @property
    def model(self) -> GaussianProcess | CrossFidelityGP | None:
        """The current model (``None`` until the first model-based ``ask``): a GP, or a
        :class:`optimizer.fidelity.CrossFidelityGP` when the last refit had simulated trials."""
        return self._model

    @property
    def hyperparameters(self) -> GpHyperparameters | None:
        """The latest fitted hyperparameters of the physical-only GP (or its warm start)."""
        return self._hyper

    @property
    def cross_fidelity_hyperparameters(self) -> CrossFidelityHyperparameters | None:
        """The latest fitted hyperparameters of the cross-fidelity model (or its warm start)."""
        return self._cf_hyper

    @property
    def correlation(self) -> float | None:
        """The learned correlation ``rho`` of simulated and physical rewards (docs/algorithm.md §9).

        ``None`` while the current model is not a cross-fidelity one (no model yet, or no simulated
        trials at the last refit). Near 1: the simulation ranks controllers as reality does; near 0:
        it tells nothing and the physical posterior is that of the physical trials alone.
        """
        return self._model.correlation if isinstance(self._model, CrossFidelityGP) else None

    def tell(
        self,
        x_c: FloatArray,
        y: float | FloatArray,
        *,
        morphology: FloatArray | None = None,
        fidelity: FidelityLike = "physical",
    ) -> None:
        """Record trial results.

        Args:
            x_c: ``(d_c,)`` or ``(n, d_c)`` controllers, physical units, inside the space.
            y: Reward(s), one per controller, finite.
            morphology: ``None`` for this robot's own trials; otherwise the ``(d_m,)`` or
                ``(n, d_m)`` morphologies of another robot's trials (kept only when contextual).
            fidelity: ``"physical"`` (default) or ``"simulated"`` (or the codes
                :data:`optimizer.fidelity.PHYSICAL` / :data:`~optimizer.fidelity.SIMULATED`), for all
                the trials told or one per trial. Simulated trials of this robot are kept whether or
                not the search is contextual; they never count as this robot's trials.

        Raises:
            ValueError: on out-of-bounds or non-finite values, an unknown fidelity or mismatched
                lengths.
        """
        X = np.atleast_2d(self.controller_space.validate(x_c))
        try:
            yv = np.asarray(y, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"reward must be numeric, got {y!r:.80}") from exc
        if yv.size != X.shape[0]:
            raise ValueError(f"got {X.shape[0]} controllers but {yv.size} rewards")
        bad = ~np.isfinite(yv)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"reward #{i} is {yv[i]}; rewards must be finite")
        try:
            codes = fidelity_codes(fidelity, X.shape[0])
        except ValueError as exc:
            raise ValueError(f"got {X.shape[0]} controllers: {exc}") from None
        U = self.controller_space.to_unit(X)
        sim = codes == SIMULATED
        if morphology is None:
            if sim.any():
                self._sim_own.append(np.hstack([U[sim], yv[sim, None]]))
                U, yv = U[~sim], yv[~sim]
            self._own_X = np.vstack([self._own_X, U])
            self._own_y = np.concatenate([self._own_y, yv])
            for value in yv:
                self._tr.tell(float(value))
            return
        M = np.atleast_2d(self.morphology_space.validate(morphology))
        if M.shape[0] == 1 and X.shape[0] > 1:
            M = np.repeat(M, X.shape[0], axis=0)
        if M.shape[0] != X.shape[0]:
            raise ValueError(f"got {X.shape[0]} controllers but {M.shape[0]} morphologies")
        if not self.contextual:
            return  # another robot's data has no place in a per-morphology model
        rows = np.hstack([U, self.morphology_space.to_unit(M), yv[:, None]])
        if sim.any():
            self._sim_shared.append(rows[sim])
            rows = rows[~sim]
        self._shared.append(rows)

    def own_trials(self) -> tuple[FloatArray, FloatArray]:
        """This robot's physical trials: controllers ``(n_own, d_c)`` physical units and rewards ``(n_own,)``."""
        return self.controller_space.from_unit(self._own_X), self._own_y.copy()

    def best(self) -> tuple[FloatArray, float] | None:
        """This robot's best own physical trial ``(x_c (d_c,) physical, reward)``, or ``None`` before any."""
        if self.n_own == 0:
            return None
        i = int(np.argmax(self._own_y))
        return self.controller_space.from_unit(self._own_X[i]), float(self._own_y[i])

    # -- suggestions --------------------------------------------------------------------------------
    def in_random_phase(self) -> bool:
        """Whether the next ``ask`` returns a random initial controller (physical trials counted)."""
        seen = self.n_own + (self.n_shared if self.contextual else 0)
        return seen < self.n_init or seen == 0

    def ask(self) -> FloatArray:
        """The next controller to evaluate on this robot.

        Returns:
            ``(d_c,)`` controller, physical units, inside the space.
        """
        d_c = self.controller_space.dim
        start = self._simulated_start()
        if start is not None:
            return self.controller_space.from_unit(start)
        if self.in_random_phase():
            return self.controller_space.from_unit(self._rng.random(d_c))
        self._update_model()
        model = self._post
        assert model is not None and model.X_train_ is not None
        if self.settings.no_signal_fallback and not self.model_sees_signal():
            return self.controller_space.from_unit(self._space_filling_point())
        s = self.settings
        d = model.X_train_.shape[1]
        seeds = self._seeds(model)
        if s.acquisition == "thompson":
            u = self._not_a_duplicate(model, self._thompson_ranked(model, seeds))
            return self.controller_space.from_unit(np.clip(u[:d_c], 0.0, 1.0))
        acq = UcbAcquisition(model, beta(model.n_train, d_c, self.ucb), variance=self.ucb.paper_compat)
        fixed = {d_c + j: float(v) for j, v in enumerate(self._u_morph)} if self.contextual else None
        points, _ = ranked_maxima(
            acq,
            d,
            self._rng,
            fixed=fixed,
            n_candidates=s.n_candidates,
            n_polish=s.n_polish,
            x_seeds=seeds,
            f_grad=acq.value_and_grad,
            box=self._search_box(model, seeds),
        )
        u = self._not_a_duplicate(model, points)
        return self.controller_space.from_unit(np.clip(u[:d_c], 0.0, 1.0))

    def _simulated_start(self) -> FloatArray | None:
        """``(d_c,)`` unit controller: this robot's best simulated controller not yet run physically,
        while it has fewer than ``simulated_starts`` physical trials (``None`` otherwise, and always
        without simulated trials of its own, so a physical-only search is unchanged)."""
        if len(self._sim_own) == 0 or self.n_own >= self.settings.simulated_starts:
            return None
        rows = self._sim_own.array()
        order = np.argsort(-rows[:, -1], kind="stable")
        r = self.settings.duplicate_radius
        for i in order:
            u = rows[i, :-1]
            if self.n_own == 0 or np.min(np.linalg.norm(self._own_X - u, axis=1)) >= max(r, 1e-9):
                return np.asarray(u, dtype=float).copy()
        return None

    def _thompson_ranked(self, model: PosteriorModel, seeds: FloatArray | None) -> FloatArray:
        """Candidates ``(m, d)`` (Sobol in the trust region, plus the seeds) ranked by one posterior draw."""
        s = self.settings
        d_c = self.controller_space.dim
        lower, upper = self._search_box(model, seeds)
        U = lower[:d_c] + (upper[:d_c] - lower[:d_c]) * sobol_points(s.n_thompson_candidates, d_c, self._rng)
        S = np.zeros((0, d_c))
        if seeds is not None and seeds.shape[0]:
            S = np.clip(seeds[:, :d_c], lower[:d_c], upper[:d_c])
        F = self._face_candidates(np.vstack([S, U]), lower[:d_c], upper[:d_c])
        P = self._inputs(np.vstack([U, S, F]), None)
        draw = model.sample_posterior(P, self._rng)[0]
        return P[np.argsort(-draw, kind="stable")]

    def _face_candidates(self, base: FloatArray, lower: FloatArray, upper: FloatArray) -> FloatArray:
        """``(m, d_c)`` copies of ``base`` rows (seeds first) with coordinates near a face of the unit
        cube that the search box ``[lower, upper]`` reaches set onto it (``face_share``,
        ``face_snap_distance``, ``face_snap_prob``); copies left unchanged are dropped."""
        s = self.settings
        m = min(round(s.face_share * s.n_thompson_candidates), base.shape[0])
        if m == 0 or s.face_snap_prob == 0.0 or not (np.any(lower <= 0.0) or np.any(upper >= 1.0)):
            return np.zeros((0, base.shape[1]))
        F = base[:m].copy()
        to_lo = (lower <= 0.0) & (F <= s.face_snap_distance)
        to_hi = (upper >= 1.0) & (F >= 1.0 - s.face_snap_distance) & ~to_lo
        snap = self._rng.random(F.shape) < s.face_snap_prob
        F[snap & to_lo] = 0.0
        F[snap & to_hi] = 1.0
        moved = (snap & (to_lo | to_hi)).any(axis=1)
        return F[moved]

    def model_sees_signal(self) -> bool:
        """Whether the current model can tell controllers apart (:func:`optimizer.signal.sees_signal`;
        on the physical posterior of a cross-fidelity model)."""
        return self._post is not None and sees_signal(self._post)

    def _space_filling_point(self) -> FloatArray:
        """``(d_c,)`` the next unused point of this robot's scrambled Sobol sequence over the unit cube,
        skipping points within ``duplicate_radius`` of its own trials."""
        d_c = self.controller_space.dim
        if self._fill is None or self._fill_next >= self._fill.shape[0]:
            self._fill = sobol_points(256, d_c, self._rng)
            self._fill_next = 0
        r = self.settings.duplicate_radius
        while self._fill_next < self._fill.shape[0]:
            u = self._fill[self._fill_next]
            self._fill_next += 1
            if self.n_own == 0 or np.sqrt(((self._own_X - u) ** 2).sum(axis=1)).min() >= r:
                return u
        return self._rng.random(d_c)

    @property
    def trust_region(self) -> TrustRegion:
        """This robot's trust region (its length moves with the robot's own trials)."""
        return self._tr

    def _incumbent(self, model: PosteriorModel, seeds: FloatArray | None) -> FloatArray:
        """``(d,)`` model input of the incumbent: the best own trial, else the seed the model rates best."""
        if self.n_own > 0:
            best = self._own_X[int(np.argmax(self._own_y))]
            return self._inputs(best[None, :], None)[0]
        assert seeds is not None and seeds.shape[0] > 0
        cands = seeds.copy()
        if self.contextual:
            cands[:, self.controller_space.dim :] = self._u_morph
        return cands[int(np.argmax(model.predict_mean(cands)))]

    def _search_box(self, model: PosteriorModel, seeds: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """Where proposals are sought: the trust region if it is on, else the whole unit cube."""
        if self.settings.trust_region:
            return self._trust_box(model, seeds)
        assert model.X_train_ is not None
        d = model.X_train_.shape[1]
        return np.zeros(d), np.ones(d)

    def _trust_box(self, model: PosteriorModel, seeds: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """The acquisition's search box: the trust region on the controller dims, the cube elsewhere."""
        d_c = self.controller_space.dim
        assert model.X_train_ is not None and model.y_train_ is not None and model.hyperparameters is not None
        d = model.X_train_.shape[1]
        if seeds is None or seeds.shape[0] == 0:
            seeds = model.X_train_[np.argsort(-model.y_train_, kind="stable")[:1]]
        center = self._incumbent(model, seeds)
        lengthscales = np.asarray(model.hyperparameters.lengthscales)[:d_c]
        lo_c, hi_c = self._tr.box(center[:d_c], lengthscales)
        lower, upper = np.zeros(d), np.ones(d)
        lower[:d_c], upper[:d_c] = lo_c, hi_c
        return lower, upper

    def _not_a_duplicate(self, model: PosteriorModel, points: FloatArray) -> FloatArray:
        """The best-ranked point that is not within ``duplicate_radius`` of an own trial.

        A near-copy is kept only where the model expects it to beat the incumbent by more than the
        fitted noise (re-measuring there is then exploitation, not a wasted trial). If every ranked
        point is a near-copy, a uniform point of the trust region is returned.
        """
        r = self.settings.duplicate_radius
        if r <= 0.0 or self.n_own == 0:
            return points[0]
        d_c = self.controller_space.dim
        dist = np.sqrt(((points[:, None, :d_c] - self._own_X[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
        if dist[0] >= r:
            return points[0]
        incumbent = self._incumbent(model, None)
        gain = model.predict_mean(points[:1])[0] - model.predict_mean(incumbent[None, :])[0]
        assert model.hyperparameters is not None
        noise_sd = float(np.sqrt(model.hyperparameters.noise_variance)) * float(model.y_std_)
        if gain > noise_sd:
            return points[0]
        far = np.flatnonzero(dist >= r)
        if far.size:
            return points[int(far[0])]
        lower, upper = self._search_box(model, None)
        u = points[0].copy()
        u[:d_c] = lower[:d_c] + (upper[:d_c] - lower[:d_c]) * self._rng.random(d_c)
        return u

    def _seeds(self, model: PosteriorModel) -> FloatArray | None:
        """Best own trials, then the model's best points (their morphology is overwritten); with a
        cross-fidelity model, its best physical points, then its best simulated ones."""
        k = self.settings.n_seed_points
        if k == 0:
            return None
        X, y = model.X_train_, model.y_train_
        assert X is not None and y is not None
        own = np.argsort(-self._own_y, kind="stable")[:k]
        top = np.argsort(-y, kind="stable")[:k]
        seeds = [self._inputs(self._own_X[own], None), X[top]]
        if isinstance(model, PhysicalPosterior):
            seeds.append(model.X_simulated_[np.argsort(-model.y_simulated_, kind="stable")[:k]])
        return np.vstack(seeds)

    def _inputs(self, U_c: FloatArray, U_m: FloatArray | None) -> FloatArray:
        if not self.contextual:
            return U_c
        if U_m is None:
            U_m = np.repeat(self._u_morph[None, :], U_c.shape[0], axis=0)
        return np.hstack([U_c, U_m])

    @property
    def refit_due(self) -> bool:
        """Whether the next model-based ``ask`` re-selects the training set and refits."""
        s = self.settings
        return self._model is None or (s.refit_every > 0 and self.n_own - self._own_at_refit >= s.refit_every)

    def _update_model(self) -> None:
        if self.refit_due:
            self.refit()
            return
        if self.n_own > self._own_in_model:
            # Between refits: extend the Cholesky factor by the new own trials (no refit, O(n^2)).
            new = slice(self._own_in_model, self.n_own)
            assert self._model is not None  # refit_due holds while there is no model
            # (a cross-fidelity model takes them as physical, its default)
            self._set_model(self._model.condition_on(self._inputs(self._own_X[new], None), self._own_y[new]))
            self._own_in_model = self.n_own

    def _set_model(self, model: GaussianProcess | CrossFidelityGP) -> None:
        self._model = model
        self._post = PhysicalPosterior(model) if isinstance(model, CrossFidelityGP) else model

    def refit(self) -> GaussianProcess | CrossFidelityGP:
        """Re-select the training set and refit the hyperparameters now (warm-started).

        Returns:
            The new model (also kept as :attr:`model`): a :class:`optimizer.gp.GaussianProcess`, or a
            :class:`optimizer.fidelity.CrossFidelityGP` when there are simulated trials.

        Raises:
            RuntimeError: if there is no data at all.
        """
        s = self.settings
        if self.n_own + self.n_shared + self.n_simulated == 0:
            raise RuntimeError("ControllerSearch has no trials to fit a model on")
        d_c = self.controller_space.dim
        rows = self._shared.array()
        sh_X, sh_M, sh_y = rows[:, :d_c], rows[:, d_c:-1], rows[:, -1]
        sel = select_training_set(
            own_y=self._own_y,
            shared_context=sh_M,
            shared_y=sh_y,
            context=self._u_morph,
            max_points=s.max_points,
            fit_max_points=s.fit_max_points,
            nearest_fraction=s.nearest_fraction,
            best_fraction=s.best_fraction,
            rng=self._rng,
        )
        X_own = self._inputs(self._own_X[sel.own], None)
        X = X_own
        y = self._own_y[sel.own]
        if sel.shared.size:
            X = np.vstack([X_own, self._inputs(sh_X[sel.shared], sh_M[sel.shared])])
            y = np.concatenate([y, sh_y[sel.shared]])
        restarts = s.n_restarts_start if self.n_refits == 0 else s.n_restarts_refit
        fit = GpFitSettings(
            n_restarts=restarts, maxiter=s.maxiter, noise_variance_bounds=(1e-6, s.noise_variance_max)
        )
        model: GaussianProcess | CrossFidelityGP
        if self.n_simulated == 0:
            gp = GaussianProcess(self._hyper, settings=fit)
            gp.fit(X, y, rng=self._rng, fit_subset=sel.fit_subset)
            self._hyper = gp.hyperparameters
            model = gp
        else:
            model = self._fit_cross_fidelity(X, y, sel.fit_subset, fit)
        self._set_model(model)
        # Own trials left out by the cap (more own trials than max_points) are not appended later.
        self._own_in_model = self.n_own
        self._own_at_refit = self.n_own
        self.n_refits += 1
        return model

    def _fit_cross_fidelity(
        self, X: FloatArray, y: FloatArray, fit_subset: np.ndarray, fit: GpFitSettings
    ) -> CrossFidelityGP:
        """The cross-fidelity model of the physical selection ``(X, y, fit_subset)`` plus the simulated
        trials chosen by :func:`select_training_set` under the ``*_simulated_points`` caps."""
        s = self.settings
        d_c = self.controller_space.dim
        own = self._sim_own.array()
        rows = self._sim_shared.array()
        sel = select_training_set(
            own_y=own[:, -1],
            shared_context=rows[:, d_c:-1],
            shared_y=rows[:, -1],
            context=self._u_morph,
            max_points=s.max_simulated_points,
            fit_max_points=s.fit_max_simulated_points,
            nearest_fraction=s.nearest_fraction,
            best_fraction=s.best_fraction,
            rng=self._rng,
        )
        X_sim = self._inputs(own[sel.own, :d_c], None)
        y_sim = own[sel.own, -1]
        if sel.shared.size:
            X_sim = np.vstack([X_sim, self._inputs(rows[sel.shared, :d_c], rows[sel.shared, d_c:-1])])
            y_sim = np.concatenate([y_sim, rows[sel.shared, -1]])
        n_phys = y.size
        fidelity = np.r_[np.full(n_phys, PHYSICAL), np.full(y_sim.size, SIMULATED)]
        subset = np.concatenate([fit_subset, n_phys + sel.fit_subset])
        warm = self._cf_hyper
        if warm is None and self._hyper is not None and self._hyper.dim == X.shape[1]:
            h = self._hyper  # start from the physical-only fit: same shape, no correlation yet
            warm = CrossFidelityHyperparameters(
                h.lengthscales,
                h.lengthscales,
                h.signal_variance,
                h.signal_variance,
                0.0,
                h.noise_variance,
                h.noise_variance,
            )
        cf = CrossFidelityGP(warm, settings=fit)
        cf.fit(np.vstack([X, X_sim]), fidelity, np.concatenate([y, y_sim]), rng=self._rng, fit_subset=subset)
        self._cf_hyper = cf.hyperparameters
        return cf

    def model_info(self) -> dict[str, Any]:
        """JSON-ready summary: points in the model, points the last MAP saw, refits, hyperparameters;
        the simulated trials kept, the learned sim-to-physical ``correlation`` (``None`` without a
        cross-fidelity model) and its hyperparameters."""
        m = self._model
        return {
            "n_own": self.n_own,
            "n_shared": self.n_shared,
            "n_model_points": 0 if m is None else m.n_train,
            "n_fit_points": 0 if m is None else m.fit_info_.get("n_fit", 0),
            "n_refits": self.n_refits,
            "hyperparameters": None if self._hyper is None else self._hyper.to_dict(),
            "n_simulated": self.n_simulated,
            "n_model_simulated": int(np.sum(m.s_train_ == SIMULATED))
            if isinstance(m, CrossFidelityGP)
            else 0,
            "correlation": self.correlation,
            "cross_fidelity_hyperparameters": None if self._cf_hyper is None else self._cf_hyper.to_dict(),
        }


class _RowBuffer:
    """Append-only ``(n, width)`` float rows with amortised O(1) appends (trials arrive one by one)."""

    def __init__(self, width: int) -> None:
        self._data = np.zeros((64, width))
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, rows: FloatArray) -> None:
        k = rows.shape[0]
        if self._n + k > self._data.shape[0]:
            grown = np.zeros((max(2 * self._data.shape[0], self._n + k), self._data.shape[1]))
            grown[: self._n] = self._data[: self._n]
            self._data = grown
        self._data[self._n : self._n + k] = rows
        self._n += k

    def array(self) -> FloatArray:
        """A read-only view of the rows."""
        view = self._data[: self._n]
        view.flags.writeable = False
        return view
