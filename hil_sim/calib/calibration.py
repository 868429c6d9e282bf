"""Calibration of the stochastic driver model (paper eq. 11-12) on real leader-follower pairs (issue 6).

``a(k+1) = beta * (v_op(gap(k)) - v(k)) + sigma0 * sqrt(v(k)) * dW``, ``dW ~ N(0, dt)``,
``v_op(s) = v0 / 2 * (tanh(s / s_c - alpha) + tanh(alpha))``.

Method ``de`` (default), in two stages:

1. The deterministic part ``(v0, beta, s_c, alpha)``: every training follower is replayed against its recorded
   leader from its recorded initial state (:mod:`hil_sim.calib_sim`), and the duration-weighted mean over pairs
   of the mixed normalised RMSE ``RMSE(gap)/mean(gap) + RMSE(v)/mean(v)`` (plus a collision penalty) is
   minimised by differential evolution (seeded, vectorised over the population, the population split over
   worker processes), then polished by L-BFGS-B with a batched central-difference gradient. The replay error
   hardly depends on beta once beta is large enough (the replayed follower then tracks ``v_op(gap)`` closely
   whatever beta is), while the one-step spread ``sigma0`` grows in proportion to beta along that ridge. So the
   objective adds ``nll_weight`` (default 0.01) times the one-step negative log-likelihood per step at the
   profiled ``sigma0`` (``0.5 ln mean(r^2 / (v dt))`` up to a constant): along the ridge the likelihood
   decides, elsewhere the replay error dominates.
2. ``sigma0`` by maximum likelihood of the one-step residuals ``r = a(k+1) - beta * (v_op(gap(k)) - v(k))``
   under ``N(0, sigma0^2 v dt)``: ``sigma0^2 = mean(r^2 / (v dt))`` over samples with ``v >= v_min``. By default
   the residuals are cross-fitted (``crossfit``): each training pair's residuals are taken under the
   deterministic part refitted without its fold, so ``sigma0`` is the spread on drivers the curve was not
   fitted to. ``mle`` (in-sample residuals) and ``coverage90`` (a quantile estimator) are the alternatives.

Method ``mle``: all five parameters by maximum likelihood of the one-step transitions (``sigma0`` profiled out,
so the deterministic part minimises ``mean(r^2 / (v dt))``); kept for comparison, it is the "one-step
regression" that gives a near-zero beta.

Uncertainty: a pairs bootstrap (stratified by source file), each replicate refitted from the full-sample
optimum by a damped Newton method whose finite-difference stencils for all replicates run in one batched
replay (the cross-fitting refits use the same machinery, with the held-out fold's pairs at weight 0).
Validation: the same replay and one-step statistics on held-out pairs, for the fit and for the paper's
Table 2 parameters side by side; either one seeded holdout per file, or (``folds > 0``) K-fold
cross-validation over pairs, every pair validated once by a full refit on the other folds.
"""

from __future__ import annotations

import inspect
import math
import time
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from scipy.optimize import differential_evolution, minimize
from scipy.stats import norm

from sdhl_runtime.config import DriverModel
from sdhl_runtime.driver_model import acceleration_std, mean_acceleration, one_step_loglik
from sdhl_runtime.errors import ConfigError

from ..jobs import ProcessPool, progress_bar
from .calib_data import OneStepSamples, Pair, one_step_samples
from .calib_sim import TrajectoryBatch

PARAM_NAMES = ("v0", "beta", "s_c", "alpha")
# Search box of the deterministic part. beta <= 8 1/s keeps the Euler speed update stable (beta * dt < 2 with
# margin); alpha >= 0 keeps the usual OVM shape (inflection at gap alpha * s_c >= 0).
DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    "v0": (5.0, 60.0),
    "beta": (0.005, 8.0),
    "s_c": (0.5, 60.0),
    "alpha": (0.0, 8.0),
}
METHODS = ("de", "mle")
SIGMA0_ESTIMATORS = ("crossfit", "mle", "coverage90")
GAP_SCALE_FLOOR = 2.0  # m: floor of a pair's mean gap in the normalised RMSE
SPEED_SCALE_FLOOR = 1.0  # m/s: floor of a pair's mean speed (pairs that mostly stand still)
COLLISION_WEIGHT = 10.0  # a mean simulated overlap of 10 % of the mean gap costs as much as 100 % NRMSE
Z50, Z90 = float(norm.ppf(0.75)), float(norm.ppf(0.95))


