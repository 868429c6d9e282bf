"""The safety layer between the optimiser and the actuator (issue 13): certify a command, or replace it.

Every control step, for every controller, the candidate command ``u`` passes :meth:`SafetyLayer.filter` before it
is sent. The layer accepts ``u`` only if it can *certify* it: with the predecessor braking at its worst case
``b_max`` from the sample instant until it stops, and the follower holding ``u`` for one control period and then
commanding its emergency deceleration, the gap stays >= ``d0`` for all time. Otherwise it returns the largest
command it can certify, down to the vehicle's emergency capacity ``a_emergency`` (below the comfort bound
``a_min``: only this layer may brake that hard). docs/safety.md gives the argument; in short:

*Follower model* (Definition 1 and ``hil_sim.vehicles``): a first-order actuator lag ``a' = (c - a) / tau_a`` on
the command ``c``, zero-order hold over ``dt``, speed never below 0. From the sample instant the actuator holds
the previous command ``u_prev`` until the new one takes effect, at most ``age + latency`` later (sample age,
computation, CAN); then ``u`` for ``dt``; then the emergency response ``c_r`` until the car stops. Any latency
between 0 and the bound is covered: the model commands ``max(u_prev, u)`` during the dead time, which bounds
every real command sequence from above, and the follower's travel grows with its commands (the lag filter and
the standstill are both monotone). Each phase is solved in closed form (the stop time inside a phase by a
safeguarded Newton iteration).

*Worst case*: a predecessor that can decelerate at most ``b`` (``b_max``, or more if it reports more over V2V) and
never reverses is, at every instant, at least as far ahead as one braking at ``b`` from now to a stop
(comparison of speeds). The follower's commanded trajectory does not depend on the predecessor, so that
predecessor gives the smallest gap at every instant.

*Where the gap is smallest*: while the follower decelerates no harder than ``b`` (the model clips every
acceleration it credits at ``-b``, which only over-estimates how far the follower goes), the gap is concave while
the predecessor moves (gap'' = -b - a_f <= 0) and non-increasing once it stands (gap' = -v_f). So its minimum over
all time is the smaller of the gap now and the gap once both stand still: ``gap + v_p^2 / (2 b) - D_f``, with
``D_f`` the follower's whole travel. That is one closed-form evaluation per candidate; the largest certified
command is found by an Illinois (regula falsi) iteration, since ``D_f`` increases with the command.

*Comfort opening*: a discrete-time control barrier function ``h(x+) >= (1 - rate) h(x)`` on the certified slack
minus a ``margin``, with the predecessor predicted over one period by its broadcast acceleration. Where the
steady gap is too small for the speed (the desired 15 m above :meth:`SafetyLayer.opening_speed`), ``h < 0`` and
the condition asks for ``h`` to recover by ``recovery_rate * |h|`` per step: the command is capped, never below
``a_min``, and the gap opens smoothly before the certified bound is reached. In steady following with ``h >= 0``
the condition holds with equality and the layer never intervenes.

*Quantised readings* (``sensor_step``, set by the node): readings taken at the unfavourable end of their
quantisation interval can be one step worse at the next call than at this one. While the follower moves, the layer
keeps that loss (the cushion) above the bound, so that the next call still certifies ``a_emergency``; at rest, with
a command that cannot launch the car, the readings cannot get worse and no cushion is kept.

``python -m sdhl_runtime.safety [--bench]`` prints the speeds above which a gap is not certified / is opened (and
the per-call cost).

The module imports nothing but the standard library and the configuration (no numpy, no casadi): the hot path is
a handful of ``math.exp`` calls per evaluation.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from enum import Enum
from typing import Callable, NamedTuple, Sequence

from .config import SdhlConfig, finite_number, non_negative_number, positive_number
from .errors import ConfigError

_exp = math.exp
_log = math.log
_isfinite = math.isfinite

# Newton/bisection on a stop time: far below anything a 0.1 s step resolves. The travel's error is second order
# in the stop time's (its derivative there is the speed, 0), so it is ~1e-20 m.
_TIME_TOL = 1e-12
_MAX_ITER = 60
# m/s: a speed reading above this (360 km/h) is not a measurement; the layer treats it as unusable input.
SPEED_MAX = 100.0


class Reason(str, Enum):
    """Why :meth:`SafetyLayer.filter` returned what it did (the first binding rule)."""

    NONE = "none"  # the candidate is certified and left unchanged
    BOUNDS = "bounds"  # the candidate was outside [a_min, a_max] or not a number, and was clipped/replaced
    OPENING = "opening"  # the comfort barrier capped it (gap opening, within the comfort bounds)
    EMERGENCY = "emergency"  # the largest certified command is below the comfort one (may be < a_min)
    MATCH = "match"  # the predecessor brakes harder than a_min while the follower closes: braking matched
    UNSAFE = "unsafe"  # no command can be certified (state already unsafe): a_emergency, best effort
    INVALID_INPUT = "invalid_input"  # gap / speed / age not usable: a_emergency (see ``bad_input``)


class SafetyDecision(NamedTuple):
    """The result of one :meth:`SafetyLayer.filter` call."""

    u: float  # the command to send, always in [a_emergency, a_max]
    intervened: bool  # u differs from the candidate
    reason: Reason
    certified: bool  # u is certified (the guarantee of docs/safety.md holds for it)
    slack: float  # m: smallest predicted gap minus d0 for u (worst case); nan for invalid input
    barrier: float  # m: the comfort barrier h(x) (slack of repeating u_prev, minus the margin); nan if invalid
    u_desired: float  # the candidate as given
    bad_input: str  # name of the first unusable or substituted input, "" if none


@dataclass(frozen=True)
class SafetyParams:
    """Parameters of the safety layer (SI units). :meth:`from_config` takes dt, tau_a and the bounds from the config.

    ``latency`` bounds the dead time from the sample instant of fresh inputs to the new command acting on the
    actuator: computation (tens of microseconds), CAN transmission and arbitration (under 1 ms at 500 kbit/s) and
    one 10 ms cycle of the actuator ECU, rounded up to 20 ms. Any dead time from 0 to it is covered. A sample
    older than that is passed as ``age`` to :meth:`SafetyLayer.filter`.
    """

    b_max: float = 9.0  # m/s^2: the predecessor's worst-case deceleration (about 0.9 g)
    d0: float = 2.0  # m: standstill gap that must never be undercut
    a_emergency: float = -9.0  # m/s^2: the follower's emergency braking capacity (only this layer commands it)
    latency: float = 0.02  # s: bound on the dead time from sampling to the command taking effect (see above)
    a_min: float = -5.0  # m/s^2: comfort bounds of normal control (the paper's)
    a_max: float = 3.0
    dt: float = 0.1  # s: control period, the command is held for it
    tau_a: float = 0.4  # s: first-order actuator lag of Definition 1
    margin: float = 1.0  # m: the comfort regime keeps the certified slack above this
    rate: float = 0.5  # -, discrete-time CBF rate per step while h >= 0: h(x+) >= (1 - rate) h(x)
    recovery_rate: float = 0.1  # -, the same while h < 0 (inside the margin): h recovers by this share per step
    u_tol: float = 1e-3  # m/s^2: resolution of the largest certified command
    gap_tol: float = 1e-6  # m: an intervention aims this far above d0, so rounding cannot undo the next step's check
    # Resolution of the readings the caller feeds (gap m, speeds m/s, acceleration m/s^2), each taken at its
    # unfavourable end. The next step's readings can then be up to one step worse than this step's in each, so an
    # intervention aims the slack this loss can cost above d0 (recursive feasibility under quantisation,
    # docs/safety.md). 0: exact inputs (the layer on its own); the node sets the DBC's 0.01.
    sensor_step: float = 0.0
    # Identified lag (docs/safety.md, "A plant slower than the model"): the node raises the lag the layer assumes
    # to what the actuator monitor identifies, never below tau_a and never above tau_max.
    tau_max: float = 1.5  # s: the largest lag the layer accepts from an identification (a slower one: capped, said)
    lag_hysteresis: float = 0.05  # s: an identified lag counts only this far above the assumed one
    lag_persistence: int = 1  # consecutive excited estimates above assumed + hysteresis before the lag is raised
    # Before any excited step has shown the actuator's lag (docs/safety.md, "Before the lag is seen"), a predecessor
    # braking harder than a_min is met with this lag: the command is the smaller of the two certificates'. None:
    # twice tau_a, at most tau_max (the hard grid's 0.8 s actuator behind a 0.4 s model).
    unverified_lag: float | None = None
    # A predecessor braking harder than a_min (beyond what normal control can follow) while the follower is not
    # slower than it is matched: the command is at most its deceleration (down to a_emergency), so the gap the
    # follower has is kept instead of spent down to d0 (docs/safety.md, "Braking with the predecessor").
    match: bool = True
    # A V2V hard brake is matched only as far as the ego's own radar confirms it: the predecessor's mean
    # acceleration over the last period (ego speed + range rate) plus this tolerance, which covers the readings'
    # step and the lag of an actuator within one period. A forged or faulty V2V brake from a car the radar sees
    # cruising is then not followed (docs/safety.md, "What it trusts").
    match_tolerance: float = 1.0

    def __post_init__(self) -> None:
        positive_number("safety.b_max", self.b_max)
        non_negative_number("safety.d0", self.d0)
        non_negative_number("safety.latency", self.latency)
        positive_number("safety.dt", self.dt)
        positive_number("safety.tau_a", self.tau_a)
        non_negative_number("safety.margin", self.margin)
        positive_number("safety.u_tol", self.u_tol)
        non_negative_number("safety.gap_tol", self.gap_tol)
        non_negative_number("safety.sensor_step", self.sensor_step)
        if positive_number("safety.tau_max", self.tau_max) < self.tau_a:
            raise ConfigError("safety.tau_max", f"must be >= tau_a = {self.tau_a}, got {self.tau_max}")
        non_negative_number("safety.lag_hysteresis", self.lag_hysteresis)
        non_negative_number("safety.match_tolerance", self.match_tolerance)
        if not isinstance(self.match, bool):
            raise ConfigError("safety.match", f"must be true or false, got {self.match!r}")
        if self.unverified_lag is None:
            object.__setattr__(self, "unverified_lag", min(2.0 * self.tau_a, self.tau_max))
        elif not self.tau_a <= positive_number("safety.unverified_lag", self.unverified_lag) <= self.tau_max:
            raise ConfigError("safety.unverified_lag", f"must be in [tau_a, tau_max] = [{self.tau_a}, {self.tau_max}], "
                                                       f"got {self.unverified_lag}")
        if isinstance(self.lag_persistence, bool) or not isinstance(self.lag_persistence, int) \
                or self.lag_persistence < 1:
            raise ConfigError("safety.lag_persistence", f"must be an integer >= 1, got {self.lag_persistence!r}")
        a_e = finite_number("safety.a_emergency", self.a_emergency)
        a_min = finite_number("safety.a_min", self.a_min)
        a_max = finite_number("safety.a_max", self.a_max)
        if not a_min < 0.0 < a_max:
            raise ConfigError("safety.a_min", f"need a_min < 0 < a_max, got [{a_min}, {a_max}]")
        if a_e > a_min:
            raise ConfigError("safety.a_emergency", f"must be <= a_min = {a_min} (the emergency capacity is the "
                                                    f"largest braking), got {a_e}")
        for name in ("rate", "recovery_rate"):
            rate = finite_number(f"safety.{name}", getattr(self, name))
            if not 0.0 < rate <= 1.0:
                raise ConfigError(f"safety.{name}", f"must be in (0, 1], got {rate}")

    @classmethod
    def from_config(cls, config: SdhlConfig | None = None, **overrides: float) -> "SafetyParams":
        """dt, tau_a and the comfort bounds of ``config.vehicle``; the rest default or from ``overrides``."""
        v = (config or SdhlConfig()).vehicle
        values: dict[str, float] = {"dt": v.dt, "tau_a": v.tau_a, "a_min": v.a_min, "a_max": v.a_max}
        values.update(overrides)
        return cls(**values)


class LagTracker:
    """The actuator lag the safety layer can defend, from the actuator monitor's estimates (docs/safety.md).

    Starts at the model's ``tau_a``. An estimate counts only when the monitor has enough excitation (it returns
    one). The assumed lag is raised when ``lag_persistence`` consecutive estimates exceed it by more than
    ``lag_hysteresis``, to the smallest of those estimates plus the hysteresis, capped at ``tau_max``
    (``capped`` says it was). It is never lowered during a run: a plant that was slow once (a worn or cold
    actuator, a trailer) is assumed slow until the node restarts, and a lag that is not observed is not assumed.
    ``verified`` is set by the first estimate of any value: until then the node meets a hard brake of the
    predecessor with ``params.unverified_lag`` as well.
    """

    __slots__ = ("params", "tau", "capped", "verified", "raises", "_above")

    def __init__(self, params: SafetyParams) -> None:
        self.params = params
        self.tau = params.tau_a
        self.capped = False
        self.verified = False
        self.raises = 0
        self._above: list[float] = []

    def update(self, estimate: float | None) -> float:
        """Feed one estimate (``None``: no excitation, ignored; ``inf``: slower than any finite lag, capped); returns
        the lag to assume."""
        p = self.params
        if estimate is None or estimate != estimate:
            return self.tau
        self.verified = True
        if estimate <= self.tau + p.lag_hysteresis:
            self._above.clear()
            return self.tau
        self._above.append(estimate)
        if len(self._above) >= p.lag_persistence:
            target = min(self._above) + p.lag_hysteresis
            self._above.clear()
            self.capped = self.capped or target > p.tau_max
            self.tau = min(target, p.tau_max)
            self.raises += 1
        return self.tau


# -- the follower's closed-form response ----------------------------------------------------------------------


def _free(v: float, a: float, u: float, h: float, tau: float) -> tuple[float, float, float]:
    """Travel, speed, acceleration after ``h`` under x'' = a, a' = (u - a)/tau (no standstill)."""
    e = _exp(-h / tau)
    d = a - u
    ome = 1.0 - e
    return v * h + 0.5 * u * h * h + d * tau * (h - tau * ome), v + u * h + d * tau * ome, u + d * e


