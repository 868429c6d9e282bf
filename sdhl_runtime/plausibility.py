"""Plausibility of received values beyond E2E: physics that a genuine sender cannot break.

E2E protection (CRC and rolling counter, ``can_dbc.e2e``) proves that a frame arrived intact from someone who
knows the scheme and follows the counter. It says nothing about whether the values are true: an attacker who
knows the CRC scheme, or a sender whose sensor is stuck, produces frames that pass it. This module holds the
physical checks the node applies on top, so that such a frame cannot move the car further than the limits below
allow.

Two kinds of check (every failure is a counted rejection under one of :data:`PLAUSIBILITY_REJECT_REASONS`):

*Per frame*, against the previous accepted frame of the same message (:meth:`PlausibilityMonitor.check_frame`,
called on arrival, **before** the counter check, so that a rejected frame does not consume a counter value and
the genuine frame with the same counter is still accepted):

* speed outside ``[0, speed_max]``, or changed by more than ``[accel_min, accel_max] * T`` over the time ``T``
  between the two arrivals (plus ``jitter_s`` and ``speed_margin``) -- ``implausible_speed``;
* acceleration outside ``[accel_min, accel_max]``, or (one period apart, both moving) the mean acceleration
  ``dv / T`` outside the interval spanned by the two reported accelerations, widened by ``accel_margin`` --
  ``implausible_accel``. The interval is exact for both senders of the SIL: the leader reports the acceleration
  it held over the last period, a follower its instantaneous lagged acceleration, which is monotone over a period
  in which its command is constant. For a V2V sender (``LeaderState``, ``VehicleState``) reports further apart
  (after a lost or rejected frame) are compared too, the interval widened by ``jerk_max * T / 4``; the node adds
  one rule across rejected frames (``ControllerNode._across_rejected``, docs/faults.md);
* a position that goes backwards or further than ``speed_max * T`` -- ``implausible_position``;
* a leader radar whose gap change disagrees with the trapezoid of its range rates, or whose range rate changes
  faster than two cars can accelerate apart (``accel_max - accel_min``) -- ``implausible_radar_gap`` /
  ``implausible_range_rate`` (the same range-rate bound applies to ``EgoRangeRate``);
* a planned acceleration outside ``[plan_a_min, a_max]`` (the plan *is* the sender's command sequence, which its
  controller clips to the comfort bounds ``[a_min, a_max]``; its safety layer may brake down to the emergency
  capacity, ``plan_a_min``, and says so in the plan) -- ``implausible_plan``.

*Across messages*, once per control step on the latest accepted samples (:meth:`PlausibilityMonitor.cross_check`).
The ego's own sensors are the trust anchor; V2V data is checked against them:

* position change of a sender against the trapezoid of its speeds (both one sender-period apart by their
  counters, both positions fresh fixes) -- ``implausible_position``, both frames of the pair rejected;
* the ego radar gap change against the trapezoid of the ego radar range rate -- ``implausible_radar_gap``
  (rejects the ego sensor frame);
* the predecessor's V2V speed against ego speed + radar range rate -- ``implausible_range_rate``;
* the predecessor's position, minus one vehicle length and the ego position, against the radar gap --
  ``implausible_radar_gap``;
* (follower k >= 2) the leader's position at least ``(k - 1)`` vehicle lengths ahead of the predecessor's --
  ``implausible_position``.

A frame that fails a cross-check was accepted on arrival; it is *retracted*: its slot falls back to the previous
sample, and it is moved from ``accepted`` to ``rejected`` (so ``received == accepted + ignored + rejected``
still holds). Cross-checks run before the state is built, so a retracted value never reaches the solver, and the
message is then held non-fresh for ``stale_periods`` (the node degrades at once: a sender caught out is not
trusted again until it has been consistent for that long).

Margins are for the SIL, where every vehicle samples at the same instant and positions are exact: on a real bus,
``gap_margin`` and ``range_rate_margin`` must include speed x sampling-phase offset and the positioning error,
and ``position_margin`` the positioning noise between fixes. All limits are in :class:`PlausibilityLimits`.

What the checks cannot see (documented in docs/faults.md): a spoofer that moves its values along a physically
possible path that stays inside every margin (the deviation it can reach is bounded by those margins); a leader
whose *every* message is spoofed consistently, as seen by followers k >= 2, which have no sensor on the leader.
Held fixes (a position repeated unchanged) are not compared with the speed, so a position source slower than the
frame rate is not rejected; the cost is that a frozen position is caught only by the radar and ordering checks.

:class:`ActuatorMonitor` is a residual monitor, not a frame check: it compares the ego's measured acceleration
with the controller's actuator-lag model and raises an alarm (counted, reported, never a rejection) when the
plant's lag differs from the model's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping

from can_dbc import (
    COUNTER_MODULO,
    EgoRangeRate,
    EgoSensors,
    LeaderPosition,
    LeaderRadar,
    LeaderState,
    VehiclePlan,
    VehiclePosition,
    VehicleState,
)

IMPLAUSIBLE_SPEED = "implausible_speed"
IMPLAUSIBLE_ACCEL = "implausible_accel"
IMPLAUSIBLE_POSITION = "implausible_position"
IMPLAUSIBLE_RADAR_GAP = "implausible_radar_gap"
IMPLAUSIBLE_RANGE_RATE = "implausible_range_rate"
IMPLAUSIBLE_PLAN = "implausible_plan"
PLAUSIBILITY_REJECT_REASONS: tuple[str, ...] = (
    IMPLAUSIBLE_SPEED, IMPLAUSIBLE_ACCEL, IMPLAUSIBLE_POSITION, IMPLAUSIBLE_RADAR_GAP, IMPLAUSIBLE_RANGE_RATE,
    IMPLAUSIBLE_PLAN,
)

# Saturation limits of the sensor signals (DBC ranges): a saturated reading carries no rate information.
_GAP_SATURATED = 299.99
_RATE_SATURATED = 39.99
_GAP_FLOOR = 0.005

Key = tuple[type, "int | None"]


@dataclass(frozen=True)
class PlausibilityLimits:
    """Physical limits and measurement margins of the plausibility checks (SI units).

    The acceleration limits are those of any road car (about 1 g of braking, a brisk launch), not the
    controller's command bounds: the leader is a human and may brake harder than a follower is allowed to.
    """

    enabled: bool = True
    speed_max: float = 70.0  # m/s, as sdhl_runtime.state.MAX_SPEED
    accel_min: float = -10.0  # m/s^2
    accel_max: float = 6.0  # m/s^2
    speed_margin: float = 0.05  # m/s: two 0.01 m/s quantisations and rounding
    accel_margin: float = 1.0  # m/s^2: dv/dt amplifies speed quantisation and noise by 1/dt
    position_margin: float = 0.05  # m: two 0.01 m quantisations plus trapezoid residue (SIL: exact positions)
    radar_margin: float = 0.3  # m: radar gap change vs range rate (radar noise ~0.05 m, quantisation)
    gap_margin: float = 1.0  # m: radar gap vs positions and lengths
    range_rate_margin: float = 0.5  # m/s: V2V speed vs ego speed + radar range rate
    plan_margin: float = 0.05  # m/s^2: one 0.05 m/s^2 quantisation step of the plan signals
    # m/s^3: a V2V sender's acceleration changes at most this fast. Across a gap of more than one period (after a lost
    # or rejected frame) its mean acceleration may leave the span of the two reports by up to jerk_max * T / 4, the
    # most a path with this jerk can put its mean outside the span of its ends
    jerk_max: float = 30.0
    # s: how far an arrival time may be from the sample time it stands for (the SIL has none; frames of one CAN cycle
    # arrive within a few ms; raise it for a bus with more latency jitter)
    jitter_s: float = 0.01

    @property
    def accel_span(self) -> float:
        """Largest change of acceleration difference between two cars (relative acceleration range)."""
        return self.accel_max - self.accel_min


@dataclass(frozen=True, slots=True)
class Sample:
    """One accepted frame's typed message, its arrival time (node clock) and E2E counter.

    ``fresh_fix`` is False for a position that repeats the previous one unchanged (a held fix)."""

    message: object
    at_ns: int
    counter: int
    fresh_fix: bool = True


class Track:
    """The last two accepted samples of one message, and whether the newest was cross-checked yet."""

    __slots__ = ("cur", "prev", "checked", "hold_until_ns", "failed")

    def __init__(self) -> None:
        self.cur: Sample | None = None
        self.prev: Sample | None = None
        self.checked = True
        self.hold_until_ns: int | None = None  # not trusted as fresh before this time (after a failed cross-check)
        self.failed: Sample | None = None  # V2V motion messages: the newest frame, if it failed its motion check

    @property
    def message(self) -> object:
        return None if self.cur is None else self.cur.message

    @property
    def at_ns(self) -> int | None:
        return None if self.cur is None else self.cur.at_ns

    def push(self, sample: Sample) -> None:
        self.prev, self.cur = self.cur, sample
        self.checked = False

    def retract(self, hold_until_ns: int | None = None) -> None:
        """Forget the newest sample: the previous one becomes current again (one level deep). ``hold_until_ns``:
        the message is not fresh before then, whatever arrives (a sender caught out is not trusted at once)."""
        self.cur, self.prev = self.prev, None
        self.checked = True
        if hold_until_ns is not None:
            self.hold_until_ns = max(hold_until_ns, self.hold_until_ns or hold_until_ns)

    def held(self, now_ns: int) -> bool:
        return self.hold_until_ns is not None and now_ns < self.hold_until_ns


def _counter_delta(new: Sample, old: Sample) -> int:
    return (new.counter - old.counter) % COUNTER_MODULO


class PlausibilityMonitor:
    """The checks of one follower's node (``k``): per frame, and across messages once per step."""

    def __init__(self, k: int, limits: PlausibilityLimits, period_ns: int, vehicle_length: float,
                 a_min: float, a_max: float, plan_a_min: float | None = None) -> None:
        self.k = k
        self.limits = limits
        self.period_ns = period_ns
        self.period_s = period_ns / 1e9
        self.vehicle_length = vehicle_length
        self.a_min = a_min
        self.a_max = a_max
        # a follower's safety layer may command (and broadcast) down to its emergency capacity (issue 13)
        self.plan_a_min = a_min if plan_a_min is None else min(plan_a_min, a_min)
        pred = k - 1
        self.leader_state: Key = (LeaderState, None)
        self.leader_position: Key = (LeaderPosition, None)
        self.ego: Key = (EgoSensors, k)
        self.ego_rate: Key = (EgoRangeRate, k)
        self.own_position: Key = (VehiclePosition, k)
        self.pred_state: Key = (VehicleState, pred) if pred >= 1 else self.leader_state
        self.pred_position: Key = (VehiclePosition, pred) if pred >= 1 else self.leader_position
        self.pairs: tuple[tuple[Key, Key], ...] = ((self.leader_position, self.leader_state),) + (
            ((self.pred_position, self.pred_state),) if pred >= 1 else ()) + ((self.own_position, self.ego),)

    # -- per frame --------------------------------------------------------------------------------------------

    def check_frame(self, message: object, at_ns: int, last: Sample | None) -> str | None:
        """The reason to reject ``message`` arriving at ``at_ns``, given the last accepted sample, or None."""
        lim = self.limits
        if not lim.enabled:
            return None
        T = None if last is None else max(at_ns - last.at_ns, 0) / 1e9
        if isinstance(message, (LeaderState, VehicleState, EgoSensors)):
            return self._motion(message.speed, message.accel, T, None if last is None else last.message,  # type: ignore[arg-type]
                                v2v=not isinstance(message, EgoSensors))
        if isinstance(message, (LeaderPosition, VehiclePosition)):
            if last is None or T is None:
                return None
            dx = message.position - last.message.position  # type: ignore[attr-defined]
            if dx < -lim.position_margin or dx > lim.speed_max * (T + lim.jitter_s) + lim.position_margin:
                return IMPLAUSIBLE_POSITION
            return None
        if isinstance(message, LeaderRadar):
            if last is None or T is None:
                return None
            old: LeaderRadar = last.message  # type: ignore[assignment]
            return self._radar_step(old.radar_gap, message.radar_gap, old.radar_range_rate,
                                    message.radar_range_rate, T)
        if isinstance(message, EgoRangeRate):
            if last is None or T is None:
                return None
            old_rr = last.message.radar_range_rate  # type: ignore[attr-defined]
            if _saturated_rate(old_rr) or _saturated_rate(message.radar_range_rate):
                return None
            if abs(message.radar_range_rate - old_rr) > lim.accel_span * (T + lim.jitter_s) + lim.speed_margin:
                return IMPLAUSIBLE_RANGE_RATE
            return None
        if isinstance(message, VehiclePlan):
            lo, hi = self.plan_a_min - lim.plan_margin, self.a_max + lim.plan_margin
            if any(not lo <= a <= hi for a in message.accels):
                return IMPLAUSIBLE_PLAN
            return None
        return None

    def _motion(self, v: float, a: float, T: float | None, old: LeaderState | VehicleState | EgoSensors | None,
                v2v: bool = False) -> str | None:
        lim = self.limits
        if not 0.0 <= v <= lim.speed_max:
            return IMPLAUSIBLE_SPEED
        if not lim.accel_min - lim.accel_margin <= a <= lim.accel_max + lim.accel_margin:
            return IMPLAUSIBLE_ACCEL
        if old is None or T is None:
            return None
        dv = v - old.speed
        t_hi = T + lim.jitter_s
        if not lim.accel_min * t_hi - lim.speed_margin <= dv <= lim.accel_max * t_hi + lim.speed_margin:
            return IMPLAUSIBLE_SPEED
        # Mean acceleration against the reported ones, only one period apart and moving at both ends: at rest the
        # measured acceleration is 0 by convention, whatever the actuator does.
        # A V2V sender's reports further apart (a frame lost or rejected in between) are compared too, the span
        # widened by what its jerk allows over the gap: else a forgery rejected on one frame is compared on the next
        # with nothing and accepted, so every other forged frame got through. The ego's own sensors are the trust
        # anchor, checked one period apart only (a noisy sensor is caught there, not held stale by this check).
        if v > lim.speed_margin and old.speed > lim.speed_margin:
            if abs(T - self.period_s) <= lim.jitter_s:
                widen = 0.0
            elif v2v and T > self.period_s:
                widen = 0.25 * lim.jerk_max * T
            else:
                return None
            mean = dv / T
            lo = min(a, old.accel) - lim.accel_margin - widen
            hi = max(a, old.accel) + lim.accel_margin + widen
            if not lo <= mean <= hi:
                return IMPLAUSIBLE_ACCEL
        return None

    def _radar_step(self, gap0: float, gap1: float, rr0: float, rr1: float, T: float) -> str | None:
        lim = self.limits
        if _saturated_gap(gap0) or _saturated_gap(gap1) or _saturated_rate(rr0) or _saturated_rate(rr1):
            return None
        if abs(rr1 - rr0) > lim.accel_span * (T + lim.jitter_s) + lim.speed_margin:
            return IMPLAUSIBLE_RANGE_RATE
        if abs((gap1 - gap0) - 0.5 * (rr0 + rr1) * T) > self._gap_rate_tolerance(T, max(abs(rr0), abs(rr1))):
            return IMPLAUSIBLE_RADAR_GAP
        return None

    def _gap_rate_tolerance(self, T: float, rate: float) -> float:
        # Trapezoid of a rate whose derivative (a relative acceleration) spans 2 * accel_span: error <= span T^2/4.
        lim = self.limits
        return lim.radar_margin + 0.25 * lim.accel_span * T * T + rate * lim.jitter_s

    # -- across messages, once per step -----------------------------------------------------------------------

    def cross_check(self, tracks: Mapping[Key, Track], retract: Callable[[Key, str], None]) -> None:
        """Run every cross-check that involves a sample not checked yet; ``retract(key, reason)`` each failure.

        Checks run in order and each sees the retractions of the ones before; a check that involves a track
        retracted in this step is skipped (its value is known to be wrong, blaming a partner would be a guess).
        """
        if not self.limits.enabled:
            return
        retracted: set[Key] = set()

        def fail(key: Key, reason: str) -> None:
            retracted.add(key)
            retract(key, reason)

        def due(*keys: Key) -> bool:
            ts = [tracks.get(key) for key in keys]
            return (all(t is not None and t.cur is not None for t in ts) and not retracted.intersection(keys)
                    and any(not t.checked for t in ts))  # type: ignore[union-attr]

        for pos_key, spd_key in self.pairs:
            if due(pos_key, spd_key) and not self._position_matches_speed(tracks[pos_key], tracks[spd_key]):
                fail(pos_key, IMPLAUSIBLE_POSITION)
                fail(spd_key, IMPLAUSIBLE_POSITION)
        if due(self.ego, self.ego_rate) and not self._ego_gap_matches_rate(tracks[self.ego], tracks[self.ego_rate]):
            fail(self.ego, IMPLAUSIBLE_RADAR_GAP)
        if due(self.pred_state, self.ego, self.ego_rate) and not self._range_rate_matches(
                tracks[self.pred_state], tracks[self.ego], tracks[self.ego_rate]):
            fail(self.pred_state, IMPLAUSIBLE_RANGE_RATE)
        if due(self.pred_position, self.own_position, self.ego) and not self._radar_matches_positions(
                tracks[self.pred_position], tracks[self.own_position], tracks[self.ego],
                tracks.get(self.pred_state)):
            fail(self.pred_position, IMPLAUSIBLE_RADAR_GAP)
        if self.k >= 2 and due(self.leader_position, self.pred_position) and not self._leader_ahead(
                tracks[self.leader_position], tracks[self.pred_position]):
            fail(self.leader_position, IMPLAUSIBLE_POSITION)
        for track in tracks.values():
            track.checked = True

    def _one_period_pair(self, a: Track, b: Track) -> float | None:
        """Sender time between the two samples of ``a`` (and of ``b``, sampled with it), or None if unknown."""
        if a.prev is None or b.prev is None or a.cur is None or b.cur is None:
            return None
        d = _counter_delta(a.cur, a.prev)
        if d == 0 or _counter_delta(b.cur, b.prev) != d:
            return None
        half = self.period_ns // 2
        T_ns = d * self.period_ns
        for x in (a, b):
            if abs((x.cur.at_ns - x.prev.at_ns) - T_ns) > half:  # type: ignore[union-attr]
                return None
        if abs(a.cur.at_ns - b.cur.at_ns) > half or abs(a.prev.at_ns - b.prev.at_ns) > half:
            return None
        return T_ns / 1e9

    def _position_matches_speed(self, pos: Track, spd: Track) -> bool:
        T = self._one_period_pair(pos, spd)
        if T is None or not (pos.cur.fresh_fix and pos.prev.fresh_fix):  # type: ignore[union-attr]
            return True
        dx = pos.cur.message.position - pos.prev.message.position  # type: ignore[union-attr]
        v0, v1 = spd.prev.message.speed, spd.cur.message.speed  # type: ignore[union-attr]
        lim = self.limits
        # Trapezoid of a speed whose derivative spans [accel_min, accel_max]: error <= span T^2 / 8.
        tol = lim.position_margin + lim.accel_span * T * T / 8.0 + lim.speed_margin * T
        return abs(dx - 0.5 * (v0 + v1) * T) <= tol

    def _ego_gap_matches_rate(self, ego: Track, rate: Track) -> bool:
        T = self._one_period_pair(ego, rate)
        if T is None:
            return True
        g0, g1 = ego.prev.message.radar_gap, ego.cur.message.radar_gap  # type: ignore[union-attr]
        r0, r1 = rate.prev.message.radar_range_rate, rate.cur.message.radar_range_rate  # type: ignore[union-attr]
        if _saturated_gap(g0) or _saturated_gap(g1) or _saturated_rate(r0) or _saturated_rate(r1):
            return True
        return abs((g1 - g0) - 0.5 * (r0 + r1) * T) <= self._gap_rate_tolerance(T, max(abs(r0), abs(r1)))

    def _range_rate_matches(self, pred: Track, ego: Track, rate: Track) -> bool:
        rr = rate.cur.message.radar_range_rate  # type: ignore[union-attr]
        if _saturated_rate(rr):
            return True
        lim = self.limits
        skew = _skew_s(pred, ego, rate)
        v_pred, a_pred = pred.cur.message.speed, pred.cur.message.accel  # type: ignore[union-attr]
        v_ego, a_ego = ego.cur.message.speed, ego.cur.message.accel  # type: ignore[union-attr]
        # samples up to ``skew + jitter`` apart: the relative speed moves by the relative acceleration meanwhile
        tol = lim.range_rate_margin + (abs(a_pred - a_ego) + 2 * lim.accel_margin) * (skew + lim.jitter_s)
        return abs(v_pred - (v_ego + rr)) <= tol

    def _radar_matches_positions(self, pred_pos: Track, own_pos: Track, ego: Track, pred_spd: Track | None) -> bool:
        gap = ego.cur.message.radar_gap  # type: ignore[union-attr]
        if _saturated_gap(gap):
            return True  # out of radar range, or in contact: the radar says nothing about the positions
        lim = self.limits
        v_ego = ego.cur.message.speed  # type: ignore[union-attr]
        v_pred = v_ego if pred_spd is None or pred_spd.cur is None else pred_spd.cur.message.speed  # type: ignore
        skew = _skew_s(pred_pos, own_pos, ego)
        tol = lim.gap_margin + (v_pred + v_ego + lim.accel_max * skew) * (skew + lim.jitter_s)
        x_pred = pred_pos.cur.message.position  # type: ignore[union-attr]
        x_own = own_pos.cur.message.position  # type: ignore[union-attr]
        return abs((x_pred - self.vehicle_length - x_own) - gap) <= tol

    def _leader_ahead(self, leader: Track, pred: Track) -> bool:
        # k - 1 cars of length L stand between the leader's and the predecessor's front bumpers (gaps >= 0).
        lim = self.limits
        skew = _skew_s(leader, pred)
        ahead = leader.cur.message.position - pred.cur.message.position  # type: ignore[union-attr]
        return ahead >= (self.k - 1) * self.vehicle_length - lim.gap_margin - lim.speed_max * (skew + lim.jitter_s)