@dataclass(frozen=True)
class CalibrationSettings:
    method: str = "de"
    holdout: float = 0.25
    seed: int = 0
    bootstrap: int = 40
    workers: int = 1
    smooth_s: float = 1.0  # Savitzky-Golay window of the follower speed behind the one-step accelerations
    v_min: float = 1.0  # m/s: samples below are excluded from the likelihood (vanishing variance)
    sigma0_estimator: str = "crossfit"
    inner_folds: int = 5  # folds of the cross-fitted sigma0
    folds: int = 0  # > 0: validate by K-fold cross-validation over pairs instead of one holdout
    nll_weight: float = 0.01  # weight of the one-step NLL per step next to the replay error (method de)
    popsize: int = 15
    maxiter: int = 150
    tol: float = 0.0005
    speed_weight: float = 1.0
    bounds: dict[str, tuple[float, float]] = field(default_factory=lambda: dict(DEFAULT_BOUNDS))
    progress: bool = True

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError("--method", f"must be one of {', '.join(METHODS)}, got {self.method!r}")
        if not (math.isfinite(self.holdout) and 0.0 <= self.holdout < 1.0):
            raise ConfigError("--holdout", f"must be in [0, 1), got {self.holdout}")
        if self.bootstrap < 0:
            raise ConfigError("--bootstrap", f"must be >= 0, got {self.bootstrap}")
        if self.workers < 1:
            raise ConfigError("--workers", f"must be >= 1, got {self.workers}")
        if not (math.isfinite(self.smooth_s) and self.smooth_s >= 0):
            raise ConfigError("--smooth", f"must be >= 0 s, got {self.smooth_s}")
        if not (math.isfinite(self.v_min) and self.v_min > 0):
            raise ConfigError("--v-min", f"must be > 0 m/s, got {self.v_min}")
        if self.sigma0_estimator not in SIGMA0_ESTIMATORS:
            raise ConfigError("--sigma0", f"must be one of {', '.join(SIGMA0_ESTIMATORS)}, "
                              f"got {self.sigma0_estimator!r}")
        if self.inner_folds < 2:
            raise ConfigError("--inner-folds", f"must be >= 2, got {self.inner_folds}")
        if self.folds < 0 or self.folds == 1:
            raise ConfigError("--folds", f"must be 0 (one holdout) or >= 2, got {self.folds}")
        if not (math.isfinite(self.nll_weight) and self.nll_weight >= 0):
            raise ConfigError("--nll-weight", f"must be >= 0, got {self.nll_weight}")
        if self.popsize < 2:
            raise ConfigError("--popsize", f"must be >= 2, got {self.popsize}")
        if self.maxiter < 1:
            raise ConfigError("--maxiter", f"must be >= 1, got {self.maxiter}")
        for name in PARAM_NAMES:
            lo, hi = self.bounds[name]
            if not lo < hi:
                raise ConfigError(f"bounds.{name}", f"need lower < upper, got {lo}, {hi}")


class ParamSpace:
    """Maps the unit box (the optimisers' coordinates) to (v0, beta, s_c, alpha)."""

    def __init__(self, bounds: dict[str, tuple[float, float]]) -> None:
        self.lo = np.array([bounds[n][0] for n in PARAM_NAMES], dtype=float)
        self.hi = np.array([bounds[n][1] for n in PARAM_NAMES], dtype=float)

    def theta(self, z: np.ndarray) -> np.ndarray:
        return self.lo + np.asarray(z) * (self.hi - self.lo)

    def z(self, theta: np.ndarray) -> np.ndarray:
        return (np.asarray(theta) - self.lo) / (self.hi - self.lo)


def driver_model(theta: Sequence[float], sigma0: float) -> DriverModel:
    v0, beta, s_c, alpha = (float(x) for x in theta)
    return DriverModel(v0=v0, beta=beta, s_c=s_c, alpha=alpha, sigma0=float(sigma0))


def theta_of(model: DriverModel) -> np.ndarray:
    return np.array([model.v0, model.beta, model.s_c, model.alpha])


# --- objectives: per-pair terms, combined as a weighted mean (so a bootstrap is a re-weighting) -------------


class TrajectoryTerms:
    """Per-pair mixed normalised RMSE of the replayed follower (plus the collision penalty)."""

    def __init__(self, pairs: Sequence[Pair], speed_weight: float) -> None:
        self.batch = TrajectoryBatch(pairs)
        self.gap_scale = np.array([max(float(p.gap.mean()), GAP_SCALE_FLOOR) for p in pairs])
        self.speed_scale = np.array([max(float(p.v_follower.mean()), SPEED_SCALE_FLOOR) for p in pairs])
        self.speed_weight = speed_weight
        self.weights = np.array([p.n - 1 for p in pairs], dtype=float)  # each step of driving counts once

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        e = self.batch.errors(theta)
        return (np.sqrt(e.gap_sq / e.steps) / self.gap_scale
                + self.speed_weight * np.sqrt(e.speed_sq / e.steps) / self.speed_scale
                + COLLISION_WEIGHT * e.collision / e.steps / self.gap_scale)


class OneStepTerms:
    """Per-pair mean of r^2 / (v dt) over the one-step samples (method mle; the likelihood term of method de).

    The multiplicity-weighted mean of these terms over pairs is the profiled MLE of sigma0^2 at theta.
    """

    CHUNK = 8  # parameter sets per vectorised block (a block holds CHUNK x samples floats)

    def __init__(self, samples: OneStepSamples, dt: float) -> None:
        self.s = samples
        self.dt = dt
        self.weights = np.bincount(samples.pair_index, minlength=samples.n_pairs).astype(float)
        self._nonempty = np.flatnonzero(self.weights > 0)
        # samples are concatenated pair by pair, so each non-empty pair is one contiguous segment
        self._starts = np.searchsorted(samples.pair_index, self._nonempty)
        self._inv_vdt = 1.0 / (samples.v * dt)

    def __call__(self, theta: np.ndarray) -> np.ndarray:
        theta = np.atleast_2d(theta)
        out = np.zeros((theta.shape[0], self.s.n_pairs))
        for i in range(0, theta.shape[0], self.CHUNK):
            th = theta[i : i + self.CHUNK]
            v0, beta, s_c, alpha = (th[:, j : j + 1] for j in range(4))
            v_op = v0 / 2.0 * (np.tanh(self.s.gap[None, :] / s_c - alpha) + np.tanh(alpha))
            r = self.s.a_next[None, :] - beta * (v_op - self.s.v[None, :])
            r *= r
            r *= self._inv_vdt[None, :]
            out[i : i + self.CHUNK, self._nonempty] = (np.add.reduceat(r, self._starts, axis=1)
                                                       / self.weights[self._nonempty][None, :])
        return out