def _at_rest(a: float, u: float, h: float, tau: float) -> tuple[float, float, float]:
    """``h`` s from standstill with the actuator at ``a <= 0``: the car moves once the actuator pushes forward."""
    if u <= 0.0:
        return 0.0, 0.0, u + (a - u) * _exp(-h / tau)
    t_launch = tau * _log((u - a) / u) if a < 0.0 else 0.0
    if t_launch >= h:
        return 0.0, 0.0, u + (a - u) * _exp(-h / tau)
    # From a = 0 towards u > 0 the speed only grows: no second stop within the phase.
    return _free(0.0, 0.0, u, h - t_launch, tau)


def _stop_time(v: float, a: float, u: float, t_hi: float, tau: float) -> float:
    """The unique t in (0, t_hi] where the speed reaches 0 (v(0) >= 0 > v(t_hi), v monotone past its peak).

    Safeguarded Newton: v(t) = v + u t + (a - u) tau (1 - e^{-t/tau}), v'(t) = u + (a - u) e^{-t/tau}.
    """
    lo, hi = 0.0, t_hi
    t = t_hi
    d = a - u
    for _ in range(_MAX_ITER):
        e = _exp(-t / tau)
        vt = v + u * t + d * tau * (1.0 - e)
        if vt >= 0.0:
            lo = t
        else:
            hi = t
        at = u + d * e
        tn = t - vt / at if at < 0.0 else -1.0
        if not lo < tn < hi:
            tn = 0.5 * (lo + hi)
        if abs(tn - t) <= _TIME_TOL or hi - lo <= _TIME_TOL:
            return tn
        t = tn
    return hi  # not reached in practice; the later stop over-estimates the travel