def _skew_s(*tracks: Track) -> float:
    times = [t.cur.at_ns for t in tracks if t.cur is not None]
    return (max(times) - min(times)) / 1e9 if times else 0.0


def _saturated_gap(gap: float) -> bool:
    """Out of radar range, or in contact (the gap saturates at 0 m when cars touch or overlap in the SIL)."""
    return gap >= _GAP_SATURATED or gap <= _GAP_FLOOR


def _saturated_rate(rate: float) -> bool:
    return abs(rate) >= _RATE_SATURATED


@dataclass(frozen=True)
class ActuatorMonitorLimits:
    """Check of the actuator lag: ``a_next - u = rho (a - u)`` with ``rho = exp(-dt / tau_a)`` (eq. 6-9, exact for a
    command held over the step).

    ``rho`` is estimated by instrumental-variable least squares with forgetting: the instrument is the previous
    step's regressor, which is independent of the noise of the two accelerations in the current one (plain least
    squares would be biased towards 0 by the measurement noise, more so as the command feeds the noisy measured
    acceleration back). ``forgetting`` sets the memory (about ``1 / (1 - forgetting)`` steps); the estimate counts
    once ``|sum z x|`` reaches ``min_excitation`` (m/s^2)^2; an alarm needs it off the model's ``rho`` by more than
    ``rho_tolerance`` for ``persistence`` steps in a row (0.05 at tau_a = 0.4 s, dt = 0.1 s: a plant lag outside
    about 0.32 .. 0.53 s). Tuned on the SIL: no alarm with realistic noise (speed 0.01 m/s, acceleration
    0.05 m/s^2) in either controller, a 0.8 s lag caught in every Case 1/2 run; a manoeuvre with little
    excitation (small oscillations under SDHL) may leave a mismatch unseen.
    """

    forgetting: float = 0.95
    min_excitation: float = 5.0
    rho_tolerance: float = 0.05
    persistence: int = 10
    min_speed: float = 1.0  # m/s: below it the car may be held at rest, and the measured acceleration is 0