# Worker processes build their own objective once (initializer) and then evaluate slices of populations.
_WORKER_TERMS: Callable[[np.ndarray], np.ndarray] | None = None


def _init_worker(pairs: Sequence[Pair], speed_weight: float) -> None:
    global _WORKER_TERMS
    _WORKER_TERMS = TrajectoryTerms(pairs, speed_weight)


def _worker_terms(theta: np.ndarray) -> np.ndarray:
    if _WORKER_TERMS is None:  # pragma: no cover - the pool initializer always runs first
        raise RuntimeError("worker not initialised")
    return _WORKER_TERMS(theta)


class Objective:
    """The calibration objective at points of the unit box, in this process or split over a process pool.

    ``terms(z[M, 4]) -> [M, P]``: the per-pair terms of the main criterion (the replay error for method de,
    the one-step mean of r^2 / (v dt) for method mle). ``values(z, counts)``: the objective for pair
    multiplicities ``counts`` (all ones: the fit; a bootstrap resample; zeros on a held-out fold), the
    duration-weighted mean of the terms plus, for method de with ``nll_weight > 0``, ``nll_weight`` times the
    one-step negative log-likelihood per step at the profiled sigma0 (``0.5 * ln(sigma0^2)`` up to a constant
    that does not depend on the parameters).
    """

    def __init__(self, terms: TrajectoryTerms | OneStepTerms, space: ParamSpace, workers: int,
                 pairs: Sequence[Pair] | None = None, one_step: OneStepTerms | None = None,
                 nll_weight: float = 0.0) -> None:
        self.terms_local = terms
        self.weights = terms.weights
        self.space = space
        self.one_step = one_step if nll_weight > 0 else None
        self.nll_weight = nll_weight
        self.n_evals = 0
        self._pool = None
        if workers > 1 and isinstance(terms, TrajectoryTerms) and pairs is not None:
            # the campaigns' pool (hil_sim.jobs: spawned workers, SIGINT left to this process), each worker
            # building its objective once
            self._pool = ProcessPool(workers, initializer=_init_worker, initargs=(list(pairs), terms.speed_weight))
            self._workers = workers

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def terms(self, z: np.ndarray) -> np.ndarray:
        return self._terms(self.space.theta(np.atleast_2d(z)))

    def _terms(self, theta: np.ndarray) -> np.ndarray:
        self.n_evals += theta.shape[0]
        if self._pool is None or theta.shape[0] < 2 * self._workers:
            return self.terms_local(theta)
        chunks = np.array_split(theta, self._workers)
        return np.concatenate(self._pool.map(_worker_terms, chunks), axis=0)

    def values(self, z: np.ndarray, counts: np.ndarray | None = None) -> np.ndarray:
        """Objective at each row of ``z`` for pair multiplicities ``counts`` ((P,) or one row per point)."""
        z = np.atleast_2d(z)
        c = np.ones((z.shape[0], len(self.weights))) if counts is None else \
            np.broadcast_to(np.asarray(counts, dtype=float), (z.shape[0], len(self.weights)))
        theta = self.space.theta(z)
        w = c * self.weights
        f = np.einsum("mp,mp->m", self._terms(theta), w) / w.sum(axis=1)
        if self.one_step is not None:
            wo = c * self.one_step.weights
            sig2 = np.einsum("mp,mp->m", self.one_step(theta), wo) / np.maximum(wo.sum(axis=1), 1.0)
            f = f + self.nll_weight * 0.5 * np.log(np.maximum(sig2, 1e-300))
        return f

    def value_and_grad(self, z: np.ndarray, h: float = 1e-4) -> tuple[float, np.ndarray]:
        """Value and central-difference gradient from one batched evaluation of 2 * 4 + 1 points."""
        z = np.clip(z, 0.0, 1.0)
        plus = np.minimum(z + h * np.eye(4), 1.0)
        minus = np.maximum(z - h * np.eye(4), 0.0)
        f = self.values(np.vstack([z[None, :], plus, minus]))
        step = np.diag(plus) - np.diag(minus)
        return float(f[0]), (f[1:5] - f[5:9]) / step


# --- fitting --------------------------------------------------------------------------------------------


def _bar(total: int, desc: str, enabled: bool):  # type: ignore[no-untyped-def]
    return progress_bar(total, desc, enabled=enabled, leave=True, dynamic_ncols=True)


def _de_kwargs(seed: int) -> dict[str, Any]:
    # scipy >= 1.15 names the generator ``rng``; ``seed`` is its deprecated alias.
    if "rng" in inspect.signature(differential_evolution).parameters:
        return {"rng": np.random.default_rng(seed)}
    return {"seed": seed}