def _phase(v: float, a: float, u: float, h: float, tau: float) -> tuple[float, float, float]:
    """Exact travel, speed and actuator acceleration after holding ``u`` for ``h`` s, stopping at v = 0.

    Same semantics as ``hil_sim.vehicles.advance_lag`` (a car at rest stays until its actuator pushes forward; the
    actuator keeps evolving meanwhile), written without it: the runtime does not import the simulator.
    """
    if h <= 0.0:
        return 0.0, v, a
    if v <= 0.0 and a <= 0.0:
        return _at_rest(a, u, h, tau)
    dx, v1, a1 = _free(v, a, u, h, tau)
    t_hi = -1.0
    if v1 < 0.0:
        t_hi = h
    elif a < 0.0 < u:
        # The speed falls until the acceleration crosses 0 at t_min, then rises: it may dip below 0 in between.
        t_min = tau * _log((u - a) / u)
        if t_min < h and v + u * t_min + (a - u) * tau * (1.0 - _exp(-t_min / tau)) < 0.0:
            t_hi = t_min
    if t_hi < 0.0:
        return (dx if dx > 0.0 else 0.0), v1, a1
    t_stop = _stop_time(v, a, u, t_hi, tau)
    dxs, _, a_stop = _free(v, a, u, t_stop, tau)
    dx2, v2, a2 = _at_rest(a_stop if a_stop < 0.0 else 0.0, u, h - t_stop, tau)
    return (dxs if dxs > 0.0 else 0.0) + dx2, v2, a2


