"""Vehicle models of the SIL world: the stochastic human leader and the automated followers.

Both advance their front-bumper position and speed *exactly* for the acceleration they hold over a step, not by
an Euler update, and neither ever drives backwards:

* :class:`HumanLeader` (the CHV) drives with the stochastic optimal-velocity model of eq. 11-12
  (:func:`sdhl_runtime.driver_model.sample_acceleration`) with respect to its radar gap to the background HV.
  The acceleration drawn from the state at ``t_n`` is held over ``[t_n, t_n + dt)`` (eq. 11 indexes it
  ``a_L(k+1)``), clipped to :data:`LEADER_ACCEL_LIMITS` = [-8, 4] m/s^2: about the tyre-road limit of a passenger
  car braking on dry asphalt (mu ~ 0.8) and the strongest launch of an ordinary car. The model itself is unbounded
  (its noise is Gaussian), so the clip only guards against physically impossible draws.
* :class:`Follower` (a CAV) turns its command ``u`` (held over the step, clipped to its physical capacity
  ``[a_emergency, a_max]``, -9 m/s^2 by default: the comfort bound ``a_min`` is the controllers', and only the safety
  layer of :mod:`sdhl_runtime.safety` commands below it) into its
  acceleration through the first-order actuator lag ``a' = (u - a) / tau_a`` of the controller's model
  (eq. 6-9), solved in closed form: ``a(t) = u + (a0 - u) e^{-t/tau}`` and its first and second integrals.

Standstill: a vehicle whose speed reaches 0 stops there (the crossing time is solved exactly for the leader and
by bisection on the closed form for a follower) and stays at rest -- brakes holding, measured acceleration 0 --
until its acceleration turns positive. The follower's actuator state keeps evolving while the car is at rest,
so a launch command is still lagged.
"""

from __future__ import annotations

import math

import numpy as np

from sdhl_runtime.config import DriverModel, Vehicle
from sdhl_runtime.driver_model import sample_acceleration
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.safety import SafetyParams

# m/s^2: a follower's emergency braking capacity (the safety layer's default a_emergency, about 0.9 g)
FOLLOWER_EMERGENCY_DECEL = SafetyParams().a_emergency

LEADER_ACCEL_LIMITS: tuple[float, float] = (-8.0, 4.0)  # m/s^2, physical limits of the human-driven leader

# Root-finding tolerance for the follower's stop time (s); far below anything a 0.1 s step can resolve.
_STOP_TIME_TOL = 1e-12


def ovm_max_speed(model: DriverModel) -> float:
    """Supremum of the optimal velocity v_op(s) = v0/2 (tanh(s/s_c - alpha) + tanh alpha), reached as s -> inf."""
    return model.v0 / 2.0 * (1.0 + math.tanh(model.alpha))


def ovm_equilibrium_gap(model: DriverModel, speed: float) -> float:
    """The gap s with v_op(s) = speed (eq. 12 inverted): s = s_c (alpha + atanh(2 v / v0 - tanh alpha)).

    At ``speed = 0`` this is 0 m (the model's cars stop bumper to bumper). Speeds at or above
    :func:`ovm_max_speed` have no equilibrium gap and raise :class:`ConfigError`.
    """
    v = float(speed)
    if not math.isfinite(v) or v < 0.0:
        raise ConfigError("initial_speed", f"must be a finite speed >= 0, got {speed!r}")
    v_max = ovm_max_speed(model)
    if v >= v_max:
        raise ConfigError(
            "initial_speed",
            f"{v} m/s has no optimal-velocity equilibrium: the driver model's speed is bounded by "
            f"v0/2*(1 + tanh(alpha)) = {v_max:.4g} m/s (v0 = {model.v0}, alpha = {model.alpha})",
        )
    if v == 0.0:
        return 0.0  # exactly; the formula leaves a rounding residue of ~1e-15 m
    return max(model.s_c * (model.alpha + math.atanh(2.0 * v / model.v0 - math.tanh(model.alpha))), 0.0)