def fit_deterministic(objective: Objective, settings: CalibrationSettings) -> dict[str, Any]:
    """Differential evolution over the unit box, then an L-BFGS-B polish; returns z, value and diagnostics."""
    bar = _bar(settings.maxiter, "differential evolution", settings.progress)

    def callback(intermediate_result: Any) -> None:
        bar.update(1)
        bar.set_postfix(objective=f"{float(intermediate_result.fun):.4f}", refresh=False)

    t0 = time.perf_counter()
    de = differential_evolution(
        lambda zt: objective.values(zt.T), [(0.0, 1.0)] * 4, popsize=settings.popsize,
        maxiter=settings.maxiter, tol=settings.tol, polish=False, vectorized=True, updating="deferred",
        init="latinhypercube", callback=callback, **_de_kwargs(settings.seed))
    bar.close()
    t_de = time.perf_counter() - t0
    bar = _bar(100, "local polish (L-BFGS-B)", settings.progress)
    pol = minimize(objective.value_and_grad, de.x, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * 4,
                   options={"maxiter": 100}, callback=lambda *_: bar.update(1))
    bar.close()
    best_z, best_f = (pol.x, float(pol.fun)) if pol.fun <= de.fun else (de.x, float(de.fun))
    return {
        "z": np.clip(best_z, 0.0, 1.0),
        "objective": best_f,
        "de": {"objective": float(de.fun), "generations": int(de.nit), "function_calls": int(de.nfev),
               "converged": bool(de.success), "popsize": settings.popsize * 4, "seconds": round(t_de, 2)},
        "polish": {"objective": float(pol.fun), "iterations": int(pol.nit), "success": bool(pol.success),
                   "seconds": round(time.perf_counter() - t0 - t_de, 2)},
    }


def residuals(theta: np.ndarray, samples: OneStepSamples) -> np.ndarray:
    """One-step residuals a(k+1) - beta * (v_op(gap(k)) - v(k)) of one parameter set."""
    return samples.a_next - mean_acceleration(driver_model(theta, 0.0), samples.v, samples.gap)


def _weighted_quantile(x: np.ndarray, q: float, w: np.ndarray | None = None) -> float:
    if w is None:
        return float(np.quantile(x, q))
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, q * cw[-1])])


def standardised_sq(theta: np.ndarray, samples: OneStepSamples, dt: float) -> np.ndarray:
    """r^2 / (v dt) of every sample: sigma0^2 times a chi-square(1) draw if the model were right."""
    r = residuals(theta, samples)
    return r * r / (samples.v * dt)


def sigma0_from(u2: np.ndarray, estimator: str, w: np.ndarray | None = None) -> float:
    """sigma0 from standardised squared residuals: the MLE sqrt(mean u2), or (``coverage90``) the value that puts
    90 % of them inside the model's 90 % interval."""
    if estimator == "coverage90":
        return _weighted_quantile(np.sqrt(u2), 0.90, w) / Z90
    return float(math.sqrt(np.average(u2, weights=w)))


def estimate_sigma0(theta: np.ndarray, samples: OneStepSamples, dt: float, estimator: str = "mle",
                    pair_weights: np.ndarray | None = None) -> float:
    """sigma0 from the in-sample one-step residuals of the training samples (``pair_weights``: bootstrap counts).

    ``mle``: the Gaussian maximum-likelihood estimate sqrt(mean(r^2 / (v dt))).
    ``coverage90``: the value that puts 90 % of the standardised residuals inside the model's 90 % interval,
    a quantile estimator that is robust to the heavy tails of real residuals.
    (``crossfit``, the default of :func:`calibrate`, is :func:`crossfit_sigma0`.)
    """
    w = None if pair_weights is None else pair_weights[samples.pair_index]
    return sigma0_from(standardised_sq(theta, samples, dt), estimator, w)


def assign_folds(pairs: Sequence[Pair], folds: int, seed: int) -> np.ndarray:
    """Fold (0..K-1) of every pair: each source file's pairs are shuffled (seeded by ``seed`` and the file name)
    and dealt round-robin, so every fold gets its share of every file. ``K`` is capped at the number of pairs."""
    k = max(1, min(folds, len(pairs)))
    fold = np.zeros(len(pairs), dtype=int)
    offset = 0
    by_source: OrderedDict[str, list[int]] = OrderedDict()
    for i, p in enumerate(pairs):
        by_source.setdefault(p.source, []).append(i)
    for source, idx in by_source.items():
        rng = np.random.default_rng([seed, zlib.crc32(Path(source).name.encode()), 7])
        for j, i in enumerate(rng.permutation(idx)):
            fold[i] = (offset + j) % k
        offset += len(idx)  # the next file starts where this one stopped: folds stay balanced in size
    return fold


def crossfit_sigma0(objective: Objective, z_full: np.ndarray, train: Sequence[Pair], samples: OneStepSamples,
                    dt: float, folds: int, seed: int, bar: Any = None) -> dict[str, Any]:
    """sigma0 by maximum likelihood of cross-fitted (out-of-fold) one-step residuals.

    The training pairs are dealt into ``folds`` folds (:func:`assign_folds`); for each fold the deterministic
    part is refitted without it (batched damped Newton from the full-sample optimum, all folds at once), and
    the residuals of the fold's pairs are taken under that refit. sigma0^2 is the mean of r^2 / (v dt) over
    all these out-of-fold residuals: the spread the model shows on drivers it was not fitted to, which is what
    a controller meets. In-sample residuals are smaller, because the replay fit has partly adapted the curve
    to each training driver's preferred gaps.
    """
    fold = assign_folds(train, folds, seed)
    k = int(fold.max()) + 1
    counts = np.ones((k, len(train)))
    counts[fold[None, :] == np.arange(k)[:, None]] = 0.0
    z_fold, _ = batched_newton(objective, counts, z_full, iters=10, bar=bar)
    theta_fold = objective.space.theta(z_fold)
    sample_fold = fold[samples.pair_index]
    u2 = np.empty(samples.v.size)
    for f in range(k):
        m = sample_fold == f
        sub = OneStepSamples(samples.v[m], samples.gap[m], samples.a_next[m], samples.pair_index[m],
                             samples.n_pairs, samples.n_total)
        u2[m] = standardised_sq(theta_fold[f], sub, dt)
    return {"sigma0": sigma0_from(u2, "mle"), "u2": u2, "folds": k, "fold_of_pair": fold,
            "theta_folds": theta_fold}