def _stop_distance(v: float, a: float, c: float, tau: float) -> float:
    """Travel until standstill under the constant command ``c < 0`` through the lag, from speed v >= 0, accel a.

    The stop time s solves v + c s + K (1 - e^{-s/tau}) = 0 with K = (a - c) tau. Newton from
    s0 = max(0, (v + K) / -c) (the root of the asymptote) converges monotonically: from the right when K > 0 (speed
    concave), from the left when K < 0 (convex). The acceleration at every iterate is < 0, so no division by 0.
    """
    if v <= 0.0 and a <= 0.0:
        return 0.0
    k = (a - c) * tau
    s = (v + k) / -c
    if s < 0.0:
        s = 0.0
    for _ in range(_MAX_ITER):
        e = _exp(-s / tau)
        ds = (v + c * s + k * (1.0 - e)) / (c + (a - c) * e)
        s -= ds
        if abs(ds) <= _TIME_TOL * (1.0 + s):
            break
    return v * s + 0.5 * c * s * s + k * (s - tau * (1.0 - _exp(-s / tau)))


def follower_travel(v: float, a: float, u1: float, t1: float, u2: float, t2: float, c: float, tau: float) -> float:
    """The follower's whole travel until it stands: ``u1`` for ``t1``, ``u2`` for ``t2``, then ``c < 0``."""
    dx1, v1, a1 = _phase(v, a, u1, t1, tau)
    dx2, v2, a2 = _phase(v1, a1, u2, t2, tau)
    return dx1 + dx2 + _stop_distance(v2, a2, c, tau)


