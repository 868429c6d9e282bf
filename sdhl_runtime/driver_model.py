"""Stochastic driver model of the human leader (paper eq. 11-14), numpy reference.

``a_L(k+1) = beta * (v_op(s) - v_L) + sigma0 * sqrt(v_L) * dW``, ``dW ~ N(0, dt)``, with the optimal velocity
``v_op(s) = v0 / 2 * (tanh(s / s_c - alpha) + tanh(alpha))`` and ``s`` the leader's radar gap to the background HV.

The discretisation (eq. 13-14) cuts ``[a_min, a_max]`` into ``m`` equal intervals. The Gaussian tails are folded
into the end intervals, so the probabilities sum to one; each interval's value is the Gaussian mean restricted to
the (finite) interval, so every value lies inside ``[a_min, a_max]``. The generated C (``codegen``) implements the
same formulas in the same order of operations; tests compare the two.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Sequence

import numpy as np

from .config import DriverModel

_SQRT2 = math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
# Below this mass an interval's truncated mean cannot be computed reliably; its value is then the point of the
# interval nearest to the Gaussian's mean, which is the limit of the truncated mean far in the tail.
MASS_FLOOR = 1e-250
# A leader at (or numerically below) standstill has no diffusion: all mass goes to the interval holding the mean.
SIGMA_FLOOR = 1e-12
# m/s: below this speed the "flat" spread (config.SPREADS) ramps linearly down to no diffusion at standstill.
SPREAD_RAMP_V = 1.0


def spread_factor(spread: str, v: float) -> float:
    """The speed's factor in the spread of the next acceleration, ``std = sigma0 sqrt(dt) * factor``:
    ``sqrt(v)`` for the paper's "sqrt_v", ``min(v / SPREAD_RAMP_V, 1)`` for "flat" (v clipped at 0). Written in
    the order of operations of the generated C (codegen/symbolic.py, ``leader_spread``)."""
    v = max(v, 0.0)
    return math.sqrt(v) if spread == "sqrt_v" else min(v / SPREAD_RAMP_V, 1.0)


def spread_variance(spread: str, v: float | np.ndarray) -> float | np.ndarray:
    """``spread_factor`` squared, vectorised: ``v`` ("sqrt_v") or ``min(v / SPREAD_RAMP_V, 1)^2`` ("flat"),
    v clipped at 0; the variance of the next acceleration is ``sigma0^2 dt`` times this."""
    v = np.maximum(np.asarray(v, dtype=float), 0.0)
    return v if spread == "sqrt_v" else np.minimum(v / SPREAD_RAMP_V, 1.0) ** 2


def hv_gap_variance(steps: int, dt: float) -> float:
    """Variance of the leader's radar gap ``steps`` periods ahead per unit ``sigma_hv^2`` from the background HV's
    own motion: its speed a random walk ``v_HV(k+1) = v_HV(k) + sigma_hv sqrt(dt) eps`` from the measured one, the
    gap moving with it as in the tree (``s(k+1) = s(k) + dt (v_HV(k) - v(k))``), so the HV's increments reach the
    gap one period late: ``dt^3 * sum_{m=1}^{steps-1} m^2`` (about ``t^3/3``). Independent of the leader's
    branches, it adds to the tree's own spread of the gap."""
    n = max(steps - 1, 0)
    return dt**3 * (n * (n + 1) * (2 * n + 1) // 6)


# s: the window of the background HV's measured acceleration (IN_A_HV): the least-squares slope of its speed
# (the leader's speed plus its radar range rate) over the last HV_ACCEL_WINDOW_S. The calibration estimates it from
# the records the same way (hil_sim.calib.calib_family.causal_acceleration).
HV_ACCEL_WINDOW_S = 0.5


def hv_decay(tau_hv: float, dt: float) -> float:
    """Per-step factor of the HV's predicted acceleration, ``exp(-dt / tau_hv)``; 0 when ``tau_hv`` is 0 (off)."""
    return math.exp(-dt / tau_hv) if tau_hv > 0.0 else 0.0


def hv_speeds(v_hv: float, a_hv: float, tau_hv: float, dt: float, steps: int) -> list[float]:
    """The background HV's predicted speed at depths ``0..steps``: its measured acceleration ``a_hv`` decaying by
    :func:`hv_decay` per step, the speed stopping at 0: ``v(k+1) = max(v(k) + dt a(k), 0)``, ``a(k+1) = rho
    a(k)``. With ``tau_hv`` 0 the HV keeps its measured speed (the paper). The generated C computes the same
    recursion (tree_template.c)."""
    if not tau_hv > 0.0:
        return [v_hv] * (steps + 1)
    out = [v_hv]
    a, rho = a_hv, hv_decay(tau_hv, dt)
    for _ in range(steps):
        out.append(max(out[-1] + dt * a, 0.0))
        a *= rho
    return out


class WindowSlope:
    """Causal least-squares slope of a signal over its last ``window_s`` seconds (the HV's acceleration from its
    speed): ``round(window_s / period_s) + 1`` samples at their arrival times. :attr:`value` is None until the
    window is full; a non-finite sample, a pause longer than ``max_gap_s`` or a jump larger than ``max_jump``
    (another target: a cut-in, a lane change) restarts it. On evenly spaced samples it equals the calibration's
    ``causal_acceleration`` (a Savitzky-Golay first derivative)."""

    def __init__(self, window_s: float = HV_ACCEL_WINDOW_S, period_s: float = 0.1, max_gap_s: float = 0.15,
                 max_jump: float = 2.0) -> None:
        if not (window_s > 0.0 and period_s > 0.0 and max_gap_s > 0.0 and max_jump > 0.0):
            raise ValueError("WindowSlope: window_s, period_s, max_gap_s and max_jump must be > 0")
        self.n = max(int(round(window_s / period_s)) + 1, 2)
        self.max_gap_s, self.max_jump = max_gap_s, max_jump
        self._samples: deque[tuple[float, float]] = deque(maxlen=self.n)

    def reset(self) -> None:
        self._samples.clear()

    def update(self, t: float, x: float) -> None:
        if not (math.isfinite(t) and math.isfinite(x)):
            self.reset()
            return
        if self._samples:
            t_last, x_last = self._samples[-1]
            if not 0.0 < t - t_last <= self.max_gap_s or abs(x - x_last) > self.max_jump:
                self.reset()
        self._samples.append((t, x))

    @property
    def last_rate(self) -> float | None:
        """The slope between the two newest samples (the mean rate over the last period), None before two."""
        if len(self._samples) < 2:
            return None
        (t0, x0), (t1, x1) = self._samples[-2], self._samples[-1]
        return (x1 - x0) / (t1 - t0)

    @property
    def value(self) -> float | None:
        if len(self._samples) < self.n:
            return None
        t0 = self._samples[-1][0]
        ts = [t - t0 for t, _ in self._samples]
        xs = [x for _, x in self._samples]
        tm, xm = sum(ts) / self.n, sum(xs) / self.n
        stt = sum((t - tm) ** 2 for t in ts)
        return sum((t - tm) * (x - xm) for t, x in zip(ts, xs)) / stt


def optimal_velocity(model: DriverModel, s: float | np.ndarray) -> float | np.ndarray:
    """v_op(s), eq. 12."""
    return model.v0 / 2.0 * (np.tanh(np.asarray(s) / model.s_c - model.alpha) + math.tanh(model.alpha))


def mean_acceleration(model: DriverModel, v: float | np.ndarray, s: float | np.ndarray) -> float | np.ndarray:
    """Deterministic part of eq. 11: beta * (v_op(s) - v)."""
    return model.beta * (optimal_velocity(model, s) - np.asarray(v))


def acceleration_std(model: DriverModel, v: float | np.ndarray, dt: float) -> float | np.ndarray:
    """Standard deviation of a_L over one step: sigma0 * sqrt(v * dt) (v clipped at 0), or with the "flat" spread
    sigma0 * sqrt(dt) ramped below SPREAD_RAMP_V (:func:`spread_variance`)."""
    return model.sigma0 * np.sqrt(spread_variance(model.spread, v) * dt)


def _upper_tail(z: float) -> float:
    """P(Z > z) for a standard normal, accurate in both tails."""
    return 0.5 * math.erfc(z / _SQRT2)


def _pdf(z: float) -> float:
    return _INV_SQRT_2PI * math.exp(-0.5 * z * z)


def interval_edges(a_min: float, a_max: float, m: int) -> list[float]:
    width = (a_max - a_min) / m
    return [a_min + i * width for i in range(m)] + [a_max]


def discretise(mean: float, std: float, a_min: float, a_max: float, m: int) -> tuple[list[float], list[float]]:
    """Interval probabilities and representative accelerations (eq. 13-14).

    Returns ``(prob, value)``, each of length ``m``; ``sum(prob) == 1`` up to rounding.
    """
    edges = interval_edges(a_min, a_max, m)
    probs: list[float] = []
    values: list[float] = []
    if std <= SIGMA_FLOOR:
        for i in range(m):
            lo, hi = edges[i], edges[i + 1]
            inside = (i == 0 and mean < hi) or (i == m - 1 and mean >= lo) or (lo <= mean < hi)
            probs.append(1.0 if inside and sum(probs) == 0.0 else 0.0)
            values.append(min(max(mean, lo), hi))
        return probs, values
    for i in range(m):
        lo, hi = edges[i], edges[i + 1]
        zl, zh = (lo - mean) / std, (hi - mean) / std
        # Tail folding: the first interval takes (-inf, hi], the last [lo, +inf).
        tl = 1.0 if i == 0 else _upper_tail(zl)
        th = 0.0 if i == m - 1 else _upper_tail(zh)
        probs.append(tl - th)
        # Truncated-normal mean on the finite interval [lo, hi].
        mass = _upper_tail(zl) - _upper_tail(zh)
        if mass > MASS_FLOOR:
            values.append(mean + std * (_pdf(zl) - _pdf(zh)) / mass)
        else:
            values.append(min(max(mean, lo), hi))
        values[-1] = min(max(values[-1], lo), hi)
    return probs, values


def branch_moments(model: DriverModel, v: float, s: float, dt: float, a: float = 0.0, dv: float = 0.0,
                   a_min: float = -math.inf, a_max: float = math.inf) -> tuple[float, float]:
    """Mean and standard deviation of the leader's next acceleration, scalar, from its speed ``v``, radar gap
    ``s``, current acceleration ``a`` and the speed of the vehicle ahead relative to it, ``dv = v_HV - v``:

    * ``paper`` (eq. 11): ``beta (v_op(s) - v)``;
    * ``fvdm``: the target ``a* = clip(beta (v_op(s) - v) + lam dv, a_min, a_max)``;
    * ``ou_fvdm``: ``a + dt / tau_r (a* - a)``, the acceleration relaxing towards the target (AR(1)), the noise
      acting on that relaxation.

    The spread is ``sigma0 sqrt(v dt)`` for every model (no diffusion at standstill), or with ``spread: flat``
    ``sigma0 sqrt(dt) min(v / SPREAD_RAMP_V, 1)``. Written with ``math`` (the C
    library) in the same order of operations as the generated C, so the reference tree and the compiled one see
    bit-identical branch probabilities.
    """
    v_op = model.v0 / 2.0 * (math.tanh(s / model.s_c - model.alpha) + math.tanh(model.alpha))
    mean = model.beta * (v_op - v)
    if model.model != "paper":
        mean = min(max(mean + model.lam * dv, a_min), a_max)
        if model.model == "ou_fvdm":
            mean = a + dt / model.tau_r * (mean - a)
    if model.spread == "sqrt_v":
        std = model.sigma0 * math.sqrt(max(v, 0.0) * dt)
    else:
        std = model.sigma0 * math.sqrt(dt) * spread_factor(model.spread, v)
    return mean, std


def gauss_hermite(m: int) -> tuple[list[float], list[float]]:
    """Standard-normal Gauss-Hermite points and weights (sum 1): E f(Z) ~ sum_i w_i f(z_i), exact for polynomials
    of degree up to 2m - 1."""
    x, w = np.polynomial.hermite.hermgauss(m)
    return [float(v) for v in x * math.sqrt(2.0)], [float(v) for v in w / math.sqrt(math.pi)]


def quadrature_branches(mean: float, std: float, a_min: float, a_max: float, m: int) -> tuple[list[float],
                                                                                                  list[float]]:
    """``gauss_hermite`` branching: the m Gauss-Hermite points of N(mean, std^2), clipped to [a_min, a_max], each
    with its weight; at standstill (std at the floor) one branch at the (clipped) mean."""
    if std <= SIGMA_FLOOR:
        centre = (m - 1) // 2
        return [1.0 if i == centre else 0.0 for i in range(m)], [min(max(mean, a_min), a_max)] * m
    z, w = gauss_hermite(m)
    return list(w), [min(max(mean + std * zi, a_min), a_max) for zi in z]


def branch_distribution(
    model: DriverModel, v: float, s: float, dt: float, a_min: float, a_max: float, a: float = 0.0, dv: float = 0.0
) -> tuple[list[float], list[float]]:
    """The branches of the leader's next acceleration from state (v, s, a, dv): probabilities and values."""
    mean, std = branch_moments(model, v, s, dt, a, dv, a_min, a_max)
    if model.branching == "gauss_hermite":
        return quadrature_branches(mean, std, a_min, a_max, model.branches)
    return discretise(mean, std, a_min, a_max, model.intervals)


def sample_acceleration(
    model: DriverModel, v: float, s: float, dt: float, rng: np.random.Generator
) -> float:
    """One draw of eq. 11 (continuous, not discretised): what a simulated human leader does."""
    dw = rng.normal(0.0, math.sqrt(dt))
    return float(mean_acceleration(model, v, s)) + model.sigma0 * spread_factor(model.spread, v) * dw


def one_step_loglik(
    model: DriverModel, v: Sequence[float], s: Sequence[float], a_next: Sequence[float], dt: float
) -> np.ndarray:
    """Log-density of observed next-step accelerations under N(mean, sigma0^2 * v * dt) (with the "flat"
    spread, sigma0^2 * dt * :func:`spread_variance`)."""
    v = np.asarray(v, dtype=float)
    mu = mean_acceleration(model, v, np.asarray(s, dtype=float))
    var = model.sigma0**2 * np.maximum(spread_variance(model.spread, v), 1e-6) * dt
    r = np.asarray(a_next, dtype=float) - mu
    return -0.5 * (np.log(2.0 * np.pi * var) + r * r / var)
