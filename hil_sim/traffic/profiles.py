"""Speed profiles of the background HV (vehicle 0, the human-driven car in front of the platoon leader).

Every profile is a speed trace with piecewise-constant acceleration, so speed is piecewise linear and the
travelled distance piecewise quadratic; :class:`PiecewiseAccelProfile` evaluates all three in closed form at
any time, and :meth:`PiecewiseAccelProfile.sample` gives them on the simulator's grid ``t_n = n * dt`` without
integration error, whether or not the profile's corners fall on the grid.

The paper's test grid (Table 1), as built here:

* Case 1, :class:`OscillationProfile` -- cruise at 17 m/s for ``settle`` seconds (default 10 s, so the platoon
  starts in equilibrium), then accelerate at ``+A`` up to ``17 + R``, decelerate at ``-A`` down to ``17 - R``,
  accelerate again, and so on: a triangle wave in speed of amplitude ``R`` and period ``4 R / A`` around 17 m/s
  (a trapezoid if ``hold > 0`` seconds are spent at each extreme). ``A`` in {1, 2, 3} m/s^2, ``R`` in {1, 2, 3} m/s.
  The paper gives neither the settle time nor a hold; a hold of 0 is the plain reading of "accelerate to the top,
  decelerate to the bottom, repeat".
* Case 2, :class:`BrakingProfile` -- cruise at 17 m/s for ``settle`` seconds, brake at ``A`` (negative,
  {-4, -5, -6} m/s^2) until the speed has dropped by ``R`` ({3, 4, 5} m/s), then hold ``17 - R``. The paper does
  not say what happens afterwards; by default the speed is held to the end (the transient and the new equilibrium
  are what the MOEs measure). ``recover_after`` (seconds at the low speed) and ``recover_accel`` add an optional
  return to 17 m/s.
* Replay, :class:`ReplayProfile` -- a recorded front-vehicle speed trace at a fixed step, linearly interpolated
  (the acceleration on each sample interval is the forward difference), starting at the first sample.

After the end of its definition (``duration``) every profile holds its last speed.
"""

from __future__ import annotations

import builtins
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sdhl_runtime.config import finite_number as _finite
from sdhl_runtime.config import non_negative_number as _non_negative
from sdhl_runtime.config import positive_number as _positive
from sdhl_runtime.errors import ConfigError

FloatArray = NDArray[np.float64]

CRUISE_SPEED = 17.0  # m/s, the paper's background cruise speed in both cases
DEFAULT_SETTLE = 10.0  # s of steady cruise before the manoeuvre (not in the paper)

# Table 1 of the paper: (case, accel m/s^2, range m/s).
PAPER_GRID: tuple[tuple[int, float, float], ...] = tuple(
    [(1, a, r) for a in (1.0, 2.0, 3.0) for r in (1.0, 2.0, 3.0)]
    + [(2, a, r) for a in (-4.0, -5.0, -6.0) for r in (3.0, 4.0, 5.0)]
)


@dataclass(frozen=True)
class SampledProfile:
    """A profile on the grid ``t_n = n * dt``: distance travelled since t = 0, speed and acceleration.

    ``accel[n]`` is the right-continuous acceleration at ``t[n]`` (the one about to act); where a corner falls
    between grid points, ``distance`` and ``speed`` are still exact.
    """

    dt: float
    t: FloatArray
    distance: FloatArray
    speed: FloatArray
    accel: FloatArray


