"""Conservative fallback laws used when the SMPC cannot be trusted (solver fault, lost V2V data), and their shaping
in time so that a fallback is not felt.

Both laws need only the ego's own sensors (speed, acceleration, radar gap and range rate to the predecessor) and
always return a command inside ``[a_min, a_max]``.

* :class:`AccLaw` -- own-radar ACC. Its reference gap starts at the gap the car has when ACC is entered (in
  steady platoon following, the platoon's 15 m) and opens toward a larger time-gap spacing at a bounded rate,
  so entering ACC asks for no braking of its own; the range-rate term and the predecessor's braking
  (:class:`LeadAccelEstimate`, fed forward) still brake when the predecessor does. At standstill it holds the brake.
* :class:`ControlledStop` -- brake to standstill at a bounded deceleration.
* :class:`JerkLimit` -- the comfort limit on the command's rate of change (5 m/s^3 by default).
* :class:`FallbackShaper` -- one node's fallback state: the ACC reference gap, what was applied last, and the
  jerk limit applied to every ACC and STOP command, starting from the last applied command, and to the return
  to the SMPC's command after a fallback (bumpless); a normal SDHL step is never rate limited.

The jerk limit is for comfort, not for safety: it delays a fallback's braking by up to ``|Δu| / jerk`` (1 s
from 0 to -5 m/s^2). A safety layer after this command (``sdhl_runtime/safety.py``) may brake
harder and faster in an emergency, outside this limit by design. Each shaper call takes the last applied command
as an argument: the node passes the command it sent; a layer that changed what the actuator got should hand
that back instead, or the first shaped step after its intervention starts from the node's own last command
(and the layer's release is the layer's to shape).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

from .config import positive_number

STANDSTILL_SPEED = 0.05  # m/s: at or below it a car stands still


@dataclass(frozen=True)
class JerkLimit:
    """The largest rate of change of a shaped command: per control step ``|Δu| <= jerk * dt``.

    5 m/s^3 by default: below the 10 m/s^3 usually quoted as the limit of passenger comfort, and fast enough to
    reach full braking (-5 m/s^2) from coasting in 1 s.
    """

    jerk: float = 5.0  # m/s^3

    def __post_init__(self) -> None:
        positive_number("jerk_limit.jerk", self.jerk)  # finite and > 0, or a ConfigError naming the field

    def apply(self, target: float, last: float, dt: float, a_min: float, a_max: float,
              resolution: float = 0.0) -> float:
        """``target`` moved at most ``jerk * dt`` from ``last``, then kept inside ``[a_min, a_max]``.

        With ``resolution > 0`` (the command signal's step on the bus) both ``last`` and the result are on that
        grid, and the result is rounded toward ``last`` where rounding to nearest would step too far: the command
        the actuator receives obeys the limit too, not only the one computed. Only the bounds can force a larger
        step (a ``last`` outside them).
        """
        step = self.jerk * dt
        if resolution > 0.0:
            last = round(last / resolution) * resolution
        lo, hi = last - step, last + step
        u = min(max(target, lo), hi)
        if resolution > 0.0:
            u = round(u / resolution) * resolution
            tol = 1e-9 * resolution
            while u > hi + tol:  # at most one grid step each: ``last`` itself is inside [lo, hi]
                u -= resolution
            while u < lo - tol:
                u += resolution
        return min(max(u, a_min), a_max)


@dataclass(frozen=True)
class AccLaw:
    """Own-radar ACC (the degraded mode): a reference gap that opens toward a larger time-gap spacing.

    ``u = min(k_gap * (gap - reference), max_gap_accel) + k_rate * range_rate + k_lead * min(a_lead, 0)``: the
    gains of the classic linear constant-time-gap (CTG) controller, with the gap term's authority capped so that a
    large gap does not make the car lunge forward, and the predecessor's braking ``a_lead`` (estimated from the
    ego's own sensors, :class:`LeadAccelEstimate`) fed forward.

    Spacing policy. The spacing is ``max(min_spacing, standstill + time_gap * v)``: the platoon's desired gap
    (``min_spacing``, 15 m), opened by a time gap at speed (35.6 m at 17 m/s). Applied at once, that spacing turns
    the platoon's 15 m into a 17-21 m gap error: -3.9 to -4.7 m/s^2 of phantom braking at 15-17 m/s the moment the
    SMPC fails for one step. So the reference starts where the car is: on entering ACC it is the current gap,
    capped by the spacing (a larger gap is closed, not held). In steady platoon following that is the platoon's
    desired gap, so entering ACC asks for nothing but the range-rate term. From there the reference opens by
    ``open_rate`` (m/s) toward the spacing, and follows the spacing when the car slows, but never below the
    platoon's gap. At 1 m/s it opens from 15 m to 32 m (at 15 m/s) in 17 s, for at most about 0.25 m/s^2 of
    deceleration (about ``open_rate`` * 0.25 1/s: the closed loop's response to a reference ramp).

    Braking predecessor. The range-rate term brakes as soon as the gap closes, but a soft CTG loop alone loses
    ``a_lead / k_gap`` of gap to a predecessor that keeps braking (13 m at -3 m/s^2): with the large time-gap
    spacing applied at once that loss was hidden inside the phantom braking, with the reference starting at the
    platoon's gap it is not. The feedforward of the predecessor's braking (never of its acceleration: the ACC
    does not speed up because the car ahead does) keeps the gap. Found with the ``stuck`` fault: follower 2 behind
    a follower 1 in a controlled stop ended 3.7 m behind it, and then closer, without it; 15 m with it.

    Without a history (:meth:`command` with ``reference_gap=None``, the solver's stateless fallback) the reference is
    the entry value, as for the first step of an ACC episode.
    """

    standstill: float = 5.0  # m
    time_gap: float = 1.8  # s: larger than the platoon's 15 m at 17 m/s (0.9 s)
    k_gap: float = 0.23  # 1/s^2
    k_rate: float = 0.7  # 1/s
    max_gap_accel: float = 1.0  # m/s^2
    open_rate: float = 1.0  # m/s: how fast the reference gap opens from the entry gap toward the spacing
    min_spacing: float = 15.0  # m: the platoon's desired gap (the node sets config.vehicle.desired_gap)
    k_lead: float = 1.0  # feedforward of the predecessor's estimated braking
    hold_accel: float = -3.0  # m/s^2: at standstill the brake holds the car (the controlled stop's deceleration)
    move_off_accel: float = 0.5  # m/s^2: ... until the law asks for more than this

    def __post_init__(self) -> None:
        positive_number("acc.open_rate", self.open_rate)

    def spacing(self, v: float) -> float:
        """The spacing the reference opens toward (m)."""
        return max(self.min_spacing, self.standstill + self.time_gap * max(v, 0.0))

    def reference(self, previous: float | None, gap: float, v: float, dt: float) -> float:
        """This step's reference gap: on entry (``previous`` None) the gap, capped by the spacing; then opening by
        ``open_rate * dt`` a step, never beyond the spacing."""
        spacing = self.spacing(v)
        if previous is None or not math.isfinite(previous):
            return min(gap, spacing) if math.isfinite(gap) else spacing
        return min(previous + self.open_rate * dt, spacing)

    def command(self, v: float, gap: float, range_rate: float, a_min: float, a_max: float,
                reference_gap: float | None = None, lead_accel: float | None = None) -> float:
        """The ACC command (inside the bounds) for ``reference_gap`` (None: entering ACC now) and the predecessor's
        estimated acceleration ``lead_accel`` (None: unknown, no feedforward)."""
        if not (math.isfinite(v) and math.isfinite(gap) and math.isfinite(range_rate)):
            return a_min  # nothing sensible to follow: brake as hard as allowed (shaped by the jerk limit)
        reference = self.reference(None, gap, v, 0.0) if reference_gap is None else reference_gap
        gap_term = self.k_gap * (gap - reference)
        u = min(gap_term, self.max_gap_accel) + self.k_rate * range_rate
        if lead_accel is not None and math.isfinite(lead_accel):
            u += self.k_lead * min(lead_accel, 0.0)
        if v <= STANDSTILL_SPEED and u < self.move_off_accel:
            u = min(u, self.hold_accel)  # stopped and nothing asks to move off: hold the brake
        return min(max(u, a_min), a_max)


class LeadAccelEstimate:
    """The predecessor's acceleration from the ego's own sensors: ``a_ego + d(range_rate)/dt``, low-pass filtered.

    Fed once per new range-rate sample (its arrival time ``t`` in s). A pause longer than ``max_dt`` (a lost or
    stale sample) restarts it: :attr:`value` is None until two samples ``max_dt`` or less apart have come in.
    The filter's time constant ``tau`` (0.2 s) is short against the actuator lag, and it smooths the derivative of a
    range rate quantised at 0.01 m/s (0.1 m/s^2 steps at 10 Hz).
    """

    def __init__(self, tau: float = 0.2, max_dt: float = 0.15) -> None:
        self.tau = positive_number("lead.tau", tau)
        self.max_dt = positive_number("lead.max_dt", max_dt)
        self.value: float | None = None
        self._last: tuple[float, float] | None = None  # (t, range_rate) of the previous sample

    def update(self, t: float, range_rate: float, a_ego: float) -> None:
        last, self._last = self._last, (t, range_rate)
        if not (math.isfinite(range_rate) and math.isfinite(a_ego)):
            self.value, self._last = None, None
            return
        if last is None or not 0.0 < t - last[0] <= self.max_dt:
            self.value = None
            return
        dt = t - last[0]
        raw = a_ego + (range_rate - last[1]) / dt
        self.value = raw if self.value is None else self.value + dt / (self.tau + dt) * (raw - self.value)


@dataclass(frozen=True)
class ControlledStop:
    """Brake to standstill at a comfortable, bounded deceleration (the last-resort mode)."""

    decel: float = -3.0  # m/s^2

    def command(self, v: float, a_min: float, a_max: float) -> float:
        if math.isfinite(v) and v <= STANDSTILL_SPEED:
            return min(max(0.0, a_min), a_max)
        return min(max(self.decel, a_min), a_max)


class Applied(enum.Enum):
    """What a node applied in a step. Its CAN mode keeps its meaning (SDHL: fresh data and a usable solve; ACC;
    STOP); this says, in addition, whether the SMPC's command went out unchanged."""

    SDHL = "sdhl"  # the SMPC's command, unchanged (never rate limited)
    ACC = "acc"  # the ACC law, rate limited
    STOP = "stop"  # the controlled stop, rate limited
    RETURN = "return"  # after a fallback: the SMPC's command approached within the jerk limit (mode SDHL)

    @property
    def shaped(self) -> bool:
        """The jerk limit governed this step's command."""
        return self is not Applied.SDHL


class FallbackShaper:
    """One node's fallback commands in time: the ACC reference gap, and the jerk limit from the last command.

    Each step the node calls one of :meth:`acc`, :meth:`stop` or :meth:`sdhl` with the command it applied last
    (as the actuator received it). ACC and STOP commands always move at most ``jerk * dt`` from it; the first SDHL
    step after a fallback starts a return (:attr:`Applied.RETURN`) that moves toward the SMPC's command within the
    same limit until the step in which it reaches it; from the next step on the SMPC's command is applied
    unchanged. ``resolution`` is the command signal's step on the bus (see :meth:`JerkLimit.apply`).
    """

    def __init__(self, acc: AccLaw, stop: ControlledStop, limit: JerkLimit, dt: float, a_min: float, a_max: float,
                 resolution: float = 0.0) -> None:
        self.acc_law = acc
        self.stop_law = stop
        self.limit = limit
        self.dt = positive_number("dt", dt)
        self.a_min = a_min
        self.a_max = a_max
        self.resolution = resolution
        self.applied = Applied.SDHL  # what the last step applied
        self.acc_reference: float | None = None  # the ACC reference gap, while in ACC
        self._reached = False  # the return has reached the SMPC's command

    @property
    def max_step(self) -> float:
        """The largest command change per step, ``jerk * dt`` (m/s^2)."""
        return self.limit.jerk * self.dt

    def _limited(self, target: float, last: float) -> float:
        return self.limit.apply(target, last, self.dt, self.a_min, self.a_max, self.resolution)

    def acc(self, last: float, v: float, gap: float, range_rate: float, lead_accel: float | None = None) -> float:
        """The ACC command of this step, rate limited from ``last``; entering ACC starts a new reference gap."""
        previous = self.acc_reference if self.applied is Applied.ACC else None
        finite = math.isfinite(v) and math.isfinite(gap)
        self.acc_reference = self.acc_law.reference(previous, gap, v, self.dt) if finite else None
        target = self.acc_law.command(v, gap, range_rate, self.a_min, self.a_max, self.acc_reference, lead_accel)
        self.applied = Applied.ACC
        return self._limited(target, last)

    def stop(self, last: float, v: float) -> float:
        """The controlled stop's command of this step, rate limited from ``last``."""
        self.acc_reference = None
        self.applied = Applied.STOP
        return self._limited(self.stop_law.command(v, self.a_min, self.a_max), last)

    def sdhl(self, last: float, u: float) -> float:
        """The SMPC's command ``u``: unchanged in normal operation; after a fallback, approached within the limit."""
        self.acc_reference = None
        if self.applied is Applied.SDHL or (self.applied is Applied.RETURN and self._reached):
            self.applied = Applied.SDHL
            return u
        command = self._limited(u, last)
        self._reached = abs(command - u) <= self.resolution / 2 + 1e-12  # u itself, as far as the bus can carry it
        self.applied = Applied.RETURN
        return command

    def plan(self, command: float, U: Sequence[float]) -> tuple[float, ...]:
        """The plan to broadcast with ``command``: the SMPC's ``U`` as it is, or during a return the commands the
        return will apply if the plan holds (``command``, then each step limited from the one before)."""
        if self.applied is not Applied.RETURN:
            return tuple(U)
        out = [command]
        for u in U[1:]:
            out.append(self.limit.apply(u, out[-1], self.dt, self.a_min, self.a_max))
        return tuple(out)