class ActuatorMonitor:
    """Compares the ego's measured acceleration with the first-order lag model the controller was built with.

    Feed it once per step with the acceleration measured when a command was sent, the one measured one period
    later, and the command; it never changes a command, it only raises ``alarm`` (and counts ``alarms``).
    """

    def __init__(self, tau_a: float, dt: float, limits: ActuatorMonitorLimits | None = None) -> None:
        self.limits = limits or ActuatorMonitorLimits()
        self.rho_model = math.exp(-dt / tau_a)
        self.dt = dt
        self._szx = 0.0
        self._szy = 0.0
        self._z: float | None = None
        self._off = 0
        self.alarm = False
        self.alarms = 0

    @property
    def rho(self) -> float | None:
        if abs(self._szx) < self.limits.min_excitation:
            return None
        return self._szy / self._szx

    @property
    def tau_estimate(self) -> float | None:
        rho = self.rho
        if rho is None or not 0.0 < rho < 1.0:
            return None
        return -self.dt / math.log(rho)

    def reset(self) -> None:
        """Forget the instrument (a gap in the data: the next update only primes it)."""
        self._z = None

    def update(self, a_then: float, a_now: float, command: float, speed: float) -> bool:
        lim = self.limits
        if not (math.isfinite(a_then) and math.isfinite(a_now) and math.isfinite(command)) or speed < lim.min_speed:
            self._z = None
            return self.alarm
        x, y = a_then - command, a_now - command
        z, self._z = self._z, x
        if z is None:
            return self.alarm
        self._szx = lim.forgetting * self._szx + z * x
        self._szy = lim.forgetting * self._szy + z * y
        rho = self.rho
        off = rho is not None and abs(rho - self.rho_model) > lim.rho_tolerance
        self._off = self._off + 1 if off else 0
        self.alarm = self._off >= lim.persistence
        if self.alarm:
            self.alarms += 1
        return self.alarm