class PiecewiseAccelProfile:
    """Speed trace with acceleration ``accels[i]`` on ``[breaks[i], breaks[i+1])`` (the last one up to ``duration``).

    ``breaks[0]`` must be 0 and ``breaks`` strictly increasing; the speed at t = 0 is ``initial_speed``. The speed
    may not become negative anywhere (checked at the corners, where the extremes of a piecewise-linear trace lie).
    For t < 0 the profile is at its initial state; for t >= ``duration`` it holds its final speed.
    """

    def __init__(
        self,
        initial_speed: float,
        breaks: ArrayLike,
        accels: ArrayLike,
        duration: float,
        name: str = "profile",
    ) -> None:
        v0 = _non_negative("initial_speed", initial_speed)
        b = np.asarray(breaks, dtype=float).ravel()
        acc = np.asarray(accels, dtype=float).ravel()
        dur = _positive("duration", duration)
        if b.size == 0 or b.size != acc.size:
            raise ConfigError("breaks", f"need as many breaks as accels (>= 1), got {b.size} and {acc.size}")
        if b[0] != 0.0:
            raise ConfigError("breaks", f"must start at 0, got {b[0]}")
        if not (np.all(np.isfinite(b)) and np.all(np.isfinite(acc))):
            raise ConfigError("accels", "breaks and accels must be finite")
        if np.any(np.diff(b) <= 0.0):
            raise ConfigError("breaks", "must be strictly increasing")
        if b[-1] >= dur:
            raise ConfigError("duration", f"must exceed the last break {b[-1]}, got {dur}")
        # The held final state is one more segment with zero acceleration, so that evaluation needs no special case.
        self._breaks = np.append(b, dur)
        self._accels = np.append(acc, 0.0)
        seg = np.diff(self._breaks)
        dv = self._accels[:-1] * seg
        self._v_knot = np.concatenate(([v0], v0 + np.cumsum(dv)))
        dx = self._v_knot[:-1] * seg + 0.5 * self._accels[:-1] * seg * seg
        self._x_knot = np.concatenate(([0.0], np.cumsum(dx)))
        # Rounding in the cumulative sums may leave -1e-15 where a trace ends exactly at standstill.
        tol = 1e-9 * max(1.0, float(np.max(np.abs(self._v_knot))))
        if np.min(self._v_knot) < -tol:
            i = int(np.argmin(self._v_knot))
            raise ConfigError(
                "accels", f"speed becomes negative ({self._v_knot[i]:.3g} m/s at t = {self._breaks[i]:.3g} s)"
            )
        self._v_knot = np.maximum(self._v_knot, 0.0)
        self.initial_speed = v0
        self.duration = dur
        self.name = name

    @property
    def breaks(self) -> FloatArray:
        """Corner times, including ``duration`` (where the final hold begins)."""
        return self._breaks.copy()

    @property
    def accels(self) -> FloatArray:
        """Acceleration on each segment; the last entry (0) is the final hold."""
        return self._accels.copy()

    @property
    def final_speed(self) -> float:
        return float(self._v_knot[-1])

    def _locate(self, t: ArrayLike) -> tuple[NDArray[np.intp], FloatArray]:
        tt = np.maximum(np.asarray(t, dtype=float), 0.0)
        idx = np.searchsorted(self._breaks, tt, side="right") - 1
        return idx, tt - self._breaks[idx]

    @overload
    def speed(self, t: float) -> float: ...
    @overload
    def speed(self, t: NDArray[np.float64] | Sequence[float]) -> FloatArray: ...
    def speed(self, t: ArrayLike) -> float | FloatArray:
        idx, tau = self._locate(t)
        v = np.maximum(self._v_knot[idx] + self._accels[idx] * tau, 0.0)
        return float(v) if np.ndim(v) == 0 else v

    @overload
    def accel(self, t: float) -> float: ...
    @overload
    def accel(self, t: NDArray[np.float64] | Sequence[float]) -> FloatArray: ...
    def accel(self, t: ArrayLike) -> float | FloatArray:
        """Right-continuous acceleration (the value on the segment that starts at a corner)."""
        idx, _ = self._locate(t)
        a = self._accels[idx]
        return float(a) if np.ndim(a) == 0 else a

    @overload
    def distance(self, t: float) -> float: ...
    @overload
    def distance(self, t: NDArray[np.float64] | Sequence[float]) -> FloatArray: ...
    def distance(self, t: ArrayLike) -> float | FloatArray:
        """Distance travelled since t = 0 (exact: piecewise quadratic)."""
        idx, tau = self._locate(t)
        x = self._x_knot[idx] + self._v_knot[idx] * tau + 0.5 * self._accels[idx] * tau * tau
        return float(x) if np.ndim(x) == 0 else x

    def sample(self, dt: float, n_steps: int | None = None) -> SampledProfile:
        """The profile at ``t_n = n * dt`` for ``n = 0 .. n_steps`` (default: up to ``duration``)."""
        dt = _positive("dt", dt)
        if n_steps is None:
            n_steps = round(self.duration / dt)
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 0:
            raise ConfigError("n_steps", f"must be a non-negative integer, got {n_steps!r}")
        # n * dt, not a running sum, so the grid does not drift over long runs.
        t = np.arange(int(n_steps) + 1, dtype=float) * dt
        return SampledProfile(dt=dt, t=t, distance=self.distance(t), speed=self.speed(t), accel=self.accel(t))

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, duration={self.duration})"