def _largest(f: Callable[[float], float], lo: float, f_lo: float, hi: float, f_hi: float,
             u_tol: float, f_tol: float) -> tuple[float, float]:
    """Largest u in [lo, hi] with f(u) >= 0 for a non-increasing f, f(lo) >= 0 > f(hi); returns a u with f(u) >= 0.

    Illinois regula falsi: f is close to affine in u at speed (the state after one period is affine in the command),
    so it converges in a few evaluations; the halving of the stale end keeps the bracket shrinking from both sides.
    Stops when the bracket is narrower than ``u_tol`` or f(lo) <= ``f_tol`` (within f_tol metres of the bound).
    Returns ``(lo, f(lo))``.
    """
    side = 0
    for _ in range(_MAX_ITER):
        if hi - lo <= u_tol or f_lo <= f_tol:
            break
        u = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
        # keep the trial strictly inside, at least a tolerance away from the ends, so the bracket always shrinks
        m = 0.25 * u_tol
        if not lo + m < u < hi - m:
            u = 0.5 * (lo + hi)
        fu = f(u)
        if fu >= 0.0:
            lo, f_lo = u, fu
            if side == 1:
                f_hi *= 0.5
            side = 1
        else:
            hi, f_hi = u, fu
            if side == -1:
                f_lo *= 0.5
            side = -1
    return lo, f_lo


def _num(x: object) -> float:
    """``x`` as a float, NaN for anything that is not a real number (never raises)."""
    if type(x) is float:
        return x  # type: ignore[return-value]
    if isinstance(x, bool):
        return math.nan
    try:
        return float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        return math.nan