def advance_constant_accel(x: float, v: float, a: float, h: float) -> tuple[float, float, float]:
    """Position, speed and measured acceleration after ``h`` s at constant ``a``, stopping at v = 0.

    Returns ``(x, v, a_measured)``; ``a_measured`` is 0 once the vehicle is at rest with ``a <= 0``.
    """
    if v <= 0.0 and a <= 0.0:
        return x, 0.0, 0.0
    v1 = v + a * h
    if v1 >= 0.0:
        return x + (v + 0.5 * a * h) * h, v1, a
    t_stop = -v / a  # a < 0 here
    return x + 0.5 * v * t_stop, 0.0, 0.0


def _lag_free(x: float, v: float, a: float, u: float, h: float, tau: float) -> tuple[float, float, float]:
    """Closed form of x' = v, v' = a, a' = (u - a)/tau over h (no standstill constraint)."""
    e = math.exp(-h / tau)
    d = a - u
    one_minus_e = 1.0 - e
    v1 = v + u * h + d * tau * one_minus_e
    x1 = x + v * h + 0.5 * u * h * h + d * tau * (h - tau * one_minus_e)
    return x1, v1, u + d * e


def _lag_speed(v: float, a: float, u: float, t: float, tau: float) -> float:
    return v + u * t + (a - u) * tau * (1.0 - math.exp(-t / tau))


def advance_lag(x: float, v: float, a: float, u: float, h: float, tau: float) -> tuple[float, float, float]:
    """Exact step of the first-order actuator lag with a constant command ``u``, stopping at v = 0.

    Returns ``(x, v, a_actuator)``. The actuator state keeps evolving at rest; the measured acceleration is
    ``a_actuator`` unless the vehicle is at rest with ``a_actuator <= 0`` (see :func:`measured_accel`).
    """
    if v <= 0.0 and a <= 0.0:
        # At rest, brakes holding: nothing moves until the actuator's acceleration becomes positive.
        e = math.exp(-h / tau)
        if u <= 0.0:
            return x, 0.0, u + (a - u) * e
        t_launch = tau * math.log((u - a) / u) if a < 0.0 else 0.0
        if t_launch >= h:
            return x, 0.0, u + (a - u) * e
        # From a = 0 towards u > 0 the speed only grows: no second stop within the step.
        return _lag_free(x, 0.0, 0.0, u, h - t_launch, tau)
    x1, v1, a1 = _lag_free(x, v, a, u, h, tau)
    t_hi = -1.0
    if v1 < 0.0:
        t_hi = h
    elif a < 0.0 < u:
        # Speed falls until the acceleration crosses 0 at t_min, then rises: it may dip below 0 in between.
        t_min = tau * math.log((u - a) / u)
        if t_min < h and _lag_speed(v, a, u, t_min, tau) < 0.0:
            t_hi = t_min
    if t_hi < 0.0:
        # The speed is >= 0 throughout, so x cannot decrease; max() only removes rounding residue near standstill.
        return max(x, x1), v1, a1
    # On [0, t_hi] the speed is >= 0 before the stop and < 0 after it (a is monotone in t, so v changes
    # direction at most once): bisection on that predicate finds the stop time.
    lo, hi = 0.0, t_hi
    while hi - lo > _STOP_TIME_TOL:
        mid = 0.5 * (lo + hi)
        if _lag_speed(v, a, u, mid, tau) >= 0.0:
            lo = mid
        else:
            hi = mid
    xs, _, a_stop = _lag_free(x, v, a, u, lo, tau)
    xs = max(x, xs)
    # At the stop the speed is falling, so a_stop <= 0 and the remainder is spent in the at-rest branch.
    return advance_lag(xs, 0.0, min(a_stop, 0.0), u, h - lo, tau)


def measured_accel(v: float, a_actuator: float) -> float:
    """What an IMU reads: the actuator's acceleration, or 0 while the car is at rest and not pushing forward."""
    return a_actuator if (v > 0.0 or a_actuator > 0.0) else 0.0