def _build(segments: Sequence[tuple[float, float]], duration: float) -> tuple[list[float], list[float]]:
    """Breaks and accelerations of ``(accel, length)`` segments, cut at ``duration``; empty segments dropped."""
    breaks: list[float] = []
    accels: list[float] = []
    t = 0.0
    for accel, length in segments:
        if t >= duration:
            break
        if length <= 0.0:
            continue
        breaks.append(t)
        accels.append(accel)
        t += length
    return breaks, accels


def _range_speed_settle_duration(
    range_: float, cruise_speed: float, settle: float, duration: float
) -> tuple[float, float, float, float]:
    """The checks both Table 1 profiles share: 0 < range < cruise speed, settle >= 0, duration > settle."""
    r = _positive("range", range_)
    v = _positive("cruise_speed", cruise_speed)
    settle = _non_negative("settle", settle)
    dur = _positive("duration", duration)
    if r >= v:
        raise ConfigError("range", f"must be below the cruise speed {v} m/s so the speed stays positive, got {r}")
    if dur <= settle:
        raise ConfigError("duration", f"must exceed the settle time {settle} s, got {dur}")
    return r, v, settle, dur


class OscillationProfile(PiecewiseAccelProfile):
    """Case 1 (Table 1): triangle wave of amplitude ``range`` around ``cruise_speed`` at acceleration ``+-accel``.

    ``settle`` s of cruise, then up at ``+accel`` for ``range/accel`` s (mean to top), then alternately down and
    up for ``2*range/accel`` s (top to bottom and back), with ``hold`` s at each extreme. The period is
    ``4*range/accel + 2*hold``; the mean speed over whole periods is ``cruise_speed``.
    """

    def __init__(
        self,
        accel: float,
        range: float,
        duration: float,
        *,
        cruise_speed: float = CRUISE_SPEED,
        settle: float = DEFAULT_SETTLE,
        hold: float = 0.0,
    ) -> None:
        a = _positive("accel", accel)
        r, v, settle, dur = _range_speed_settle_duration(range, cruise_speed, settle, duration)
        hold = _non_negative("hold", hold)
        segments: list[tuple[float, float]] = [(0.0, settle), (a, r / a), (0.0, hold)]
        # Enough ramps to cover the duration; ``_build`` cuts the surplus. (``range`` is a parameter here.)
        n_ramps = math.ceil((dur - settle) / (2.0 * r / a + hold)) + 1
        segments += [
            (-a if i % 2 == 0 else a, 2.0 * r / a) if j == 0 else (0.0, hold)
            for i in builtins.range(n_ramps)
            for j in (0, 1)
        ]
        breaks, accels = _build(segments, dur)
        self.accel_magnitude = a
        self.range = r
        self.cruise_speed = v
        self.settle = settle
        self.hold = hold
        self.period = 4.0 * r / a + 2.0 * hold
        super().__init__(v, breaks, accels, dur, name=f"case1_a{a:g}_r{r:g}")


class BrakingProfile(PiecewiseAccelProfile):
    """Case 2 (Table 1): cruise, brake at ``accel`` (< 0) until the speed has dropped by ``range``, then hold.

    With ``recover_after`` set, the low speed is held for that many seconds and then the speed returns to
    ``cruise_speed`` at ``recover_accel`` (> 0) and is held there. Default: no recovery.
    """

    def __init__(
        self,
        accel: float,
        range: float,
        duration: float,
        *,
        cruise_speed: float = CRUISE_SPEED,
        settle: float = DEFAULT_SETTLE,
        recover_after: float | None = None,
        recover_accel: float = 1.0,
    ) -> None:
        a = _finite("accel", accel)
        if a >= 0.0:
            raise ConfigError("accel", f"Case 2 brakes: must be < 0, got {a}")
        r, v, settle, dur = _range_speed_settle_duration(range, cruise_speed, settle, duration)
        segments: list[tuple[float, float]] = [(0.0, settle), (a, r / -a)]
        if recover_after is not None:
            hold = _non_negative("recover_after", recover_after)
            ra = _positive("recover_accel", recover_accel)
            segments += [(0.0, hold), (ra, r / ra)]
        segments.append((0.0, math.inf))
        breaks, accels = _build(segments, dur)
        self.accel_value = a
        self.range = r
        self.cruise_speed = v
        self.settle = settle
        self.brake_time = r / -a
        self.recover_after = recover_after
        self.recover_accel = recover_accel
        super().__init__(v, breaks, accels, dur, name=f"case2_a{a:g}_r{r:g}")