class SafetyLayer:
    """Certify or replace the optimiser's command; see the module docstring and docs/safety.md.

    The node calls :meth:`filter` once per step with what it has: the candidate command, the ego's radar gap,
    speed and acceleration, the predecessor's speed (V2V, or ego speed + radar range rate) and broadcast
    acceleration, and the command it sent last step.
    """

    __slots__ = ("params", "_c_resp", "_dt", "_tau", "_dead", "_b_max")

    def __init__(self, params: SafetyParams | None = None) -> None:
        self.params = params or SafetyParams()
        p = self.params
        self._dt = p.dt
        self._tau = p.tau_a
        self._dead = p.latency
        self._b_max = p.b_max
        self._c_resp = max(p.a_emergency, -p.b_max)

    @property
    def tau_a(self) -> float:
        """The actuator lag the layer assumes now: ``params.tau_a`` unless :meth:`assume_lag` raised it."""
        return self._tau

    def assume_lag(self, tau: float) -> float:
        """Assume the actuator lag ``tau`` from now on, clamped to ``[params.tau_a, params.tau_max]``; returns the lag
        assumed. A non-number leaves it unchanged. Only a lag at least the model's is accepted: a faster actuator
        than the model is covered by the model's (the travel grows with the lag while braking)."""
        try:
            t = float(tau)
        except (TypeError, ValueError):
            return self._tau
        if _isfinite(t):
            p = self.params
            self._tau = min(max(t, p.tau_a), p.tau_max)
        return self._tau

    # -- the certified slack ----------------------------------------------------------------------------------

    def slack(self, u: float, gap: float, v: float, a: float, v_pred: float, u_prev: float | None = None,
              b: float | None = None, age: float = 0.0) -> float:
        """Smallest gap minus ``d0`` over all time (worst-case predecessor) if ``u`` is held for one period.

        ``u`` is certified iff ``slack >= 0``. Inputs as for :meth:`filter` (finite).
        """
        p = self.params
        b = self._b_max if b is None else b
        u_prev = p.a_max if u_prev is None else u_prev
        lo = -b
        u = max(u, lo)
        travel = follower_travel(max(v, 0.0), max(a, lo), max(u_prev, u), self._dead + age, u, self._dt,
                                 max(p.a_emergency, lo), self._tau)
        vp = max(v_pred, 0.0)
        end = gap + vp * vp / (2.0 * b) - travel - p.d0
        return min(end, gap - p.d0)

    def safe_gap(self, v: float, v_pred: float | None = None, a: float = 0.0, u: float = 0.0,
                 u_prev: float = 0.0) -> float:
        """The smallest gap at which ``u`` is certified (steady following by default: v_pred = v, a = u = 0)."""
        p = self.params
        vp = v if v_pred is None else v_pred
        lo = -p.b_max
        u = max(u, lo)
        travel = follower_travel(max(v, 0.0), max(a, lo), max(u_prev, u), self._dead, u, self._dt,
                                 self._c_resp, self._tau)
        return max(p.d0, p.d0 + travel - max(vp, 0.0) ** 2 / (2.0 * p.b_max))

    def required_gap(self, v: float) -> float:
        """The steady gap the comfort regime keeps at speed ``v``: :meth:`safe_gap` plus the margin."""
        return self.safe_gap(v) + self.params.margin

    def critical_speed(self, gap: float, v_max: float = 100.0) -> float:
        """The speed above which steady following at ``gap`` is not certified (bisection; safe_gap grows with v)."""
        return self._speed_limit(self.safe_gap, gap, v_max)

    def opening_speed(self, gap: float, v_max: float = 100.0) -> float:
        """The speed above which the comfort regime opens a steady ``gap`` (:meth:`required_gap` exceeds it)."""
        return self._speed_limit(self.required_gap, gap, v_max)

    @staticmethod
    def _speed_limit(required: Callable[[float], float], gap: float, v_max: float) -> float:
        if required(0.0) > gap:
            return 0.0
        if required(v_max) <= gap:
            return v_max
        lo, hi = 0.0, v_max
        while hi - lo > 1e-9:
            mid = 0.5 * (lo + hi)
            if required(mid) <= gap:
                lo = mid
            else:
                hi = mid
        return lo

    # -- the filter -------------------------------------------------------------------------------------------

    def filter(self, u_desired: float, gap: float, v: float, a: float, v_pred: float, a_pred: float = math.nan,
               u_prev: float | None = None, age: float = 0.0, v_pred_age: float = 0.0,
               tau: float | None = None, braking: float | None = None) -> SafetyDecision:
        """Certify ``u_desired`` or return the largest certified command (see the module docstring).

        ``gap``: radar gap to the predecessor (m, bumper to bumper); ``v``, ``a``: ego speed and acceleration;
        ``v_pred``: predecessor speed; ``a_pred``: its broadcast acceleration (NaN when unknown: it only shapes the
        comfort regime and, if below ``-b_max``, raises the assumed worst case); ``u_prev``: an upper bound on the
        command the actuator holds from the sample instant until this one takes effect (the last command sent;
        None: ``a_max``); ``age``: how old the sample of gap, v, a is (s), added to the latency; ``v_pred_age``:
        how much older ``v_pred`` is than that sample (the predecessor may have braked at ``b_max`` meanwhile);
        ``tau``: the actuator lag for this call only (None: the assumed one, :attr:`tau_a`), at least the model's;
        ``braking``: the predecessor's measured acceleration for the match rule (``params.match``; None: ``a_pred``,
        NaN or infinite: unknown): below ``a_min``, while the follower is not slower than the predecessor, the
        command is at most ``max(braking, a_emergency)`` (reason ``MATCH``; certified, since a smaller command is).

        Never raises. An unusable gap (NaN, inf, < 0), speed (NaN, > ``SPEED_MAX``) or age gives ``a_emergency``
        with reason ``INVALID_INPUT``; a missing ``a`` or ``u_prev`` is replaced by ``a_max`` (conservative), a
        non-numeric candidate by ``a_min``; both are named in ``bad_input``.
        """
        p = self.params
        a_min, a_max, a_e = p.a_min, p.a_max, p.a_emergency
        u_des = _num(u_desired)
        gap = _num(gap)
        v = _num(v)
        v_pred = _num(v_pred)
        age = _num(age)
        v_pred_age = _num(v_pred_age)
        bad = ""
        if not (gap >= 0.0 and gap < math.inf):
            bad = "gap"
        elif not v <= SPEED_MAX:  # also NaN
            bad = "v"
        elif not v_pred <= SPEED_MAX:
            bad = "v_pred"
        elif not (age >= 0.0 and age < math.inf):
            bad = "age"
        elif not (v_pred_age >= 0.0 and v_pred_age < math.inf):
            bad = "v_pred_age"
        if bad:
            return SafetyDecision(a_e, a_e != u_des, Reason.INVALID_INPUT, False, math.nan, math.nan, u_des, bad)
        a = _num(a)
        if not _isfinite(a):
            a, bad = a_max, "a"
        # u_prev: the emergency layer needs an upper bound (a_max if unknown); the comfort regime, a heuristic,
        # takes its best estimate (the measured acceleration), since a_max there would make the barrier at the
        # current state look worse than it is and the condition h(x+) >= (1 - rate) h(x) laxer
        up = a_max if u_prev is None else _num(u_prev)
        if not _isfinite(up):
            up, bad = a_max, bad or "u_prev"
            up_nom = a
        else:
            up_nom = a if u_prev is None else up
        if up > a_max:
            up = a_max  # the actuator cannot hold more
        if up_nom > a_max:
            up_nom = a_max
        a_p = _num(a_pred)
        b = self._b_max
        if _isfinite(a_p):
            if -a_p > b:
                b = -a_p  # V2V says it already brakes harder than assumed: take that as the worst case
            elif a_p > self._b_max:
                a_p = self._b_max  # only the comfort regime's nominal prediction uses it; bound a spoofed value
        else:
            a_p = 0.0
        if v < 0.0:
            v = 0.0
        vp = v_pred - b * v_pred_age
        if vp < 0.0:
            vp = 0.0

        lo = -b  # accelerations below -b are not credited (the concavity argument of the docstring)
        c = a_e if a_e > lo else lo
        if a < lo:
            a = lo
        if up < lo:
            up = lo
        if up_nom < lo:
            up_nom = lo
        dt = self._dt
        tau = self._tau if tau is None or not tau > self._tau else min(float(tau), p.tau_max)
        dead = self._dead + age
        gap_ok = gap >= p.d0
        base = gap + vp * vp / (2.0 * b) - p.d0  # slack(u) = base - travel(u)

        # The candidate within the comfort bounds.
        reason = Reason.NONE
        if u_des >= a_min and u_des <= a_max:
            u = u_des
        else:
            reason = Reason.BOUNDS
            if u_des > a_max:
                u = a_max
            elif u_des < a_min:
                u = a_min
            else:
                u, bad = a_min, bad or "u_desired"

        # Comfort regime: discrete-time CBF h(x+) >= (1 - rate) h(x) with the nominal predecessor over one period;
        # h(x) is the slack of holding u_prev for the next period, minus the margin.
        h = base - p.margin - follower_travel(v, a, up_nom, dead, up_nom, dt, c, tau)
        vp1 = vp + a_p * dt
        if vp1 >= 0.0:
            dxp = (vp + 0.5 * a_p * dt) * dt
        else:
            dxp, vp1 = vp * vp / (-2.0 * a_p), 0.0
        rate = p.rate if h >= 0.0 else p.recovery_rate
        base1 = gap + dxp + vp1 * vp1 / (2.0 * b) - p.d0 - p.margin - (1.0 - rate) * h
        two_dt = 2.0 * dt

        def cbf(w: float) -> float:
            w = w if w > lo else lo
            return base1 - follower_travel(v, a, up_nom if up_nom > w else w, dead, w, two_dt, c, tau)

        f_u = cbf(u)
        if f_u < 0.0:
            f_min = cbf(a_min) if u > a_min else f_u
            if f_min < 0.0:
                u_c = a_min
            else:
                u_c = _largest(cbf, a_min, f_min, u, f_u, p.u_tol, 1e-4)[0]
            if u_c < u:
                u, reason = u_c, Reason.OPENING

        # Emergency layer: certify u, else the largest certified command in [a_emergency, u].
        def slack(w: float) -> float:
            w = w if w > lo else lo
            return base - follower_travel(v, a, up if up > w else w, dead, w, dt, c, tau)

        s_u = slack(u)
        # Recursive feasibility under quantised readings: the next step's readings (each at its unfavourable end)
        # may be up to one step worse than this step's in each of gap, v, a and v_pred, so a command is kept that far
        # above the bound (``cushion``) while the follower moves. At rest, with a command that cannot launch the car,
        # the next readings cannot be worse: the gap and the predecessor's speed can only grow, and rounding is
        # monotone. gap_tol is for the arithmetic.
        cushion = p.gap_tol
        q = p.sensor_step
        if q > 0.0:
            # the gap q shorter, the predecessor 2q slower (ego speed + range rate), the ego q faster with q more
            # acceleration. The travel's sensitivity to the last two is taken where the next check sees it: at the
            # modelled state one period on, under the candidate (the upper end of any search below, where the
            # travel is most sensitive), with the next check's response (the candidate through the dead time, then
            # a_emergency for a period, then c)
            w = u if u > lo else lo
            w_dead = up if up > w else w
            _, v1, a1 = _phase(v, a, w_dead, dead if dead < dt else dt, tau)
            _, v1, a1 = _phase(v1, a1, w, dt - dead if dead < dt else 0.0, tau)
            a1q = a1 + q if a1 + q < a_max else a_max
            e = a_e if a_e > lo else lo
            cushion += q + 2.0 * q * vp / b + (follower_travel(v1 + q, a1q, w, dead, e, dt, c, tau)
                                               - follower_travel(v1, a1, w, dead, e, dt, c, tau))
        keep = cushion if (q > 0.0 and not (v <= q and u <= 0.0)) else 0.0
        if not (gap_ok and s_u >= keep):
            s_e = slack(a_e)
            if not (gap_ok and s_e >= 0.0):
                return SafetyDecision(a_e, a_e != u_des, Reason.UNSAFE, False, min(s_e, gap - p.d0), h, u_des, bad)
            reason = Reason.EMERGENCY
            # Aim the cushion above the bound, so that the next step's check still certifies a_emergency.
            if s_e <= cushion:
                u, s_u = a_e, s_e
            else:
                u, s_u = _largest(lambda w: slack(w) - cushion, a_e, s_e - cushion, u, s_u - cushion, p.u_tol, 1e-4)
                s_u += cushion
        if p.match:
            m = _num(a_pred if braking is None else braking)
            if math.isfinite(m) and m < a_min and v > 0.0 and v >= vp:  # an infinite reading is no reading
                m = m if m > a_e else a_e
                if m < u:
                    u, reason, s_u = m, Reason.MATCH, slack(m)
        return SafetyDecision(u, u != u_des, reason, True, min(s_u, gap - p.d0), h, u_des, bad)