class HumanLeader:
    """The connected human-driven leader: stochastic optimal-velocity driver (eq. 11-12) behind the background HV.

    ``accel`` is the acceleration over the last step (what the leader's own sensors report at ``t_n``);
    ``drawn_accel`` is the driver model's (clipped) draw, which differs from it only at standstill.
    """

    __slots__ = ("accel", "accel_limits", "drawn_accel", "dt", "model", "position", "rng", "speed")

    def __init__(
        self,
        model: DriverModel,
        dt: float,
        rng: np.random.Generator,
        position: float,
        speed: float,
        accel: float = 0.0,
        accel_limits: tuple[float, float] = LEADER_ACCEL_LIMITS,
    ) -> None:
        lo, hi = float(accel_limits[0]), float(accel_limits[1])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < 0.0 < hi):
            raise ConfigError("leader_accel_limits", f"need finite lo < 0 < hi, got {accel_limits!r}")
        if speed < 0.0:
            raise ConfigError("initial_speed", f"must be >= 0, got {speed}")
        self.model = model
        self.dt = float(dt)
        self.rng = rng
        self.accel_limits = (lo, hi)
        self.position = float(position)
        self.speed = float(speed)
        self.accel = float(accel)
        self.drawn_accel = float(accel)

    def step(self, radar_gap: float) -> None:
        """Advance one step; ``radar_gap`` is the bumper-to-bumper gap to the background HV at the step's start."""
        lo, hi = self.accel_limits
        a = sample_acceleration(self.model, self.speed, radar_gap, self.dt, self.rng)
        a = min(max(a, lo), hi)
        self.drawn_accel = a
        self.position, self.speed, self.accel = advance_constant_accel(self.position, self.speed, a, self.dt)


class Follower:
    """An automated follower: command ``u`` -> first-order actuator lag ``tau_a`` -> exact kinematics.

    ``accel`` is the measured acceleration; ``actuator_accel`` the lag's state (equal unless at rest). The
    command is clipped to ``[a_emergency, a_max]`` (the car's capacity: ``a_max`` of the vehicle configuration,
    ``a_emergency`` below its comfort ``a_min``); ``clipped_commands`` counts how often.
    ``tau_a`` is the configuration's lag (the controller's model) unless given: a plant that lags differently from
    the model is a fault class of ``hil_sim.faults``; the attribute may also be changed between steps.
    """

    __slots__ = (
        "a_emergency",
        "a_max",
        "a_min",
        "accel",
        "actuator_accel",
        "clipped_commands",
        "dt",
        "position",
        "speed",
        "tau_a",
    )

    def __init__(self, vehicle: Vehicle, position: float, speed: float, accel: float = 0.0,
                 tau_a: float | None = None, a_emergency: float = FOLLOWER_EMERGENCY_DECEL) -> None:
        if speed < 0.0:
            raise ConfigError("initial_speed", f"must be >= 0, got {speed}")
        if tau_a is not None and not (math.isfinite(tau_a) and tau_a > 0.0):
            raise ConfigError("tau_a", f"must be a finite lag > 0 s, got {tau_a!r}")
        self.dt = vehicle.dt
        self.tau_a = vehicle.tau_a if tau_a is None else float(tau_a)
        self.a_min = vehicle.a_min
        self.a_max = vehicle.a_max
        if not (math.isfinite(a_emergency) and a_emergency <= vehicle.a_min):
            raise ConfigError("a_emergency", f"must be a finite deceleration <= a_min = {vehicle.a_min}, got "
                                             f"{a_emergency!r}")
        self.a_emergency = float(a_emergency)
        self.position = float(position)
        self.speed = float(speed)
        self.actuator_accel = float(accel)
        self.accel = measured_accel(self.speed, self.actuator_accel)
        self.clipped_commands = 0

    def step(self, command: float) -> float:
        """Advance one step holding ``command``; returns the command actually applied (after clipping)."""
        u = command
        if u < self.a_emergency:
            u = self.a_emergency
            self.clipped_commands += 1
        elif u > self.a_max:
            u = self.a_max
            self.clipped_commands += 1
        x, v, a = advance_lag(self.position, self.speed, self.actuator_accel, u, self.dt, self.tau_a)
        self.position, self.speed, self.actuator_accel = x, v, a
        self.accel = a if (v > 0.0 or a > 0.0) else 0.0
        return u