# --- bootstrap ------------------------------------------------------------------------------------------


def _stencil(h: float) -> np.ndarray:
    eye = np.eye(4)
    off = [eye[i] + eye[j] for i in range(4) for j in range(i + 1, 4)]
    return h * np.vstack([np.zeros((1, 4)), eye, -eye, np.array(off)])


def batched_newton(objective: Objective, counts: np.ndarray, z0: np.ndarray, iters: int = 10,
                   h: float = 2e-3, bar: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """Minimise ``B`` re-weighted objectives at once from ``z0`` (damped Newton, finite differences).

    ``counts[b]`` are the pair multiplicities of replicate ``b`` (see :meth:`Objective.values`).

    Every iteration evaluates a 15-point stencil (value, gradient, full Hessian) around each replicate's point
    and four damped Newton steps, all replicates in one batched call; a replicate stops when no damping
    improves it. The Hessian's eigenvalues are taken in absolute value (saddle-free Newton) so each step is
    a descent direction. Near a bound the stencil is shifted ``h`` inside the box (the derivatives are taken
    there) while the point itself, and every step, may reach the bound. Returns (z, value).
    """
    n_rep = counts.shape[0]
    z = np.tile(np.clip(z0, 0.0, 1.0), (n_rep, 1))
    fval = np.full(n_rep, np.inf)
    active = np.ones(n_rep, dtype=bool)
    offsets = _stencil(h)
    pairs_ij = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    damping = np.array([0.0, 0.1, 1.0, 10.0])
    for _ in range(iters):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        centre = np.clip(z[idx], h, 1 - h)
        pts = np.concatenate([centre[:, None, :] + offsets[None], z[idx][:, None, :]], axis=1)
        n_pts = pts.shape[1]
        f = objective.values(pts.reshape(-1, 4), np.repeat(counts[idx], n_pts, axis=0)).reshape(idx.size, n_pts)
        f0, fp, fm, fij, fcur = f[:, 0], f[:, 1:5], f[:, 5:9], f[:, 9:15], f[:, 15]
        fval[idx] = fcur
        grad = (fp - fm) / (2 * h)
        hess = np.zeros((idx.size, 4, 4))
        for i in range(4):
            hess[:, i, i] = (fp[:, i] - 2 * f0 + fm[:, i]) / h**2
        for c, (i, j) in enumerate(pairs_ij):
            hess[:, i, j] = hess[:, j, i] = (fij[:, c] - fp[:, i] - fp[:, j] + f0) / h**2
        lam, vec = np.linalg.eigh(hess)
        lam = np.abs(lam)
        scale = np.maximum(lam.mean(axis=1, keepdims=True), 1e-12)
        lam = np.maximum(lam, 1e-6 * scale)
        cands = []
        for mu in damping:
            coef = np.einsum("bij,bi->bj", vec, grad) / (lam + mu * scale)  # (Q^T g) / (lambda + mu)
            cands.append(np.clip(z[idx] - np.einsum("bij,bj->bi", vec, coef), 0.0, 1.0))
        cand = np.stack(cands, axis=1)  # (b, 4 damping, 4)
        fc = objective.values(cand.reshape(-1, 4),
                              np.repeat(counts[idx], len(damping), axis=0)).reshape(idx.size, len(damping))
        best = np.argmin(fc, axis=1)
        fbest = fc[np.arange(idx.size), best]
        improved = fbest < fcur - 1e-10 * np.maximum(np.abs(fcur), 1.0)
        moved = cand[np.arange(idx.size), best]
        small = np.abs(moved - z[idx]).max(axis=1) < 1e-5
        z[idx[improved]] = moved[improved]
        fval[idx[improved]] = fbest[improved]
        active[idx[~improved | small]] = False
        if bar is not None:
            bar.update(1)
    return z, fval


def _bootstrap_counts(groups: Sequence[int], n_rep: int, rng: np.random.Generator) -> np.ndarray:
    """Pair multiplicities of ``n_rep`` resamples with replacement, stratified by group (source file)."""
    groups_a = np.asarray(groups)
    counts = np.zeros((n_rep, len(groups_a)))
    for g in np.unique(groups_a):
        members = np.flatnonzero(groups_a == g)
        for b in range(n_rep):
            counts[b] += np.bincount(rng.choice(members, members.size), minlength=len(groups_a))
    return counts


# --- validation ---------------------------------------------------------------------------------------------


def evaluate_model(model: DriverModel, pairs: Sequence[Pair], smooth_s: float, v_min: float,
                   batch: TrajectoryBatch | None = None) -> dict[str, Any]:
    """Replay and one-step statistics of a driver model on pairs: what the validation table reports."""
    batch = batch or TrajectoryBatch(pairs)
    dt = pairs[0].dt
    e = batch.errors(theta_of(model)[None, :])
    steps = e.steps.sum()
    samples = one_step_samples(pairs, smooth_s, v_min)
    loglik = one_step_loglik(model, samples.v, samples.gap, samples.a_next, dt)
    r = samples.a_next - mean_acceleration(model, samples.v, samples.gap)
    z = np.abs(r) / acceleration_std(model, samples.v, dt)
    per_pair_gap = np.sqrt(e.gap_sq[0] / e.steps)
    return {
        "gap_rmse": float(math.sqrt(e.gap_sq.sum() / steps)),
        "speed_rmse": float(math.sqrt(e.speed_sq.sum() / steps)),
        "gap_rmse_pair_median": float(np.median(per_pair_gap)),
        "nll_per_step": float(-loglik.mean()),
        "coverage50": float(np.mean(z <= Z50)),
        "coverage90": float(np.mean(z <= Z90)),
        "pairs": len(pairs),
        "steps": int(steps),
        "likelihood_samples": int(samples.v.size),
        "excluded_low_speed": float(1.0 - samples.v.size / max(samples.n_total, 1)),
        "pairs_with_collision": int((e.collision[0] > 0).sum()),
        "_per_pair_gap_rmse": per_pair_gap,
    }


def compare_on(pairs: Sequence[Pair], fitted: DriverModel, paper: DriverModel, smooth_s: float,
               v_min: float) -> dict[str, Any]:
    batch = TrajectoryBatch(pairs)
    return _comparison([evaluate_model(fitted, pairs, smooth_s, v_min, batch)],
                       [evaluate_model(paper, pairs, smooth_s, v_min, batch)])


# --- the pipeline ---------------------------------------------------------------------------------------


def split_pairs(pairs: Sequence[Pair], holdout: float, seed: int) -> tuple[list[Pair], list[Pair]]:
    """Train/validation split by pair, stratified by source file, seeded.

    Each file gives ``round(holdout * n)`` pairs (at least one when ``holdout > 0`` and the file has two or more)
    to validation and keeps at least one for training. Each file's draw is seeded by ``seed`` and the file's
    name, so a file's validation pairs do not change when other files are added: the validation set of a
    combined fit is the union of the single-file ones.
    """
    by_source: OrderedDict[str, list[Pair]] = OrderedDict()
    for p in pairs:
        by_source.setdefault(p.source, []).append(p)
    val_ids: set[int] = set()
    for source, group in by_source.items():
        rng = np.random.default_rng([seed, zlib.crc32(Path(source).name.encode())])
        n_val = 0 if holdout == 0 or len(group) < 2 else min(max(int(round(holdout * len(group))), 1),
                                                               len(group) - 1)
        for i in rng.permutation(len(group))[:n_val]:
            val_ids.add(group[i].pair_id)
    return [p for p in pairs if p.pair_id not in val_ids], [p for p in pairs if p.pair_id in val_ids]


@dataclass
class CalibrationResult:
    driver: DriverModel
    ci95: dict[str, list[float]]
    fit: dict[str, Any]
    validation: dict[str, Any] | None
    train: list[Pair]
    validation_pairs: list[Pair]
    bootstrap_samples: np.ndarray  # (B, 5): v0, beta, s_c, alpha, sigma0
    # cross-validation: the model that did not see each validation pair (else every pair maps to ``driver``)
    held_out_models: dict[int, DriverModel] = field(default_factory=dict)

    def model_for(self, pair: Pair) -> DriverModel:
        return self.held_out_models.get(pair.pair_id, self.driver)

    def to_json(self) -> dict[str, Any]:
        return {
            "driver": asdict_driver(self.driver),
            "ci95": self.ci95,
            "fit": self.fit,
            "validation": self.validation,
        }


@dataclass
class _Fit:
    model: DriverModel
    det: dict[str, Any]
    sigma0_info: dict[str, Any]
    boot: np.ndarray
    objective_text: str
    seconds: float


def _objective_text(settings: CalibrationSettings) -> str:
    if settings.method == "mle":
        return "one-step profiled likelihood: mean over training samples of r^2 / (v dt) (= sigma0^2)"
    text = ("duration-weighted mean over training pairs of RMSE(gap)/mean(gap) + "
            f"{settings.speed_weight:g} * RMSE(v)/mean(v) of the replayed follower "
            f"(+ {COLLISION_WEIGHT:g} * mean overlap/mean(gap) if the simulated gap < 0)")
    if settings.nll_weight > 0:
        text += (f" + {settings.nll_weight:g} * one-step NLL per step at the profiled sigma0 "
                 "(= 0.5 ln(mean r^2/(v dt)) + const)")
    return text


def _fit(train: Sequence[Pair], settings: CalibrationSettings) -> _Fit:
    """Deterministic part, sigma0 and (``settings.bootstrap``) the pairs bootstrap, on ``train``."""
    t0 = time.perf_counter()
    dt = train[0].dt
    space = ParamSpace(settings.bounds)
    samples = one_step_samples(train, settings.smooth_s, settings.v_min)
    if samples.v.size < 10:
        raise ConfigError("--v-min", f"only {samples.v.size} training samples at v >= {settings.v_min} m/s")
    one_step = OneStepTerms(samples, dt)
    if settings.method == "de":
        objective = Objective(TrajectoryTerms(train, settings.speed_weight), space, settings.workers, train,
                              one_step=one_step, nll_weight=settings.nll_weight)
    else:
        objective = Objective(one_step, space, settings.workers, train)
    estimator = settings.sigma0_estimator
    if estimator == "crossfit" and len(train) < 2:
        estimator = "mle"  # nothing to cross-fit with a single training pair
    try:
        det = fit_deterministic(objective, settings)
        theta = space.theta(det["z"])
        info: dict[str, Any] = {"estimator": estimator}
        if estimator == "crossfit":
            bar = _bar(10, f"cross-fitted sigma0 ({min(settings.inner_folds, len(train))} folds, batched refits)",
                       settings.progress)
            cf = crossfit_sigma0(objective, det["z"], train, samples, dt, settings.inner_folds, settings.seed, bar)
            bar.close()
            sigma0, u2 = cf["sigma0"], cf["u2"]
            info.update(folds=cf["folds"], in_sample=estimate_sigma0(theta, samples, dt, "mle"),
                        fold_beta=[float(b) for b in cf["theta_folds"][:, 1]])
        else:
            sigma0 = estimate_sigma0(theta, samples, dt, estimator)
            u2 = standardised_sq(theta, samples, dt)
        boot = np.empty((0, 5))
        if settings.bootstrap > 0 and len(train) >= 2:
            rng = np.random.default_rng(settings.seed + 1)
            sources = {s: i for i, s in enumerate(dict.fromkeys(p.source for p in train))}
            counts = _bootstrap_counts([sources[p.source] for p in train], settings.bootstrap, rng)
            bar = _bar(10, f"bootstrap ({settings.bootstrap} resamples, batched refits)", settings.progress)
            zb, _ = batched_newton(objective, counts, det["z"], iters=10, bar=bar)
            bar.close()
            theta_b = space.theta(zb)
            if estimator == "crossfit":
                # resampling pairs of the out-of-fold residuals (their refits are not repeated per replicate)
                sig_b = np.array([sigma0_from(u2, "mle", c[samples.pair_index]) for c in counts])
            else:
                sig_b = np.array([estimate_sigma0(tb, samples, dt, estimator, c) for tb, c in zip(theta_b, counts)])
            boot = np.column_stack([theta_b, sig_b])
    finally:
        objective.close()
    return _Fit(driver_model(theta, sigma0), det, info, boot, _objective_text(settings), time.perf_counter() - t0)


def _pool(stats: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pool :func:`evaluate_model` results of disjoint pair sets into the statistics of their union."""
    steps = sum(s["steps"] for s in stats)
    n_lik = sum(s["likelihood_samples"] for s in stats)
    n_all = sum(s["likelihood_samples"] / max(1.0 - s["excluded_low_speed"], 1e-12) for s in stats)
    per_pair = np.concatenate([s["_per_pair_gap_rmse"] for s in stats])

    def by_steps(key: str) -> float:
        return float(math.sqrt(sum(s[key] ** 2 * s["steps"] for s in stats) / steps))

    def by_samples(key: str) -> float:
        return float(sum(s[key] * s["likelihood_samples"] for s in stats) / max(n_lik, 1))

    return {
        "gap_rmse": by_steps("gap_rmse"), "speed_rmse": by_steps("speed_rmse"),
        "gap_rmse_pair_median": float(np.median(per_pair)),
        "nll_per_step": by_samples("nll_per_step"), "coverage50": by_samples("coverage50"),
        "coverage90": by_samples("coverage90"), "pairs": sum(s["pairs"] for s in stats), "steps": int(steps),
        "likelihood_samples": int(n_lik), "excluded_low_speed": float(1.0 - n_lik / max(n_all, 1.0)),
        "pairs_with_collision": sum(s["pairs_with_collision"] for s in stats), "_per_pair_gap_rmse": per_pair,
    }


def _comparison(fitted: Sequence[dict[str, Any]], paper: Sequence[dict[str, Any]]) -> dict[str, Any]:
    f, p = _pool(fitted), _pool(paper)
    better = int((f.pop("_per_pair_gap_rmse") < p.pop("_per_pair_gap_rmse")).sum())
    return {"fitted": f, "paper": p, "pairs_fitted_better_gap": better}


def cross_validate(pairs: Sequence[Pair], settings: CalibrationSettings
                   ) -> tuple[dict[str, Any], dict[int, DriverModel]]:
    """K-fold cross-validation over pairs (stratified by file): every pair is validated once, by the model
    fitted (deterministic part, sigma0) on the other folds; the statistics are pooled over all pairs.

    Returns the validation report (same keys as a holdout validation, plus ``scheme`` and ``per_fold``) and
    the held-out model of every pair.
    """
    fold = assign_folds(pairs, settings.folds, settings.seed)
    k = int(fold.max()) + 1
    inner = replace(settings, folds=0, holdout=0.0, bootstrap=0, progress=False)
    paper = DriverModel()
    per_source: OrderedDict[str, tuple[list[dict[str, Any]], list[dict[str, Any]]]] = OrderedDict()
    for p in pairs:
        per_source.setdefault(p.source, ([], []))
    per_fold, models = [], {}
    bar = _bar(k, f"cross-validation ({k} folds, full refits)", settings.progress)
    for f in range(k):
        train = [p for p, g in zip(pairs, fold) if g != f]
        val = [p for p, g in zip(pairs, fold) if g == f]
        res = _fit(train, inner)
        record: dict[str, Any] = {"validation": [p.pair_id for p in val], "driver": asdict_driver(res.model),
                                  "seconds": round(res.seconds, 1)}
        for src in dict.fromkeys(p.source for p in val):
            sub = [p for p in val if p.source == src]
            batch = TrajectoryBatch(sub)
            sf = evaluate_model(res.model, sub, settings.smooth_s, settings.v_min, batch)
            sp = evaluate_model(paper, sub, settings.smooth_s, settings.v_min, batch)
            per_source[src][0].append(sf)
            per_source[src][1].append(sp)
            record.setdefault("coverage90", {})[Path(src).name] = sf["coverage90"]
        per_fold.append(record)
        models.update({p.pair_id: res.model for p in val})
        bar.update(1)
    bar.close()
    fitted_all = [s for fs, _ in per_source.values() for s in fs]
    paper_all = [s for _, ps in per_source.values() for s in ps]
    out: dict[str, Any] = {"scheme": f"{k}-fold cross-validation by pair, stratified by file, seed {settings.seed}",
                           "pairs": [p.pair_id for p in pairs], **_comparison(fitted_all, paper_all),
                           "per_fold": per_fold}
    if len(per_source) > 1:
        out["by_source"] = {Path(src).name: _comparison(fs, ps) for src, (fs, ps) in per_source.items()}
    return out, models


def asdict_driver(d: DriverModel) -> dict[str, float]:
    return {"v0": d.v0, "beta": d.beta, "s_c": d.s_c, "alpha": d.alpha, "sigma0": d.sigma0}


def calibrate(pairs: Sequence[Pair], settings: CalibrationSettings,
              data_paths: Sequence[str | Path] = ()) -> CalibrationResult:
    """Fit, bootstrap and validate the driver model on ``pairs`` (see the module docstring).

    With ``settings.folds > 0`` the parameters are fitted on all pairs and validated by K-fold
    cross-validation (:func:`cross_validate`); otherwise one seeded holdout per file (:func:`split_pairs`).
    """
    t_start = time.perf_counter()
    if len(pairs) < 1:
        raise ConfigError("--data", "no pairs to calibrate on")
    dt = pairs[0].dt
    if settings.folds > 0:
        train, val = list(pairs), []
    else:
        train, val = split_pairs(pairs, settings.holdout, settings.seed)
    res = _fit(train, settings)
    model, det, boot = res.model, res.det, res.boot
    t_fit = time.perf_counter() - t_start
    names = PARAM_NAMES + ("sigma0",)
    ci95 = {n: [float(np.percentile(boot[:, i], 2.5)), float(np.percentile(boot[:, i], 97.5))]
            for i, n in enumerate(names)} if len(boot) else {}
    at_bound = [n for i, n in enumerate(PARAM_NAMES) if min(det["z"][i], 1 - det["z"][i]) < 1e-3]
    train_stats = evaluate_model(model, train, settings.smooth_s, settings.v_min)
    train_stats.pop("_per_pair_gap_rmse")
    validation = None
    held_out: dict[int, DriverModel] = {}
    if settings.folds > 0 and len(pairs) >= 2:
        validation, held_out = cross_validate(pairs, settings)
        val = list(pairs)
    elif val:
        validation = {"scheme": f"holdout {settings.holdout:g} of the pairs of each file, seed {settings.seed}",
                      "pairs": [p.pair_id for p in val],
                      **compare_on(val, model, DriverModel(), settings.smooth_s, settings.v_min)}
        if len({p.source for p in val}) > 1:
            validation["by_source"] = {
                Path(src).name: compare_on([p for p in val if p.source == src], model, DriverModel(),
                                           settings.smooth_s, settings.v_min)
                for src in dict.fromkeys(p.source for p in val)}
    sources_count: OrderedDict[str, int] = OrderedDict()
    for p in pairs:
        sources_count[Path(p.source).name] = sources_count.get(Path(p.source).name, 0) + 1
    fit = {
        "data": [str(x) for x in data_paths] or sorted({p.source for p in pairs}),
        "sources": dict(sources_count),
        "pairs": {"train": [p.pair_id for p in train], "validation": [p.pair_id for p in val]},
        "method": settings.method,
        "objective": {"definition": res.objective_text, "value": det["objective"],
                      "nll_weight": settings.nll_weight if settings.method == "de" else None},
        "sigma0_estimator": res.sigma0_info["estimator"],
        "sigma0": res.sigma0_info,
        "dt": round(dt, 9),
        "smoothing": {"filter": "Savitzky-Golay, quadratic, centred", "window_s": settings.smooth_s,
                      "applies_to": "follower speed behind the one-step accelerations a(k+1) = dv~/dt"},
        "v_min_likelihood": settings.v_min,
        "holdout": settings.holdout if settings.folds == 0 else 0.0,
        "folds": settings.folds,
        "seed": settings.seed,
        "bounds": {n: list(settings.bounds[n]) for n in PARAM_NAMES},
        "at_bound": at_bound,
        "optimizer": {"de": det["de"], "polish": det["polish"]},
        "bootstrap": {"resamples": len(boot), "stratified_by": "source file",
                      "refit": "damped Newton from the full-sample optimum, batched finite differences",
                      "std": {n: float(boot[:, i].std(ddof=1)) for i, n in enumerate(names)} if len(boot) > 1
                      else {}},
        "train": train_stats,
        "workers": settings.workers,
        "runtime_s": {"fit": round(t_fit, 1), "total": round(time.perf_counter() - t_start, 1)},
    }
    return CalibrationResult(model, ci95, fit, validation, train, val, boot, held_out)