# -- python -m sdhl_runtime.safety ---------------------------------------------------------------------------------


def report(layer: SafetyLayer | None = None, gap: float | None = None,
           speeds: Sequence[float] = (10.0, 17.0, 20.0, 25.0, 28.0, 30.0, 35.0)) -> dict[str, object]:
    """The speeds above which a steady ``gap`` (default: the configured desired gap) is not certified / is opened."""
    layer = layer or SafetyLayer(SafetyParams.from_config())
    gap = SdhlConfig().vehicle.desired_gap if gap is None else gap
    p = layer.params
    return {
        "gap": gap,
        "critical_speed": layer.critical_speed(gap),
        "opening_speed": layer.opening_speed(gap),
        "params": {k: getattr(p, k) for k in p.__dataclass_fields__},
        "safe_gap": {f"{s:g}": layer.safe_gap(s) for s in speeds},
        "required_gap": {f"{s:g}": layer.required_gap(s) for s in speeds},
    }


# (label, filter arguments): one per regime, and the states a node meets most (steady following)
BENCH_CASES: tuple[tuple[str, tuple[float, ...]], ...] = (
    ("steady 17 m/s at 15 m (no intervention)", (0.0, 15.0, 17.0, 0.0, 17.0, 0.0, 0.0)),
    ("steady 30 m/s at 18.5 m (opening)", (0.5, 18.5, 30.0, 0.0, 30.0, 0.0, 0.0)),
    ("30 m/s at 15 m (emergency)", (0.0, 15.0, 30.0, 0.0, 30.0, 0.0, 0.0)),
    ("2 m/s, 2.7 m behind a standing car (emergency, stop inside the period)", (0.5, 2.7, 2.0, 0.0, 0.0, 0.0, 0.0)),
    ("20 m/s, 10 m behind a car at 10 m/s (unsafe)", (0.0, 10.0, 20.0, 0.0, 10.0, 0.0, 0.0)),
)