class ReplayProfile(PiecewiseAccelProfile):
    """A recorded front-vehicle speed trace (``speeds[n]`` at ``n * dt``), linearly interpolated.

    The acceleration on ``[n dt, (n+1) dt)`` is ``(speeds[n+1] - speeds[n]) / dt``, so the profile passes through
    every sample and the distance is the trapezoidal integral of the samples. The trace is taken as it is: no
    smoothing (the caller's loader decides that), but negative or non-finite speeds are rejected.
    """

    def __init__(self, speeds: ArrayLike, dt: float, name: str = "replay") -> None:
        v = np.asarray(speeds, dtype=float).ravel()
        dt = _positive("dt", dt)
        if v.size < 2:
            raise ConfigError("speeds", f"need at least 2 samples, got {v.size}")
        if not np.all(np.isfinite(v)):
            raise ConfigError("speeds", f"non-finite sample at index {int(np.argmin(np.isfinite(v)))}")
        if np.min(v) < 0.0:
            i = int(np.argmin(v))
            raise ConfigError("speeds", f"negative speed {v[i]} m/s at index {i}")
        n = v.size - 1
        breaks = np.arange(n, dtype=float) * dt
        self.dt = dt
        self.samples = v.copy()
        super().__init__(float(v[0]), breaks, np.diff(v) / dt, n * dt, name=name)


@dataclass(frozen=True)
class Scenario:
    """One run of the paper's test grid (Table 1), named by its data.

    ``accel`` is the background HV's acceleration magnitude ``A`` (> 0) in Case 1 and its braking deceleration
    (< 0) in Case 2; ``range`` is the speed oscillation amplitude (Case 1) or the speed reduction (Case 2), as in
    ``sdhl sil --range``. ``seed`` seeds the human leader's noise. ``settle`` is the steady cruise before the
    manoeuvre, so the platoon starts in equilibrium.
    """

    case: int
    accel: float
    range: float
    duration: float = 60.0
    seed: int = 0
    n_followers: int = 2
    settle: float = DEFAULT_SETTLE

    def __post_init__(self) -> None:
        if isinstance(self.case, bool) or self.case not in (1, 2):
            raise ConfigError("case", f"must be 1 or 2, got {self.case!r}")
        accel = _finite("accel", self.accel)
        if self.case == 1 and accel <= 0.0:
            raise ConfigError("accel", f"Case 1 oscillates at +-A: must be > 0, got {accel}")
        if self.case == 2 and accel >= 0.0:
            raise ConfigError("accel", f"Case 2 brakes: must be < 0, got {accel}")
        if abs(accel) > 10.0:
            raise ConfigError("accel", f"must be within +-10 m/s^2 (a road vehicle), got {accel}")
        rng = _positive("range", self.range)
        if rng >= CRUISE_SPEED:
            raise ConfigError("range", f"must be below the cruise speed {CRUISE_SPEED} m/s, got {rng}")
        settle = _non_negative("settle", self.settle)
        duration = _positive("duration", self.duration)
        if duration <= settle:
            raise ConfigError("duration", f"must exceed the settle time {settle} s, got {duration}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError("seed", f"must be a non-negative integer, got {self.seed!r}")
        if isinstance(self.n_followers, bool) or not isinstance(self.n_followers, (int, np.integer)):
            raise ConfigError("n_followers", f"must be an integer, got {self.n_followers!r}")
        if not 1 <= self.n_followers <= 8:
            raise ConfigError("n_followers", f"must be in [1, 8], got {self.n_followers}")

    @property
    def name(self) -> str:
        return f"case{self.case}_a{self.accel:g}_r{self.range:g}_seed{self.seed}"

    def profile(self) -> PiecewiseAccelProfile:
        """The background HV's speed profile of this scenario."""
        if self.case == 1:
            return OscillationProfile(self.accel, self.range, self.duration, settle=self.settle)
        return BrakingProfile(self.accel, self.range, self.duration, settle=self.settle)


def paper_scenarios(
    duration: float = 60.0, seeds: Sequence[int] = (0,), n_followers: int = 2
) -> list[Scenario]:
    """Every (case, accel, range) of Table 1 for each seed."""
    return [
        Scenario(case, accel, rng, duration=duration, seed=seed, n_followers=n_followers)
        for case, accel, rng in PAPER_GRID
        for seed in seeds
    ]