def benchmark(layer: SafetyLayer | None = None, repeat: int = 15, number: int = 2000) -> dict[str, dict[str, float]]:
    """Per-call cost of :meth:`SafetyLayer.filter` (microseconds): median and max over ``repeat`` batches."""
    import time

    layer = layer or SafetyLayer(SafetyParams.from_config())
    out: dict[str, dict[str, float]] = {}
    for label, args in BENCH_CASES:
        f = layer.filter
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter_ns()
            for _ in range(number):
                f(*args)
            times.append((time.perf_counter_ns() - t0) / number / 1e3)
        times.sort()
        d = f(*args)
        out[label] = {"median_us": times[len(times) // 2], "max_us": times[-1], "reason": d.reason.value}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sdhl_runtime.safety", description=report.__doc__)
    parser.add_argument("--gap", type=float, default=None, help="steady gap (m); default: the desired gap")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--bench", action="store_true", help="also time SafetyLayer.filter (a few seconds)")
    args = parser.parse_args(argv)
    r = report(gap=args.gap)
    if args.bench:
        r["benchmark_us"] = benchmark()
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    p = r["params"]
    print(f"defaults: b_max = {p['b_max']} m/s^2, a_emergency = {p['a_emergency']} m/s^2, d0 = {p['d0']} m, "
          f"tau_a = {p['tau_a']} s, dt = {p['dt']} s, latency = {p['latency']} s, margin = {p['margin']} m")
    print(f"a steady {r['gap']:g} m gap is not certified above {r['critical_speed']:.2f} m/s "
          f"({3.6 * r['critical_speed']:.1f} km/h)")
    print(f"the comfort regime opens it above {r['opening_speed']:.2f} m/s ({3.6 * r['opening_speed']:.1f} km/h)")
    print("speed (m/s)   certified minimum gap (m)   comfort target gap (m)")
    for s, g in r["safe_gap"].items():
        print(f"{s:>11}   {g:>25.2f}   {r['required_gap'][s]:>22.2f}")
    if args.bench:
        print("SafetyLayer.filter, per call: median (max of 15 batches of 2000)")
        for label, b in r["benchmark_us"].items():
            print(f"  {b['median_us']:6.1f} us ({b['max_us']:6.1f})  {label} -> {b['reason']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
