"""The controller node of one follower: frames in, one command per completed step out.

A plain object with time injected, so it runs without a bus and tests drive time explicitly:

    node = ControllerNode(follower_index=k)
    node.on_frame(msg, now_ns)        # decode, E2E and freshness bookkeeping, counted rejections
    frames = node.tick(now_ns)        # one control step: AccelCommand_k, ControllerStatus_k, VehiclePlan_k

Ages come from the injected monotonic ``now_ns`` of ``on_frame`` (never the frame's own timestamp): a signal
group is *stale* after ``stale_periods`` control periods and *lost* after ``lost_periods``.

Modes (DESIGN.md, "CAN"):

* ``SDHL`` -- leader, predecessor and ego data fresh: the compiled SMPC step.
* ``ACC`` -- leader or predecessor data stale, or the predecessor's own status (``ControllerStatus_{k-1}``, when
  fresh) says it is not in SDHL: own-radar constant-time-gap ACC with a larger gap. A follower whose predecessor
  no longer follows the leader must not keep closing on the leader through it.
* ``STOP`` -- ego sensors stale, or the solver failed ``stop_after_failures`` steps in a row: controlled stop.
  A stop caused by the solver is held until it has solved ``recover_after_successes`` steps in a row.

Fallbacks are not felt (:mod:`sdhl_runtime.fallback`): every ACC and STOP command, including the one of a single
failed solve, moves at most ``jerk_limit.jerk * dt`` (5 m/s^3 by default) from the last applied command, and ACC's
reference gap starts at the gap the car has when it enters ACC. After a fallback the command returns to the SMPC's
within the same limit (mode ``SDHL``, ``node.applied`` is :attr:`~sdhl_runtime.fallback.Applied.RETURN`) until it
reaches it; after that the SMPC's command is applied unchanged. ``node.applied`` says what each step applied,
``stats.applied`` counts the steps per kind and ``stats.shaped_at_ns`` lists the steps the limit governed.

The status frame carries the mode and the reason as fault flags; every mode change is recorded.

Safety layer (issue 13, :mod:`sdhl_runtime.safety`, on by default; ``safety=False`` switches it off): after the mode
logic, every command -- SDHL, the return, ACC and STOP alike -- passes :meth:`SafetyLayer.filter` with the radar gap,
ego speed and acceleration of the latest ``EgoSensors`` frame (its age on the node's clock added to the latency),
the predecessor's speed from ego speed + radar range rate, its V2V acceleration when fresh, and the last command
as ``u_prev`` (the largest command sent since that sample was taken, so the bound holds for a sample older than
one period). A command the layer cannot certify is replaced by the largest certified one, down to the emergency
capacity ``a_emergency`` (below the comfort bound ``a_min``: only the layer goes there); the command is then rounded
*down* to the bus's 0.01 m/s^2 step, so the rounding cannot undo the certificate, and the next step's fallback
shaper starts from it. ``stats.safety_interventions`` counts the steps it changed, by reason in
``stats.safety_reasons``; ``stats.safety_min_slack`` is the smallest certified slack (m) it saw. Without fresh ego
sensors (none yet, stale or lost: mode STOP) there is nothing current to certify with: the command passes (the
controlled stop is the reaction; a layer certifying on a 0.3-1 s old sample would brake at the capacity on every
sensor dropout at speed) and ``stats.safety_skipped`` counts the step. The lag the layer assumes is the model's
until the actuator monitor identifies a slower one; before any step has shown the actuator's lag at all, a
predecessor braking harder than ``a_min`` (V2V, or the radar's two-period slope without it) also gets the
certificate under ``SafetyParams.unverified_lag``, and the smaller command is sent (``stats.safety_unverified_lag``).
The layer's match rule brakes with a predecessor braking harder than ``a_min``: on its V2V acceleration only as far
as the radar confirms it (the last period's mean by ego speed + range rate, ``SafetyParams.match_tolerance``), so a
forged V2V brake from a car the radar sees cruising is not followed; on the radar's two-period slope without V2V.
The layer does not cover a controller that hangs (no step, no command: the actuator's own timeout must act) nor an
actuator that does not follow (docs/safety.md).

Beyond E2E, every frame the node uses passes the physical plausibility checks of
:mod:`sdhl_runtime.plausibility` (per frame on arrival, before the counter check; across messages once per step,
before the state is built). A frame that fails one is rejected and counted under a named reason
(``implausible_*``), like a frame that fails its CRC: ``received == accepted + ignored + sum(rejected)`` always.
The node also counts frames lost according to the counters (``stats.counter_gaps``, AUTOSAR's "OK, some lost"),
flags a step slower than ``timing.budget_ns`` (``DEADLINE_MISS``), discards a solve slower than
``timing.solve_timeout_ns`` or with a non-finite or out-of-bounds plan (a solver failure), and watches the
actuator lag with an :class:`~sdhl_runtime.plausibility.ActuatorMonitor` (``stats.actuator_alarms``).
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import can

import can_dbc
from can_dbc import (
    AccelCommand,
    ControllerStatus,
    EgoRangeRate,
    EgoSensors,
    Fault,
    LeaderPosition,
    LeaderRadar,
    LeaderState,
    Mode,
    VehiclePlan,
    VehiclePosition,
    VehicleState,
)

from .config import SdhlConfig
from .driver_model import WindowSlope
from .errors import ConfigError, FrameError
from .fallback import AccLaw, Applied, ControlledStop, FallbackShaper, JerkLimit, LeadAccelEstimate
from .plausibility import ActuatorMonitor, PlausibilityLimits, PlausibilityMonitor, Sample, Track
from .safety import LagTracker, Reason, SafetyDecision, SafetyLayer, SafetyParams
from .solver import DEFAULT_BUILD_DIR, Controller, StepResult
from .state import MAX_ABS_ACCEL, ControllerInput

_SOLVE_TIME_MAX_US = 1_000_000
# A leader whose frames are missing this long is taken to be another one when they return (a platoon re-formed
# behind a new lead car): the online estimate of the leader model restarts from the prior. Shorter outages (the
# fault campaign's 1-3 s losses) keep it.
ADAPT_RESET_S = 10.0
# The identified lag (docs/safety.md): a step counts as evidence only if the measured acceleration moved by two
# Accel steps, the command was this far from it (m/s^2), and its own lag is within this share of the estimate.
_LAG_MOVED = 0.02
_LAG_EXCITED = 1.0
_LAG_AGREE = 0.3
# Before the monitor has an estimate (its instrument is the previous step's regressor, so it needs two excited
# steps), a single step whose command is this far from the measured acceleration (m/s^2) is evidence on its own:
# its own lag, if the car is moving (docs/safety.md, "The first excited step").
_LAG_FIRST_EXCITED = 3.0
_COMMAND_DECIMALS = 2  # AccelDesired's step in sdhl.dbc is 0.01 m/s^2: what the actuator receives
_COMMAND_RESOLUTION = 10.0 ** -_COMMAND_DECIMALS
# Half the 0.01 step of Speed, Accel, RadarGap and RadarRangeRate in sdhl.dbc: the safety layer takes each sensor value
# at the unfavourable end of its quantisation interval (gap shorter, ego faster, predecessor slower), so that the
# rounding on the bus cannot eat into the certified margin (it cost up to 9 mm at 30 m/s in the SIL otherwise).
_SENSOR_HALF_STEP = 0.005
# m: below this certified slack an accepted command is rounded down too (rounding to nearest can cost ~3 mm)
_ROUNDING_SLACK = 0.01


def _round_down(u: float, floor_value: float) -> float:
    """``u`` down to the bus's 0.01 m/s^2 step (the 1e-6 absorbs binary residue: 0.57 stays 0.57), >= floor_value."""
    return max(math.floor(u / _COMMAND_RESOLUTION + 1e-6) * _COMMAND_RESOLUTION, floor_value)


@dataclass(frozen=True)
class NodeTiming:
    period_ns: int = 100_000_000  # the control step, dt
    stale_periods: int = 3
    lost_periods: int = 10
    budget_ns: int | None = None  # a step computing longer is flagged DEADLINE_MISS (None: not checked)
    solve_timeout_ns: int | None = None  # a solve taking longer is discarded as a solver failure (None: never)


@dataclass
class ModeChange:
    at_ns: int
    old: Mode
    new: Mode
    faults: Fault


@dataclass
class NodeStats:
    received: int = 0
    accepted: int = 0
    ignored: int = 0  # valid frames this node does not use (other followers' traffic, its own output)
    rejected: Counter = field(default_factory=Counter)
    steps: int = 0
    solver_failures: int = 0
    compute_ns: list[int] = field(default_factory=list)
    counter_gaps: int = 0  # frames missing between accepted counters (tolerated up to counter_max_delta - 1)
    retracted: int = 0  # frames accepted on arrival, then rejected by a cross-check (included in rejected)
    deadline_misses: int = 0
    solver_timeouts: int = 0
    actuator_alarms: int = 0  # steps in which the actuator monitor saw a lag unlike the model's
    applied: Counter = field(default_factory=Counter)  # steps per Applied value ("sdhl", "acc", "stop", "return")
    shaped_at_ns: list[int] = field(default_factory=list)  # now_ns of each step whose command the jerk limit governed
    safety_interventions: int = 0  # steps whose command the safety layer changed
    safety_reasons: Counter = field(default_factory=Counter)  # those steps by Reason value
    safety_emergency: int = 0  # steps the layer commanded below a_min (reason emergency or unsafe)
    safety_uncertified: int = 0  # steps whose command the layer could not certify (reason unsafe / invalid input)
    safety_skipped: int = 0  # steps with the layer on but no usable ego sensors to check with
    safety_min_slack: float = math.inf  # m: smallest certified slack (worst-case gap minus d0) of an applied command
    safety_assumed_lag: float = math.nan  # s: the largest actuator lag the layer assumed (model's unless identified)
    safety_unverified_lag: int = 0  # steps whose command the unverified lag lowered (docs/safety.md)


class ControllerNode:
    """Follower ``follower_index``'s controller on the CAN bus (SDHL or baseline MPC, ACC and stop fallbacks)."""

    def __init__(
        self,
        follower_index: int,
        config: SdhlConfig | None = None,
        build_dir: Path | str = DEFAULT_BUILD_DIR,
        controller: Controller | None = None,
        timing: NodeTiming | None = None,
        acc: AccLaw | None = None,
        stop: ControlledStop | None = None,
        stop_after_failures: int = 3,
        recover_after_successes: int = 10,
        counter_max_delta: int = 3,
        cpu_clock: Callable[[], int] = time.perf_counter_ns,
        plausibility: PlausibilityLimits | None = None,
        jerk_limit: JerkLimit | None = None,
        safety: SafetyParams | bool = True,
    ) -> None:
        if not 1 <= follower_index <= can_dbc.MAX_FOLLOWERS:
            raise FrameError("out_of_range", f"follower_index {follower_index} not in 1..{can_dbc.MAX_FOLLOWERS}")
        self.k = follower_index
        self.controller = controller or Controller(config or SdhlConfig(), build_dir=build_dir)
        self.config = self.controller.config
        self.timing = timing or NodeTiming(period_ns=round(self.config.vehicle.dt * 1e9))
        self.acc = acc or AccLaw(min_spacing=self.config.vehicle.desired_gap)
        self.stop = stop or ControlledStop()
        self.stop_after_failures = stop_after_failures
        self.recover_after_successes = recover_after_successes
        self.cpu_clock = cpu_clock
        self.encoder = can_dbc.Encoder()
        self.monitor = can_dbc.CounterMonitor(max_delta=counter_max_delta)
        self.stats = NodeStats()
        self.mode = Mode.SDHL
        self.faults = Fault.NONE
        self.mode_changes: list[ModeChange] = []
        self.last_result: StepResult | None = None
        self.last_input: ControllerInput | None = None  # the state of the last SMPC step (after all checks)
        self.last_command: float = 0.0  # the command sent last (before the encoder rounds it to the DBC's step)
        if jerk_limit is not None and not isinstance(jerk_limit, JerkLimit):
            raise ConfigError("jerk_limit", f"must be a JerkLimit (e.g. JerkLimit(jerk=5.0)), got {jerk_limit!r}")
        self.jerk_limit = jerk_limit or JerkLimit()
        vehicle = self.config.vehicle
        if isinstance(safety, bool):
            params = SafetyParams.from_config(self.config, dt=self.timing.period_ns / 1e9,
                                              sensor_step=2.0 * _SENSOR_HALF_STEP)
            self.safety: SafetyLayer | None = SafetyLayer(params) if safety else None
        elif isinstance(safety, SafetyParams):
            self.safety = SafetyLayer(safety)
        else:
            raise ConfigError("safety", f"must be True, False or a SafetyParams, got {safety!r}")
        # the emergency capacity the car behind must accept in this node's plan (whether or not this layer is on)
        self.a_emergency = (self.safety.params if self.safety is not None else SafetyParams()).a_emergency
        self.last_safety: SafetyDecision | None = None  # the layer's decision of the last step (None: not run)
        self._sent: deque[tuple[int, float]] = deque(maxlen=self.timing.stale_periods + 2)  # (tick ns, command)
        period_s = self.timing.period_ns / 1e9
        self.fallback = FallbackShaper(self.acc, self.stop, self.jerk_limit, period_s, vehicle.a_min, vehicle.a_max,
                                       resolution=_COMMAND_RESOLUTION)
        self.lead = LeadAccelEstimate(max_dt=1.5 * period_s)  # the predecessor's acceleration, for ACC
        self._lead_sample: Sample | None = None
        # the predecessor's braking from the radar alone (the slope of ego speed + range rate over two periods), for
        # the safety layer's unverified-lag rule when its V2V acceleration is missing (docs/safety.md)
        self.pred_slope = WindowSlope(window_s=2.0 * period_s, period_s=period_s, max_gap_s=1.5 * period_s)
        # the background HV's acceleration (the step's IN_A_HV): the slope of its speed, the leader's broadcast
        # speed plus its radar range rate, over the last driver_model.HV_ACCEL_WINDOW_S
        self.hv = WindowSlope(period_s=period_s, max_gap_s=(self.timing.stale_periods + 0.5) * period_s)
        self._hv_sample: Sample | None = None
        self._consecutive_failures = 0
        self._consecutive_successes = 0
        self._solver_stop = False
        self._rejected_since_status = False
        # which (type, index) this node listens to, and where each is kept
        pred = self.k - 1
        self._latest: dict[tuple[type, int | None], Track] = {}
        wanted: list[tuple[type, int | None]] = [
            (LeaderState, None), (LeaderRadar, None), (LeaderPosition, None),
            (EgoSensors, self.k), (EgoRangeRate, self.k), (VehiclePosition, self.k),
        ]
        if pred >= 1:
            wanted += [(VehicleState, pred), (VehiclePosition, pred), (VehiclePlan, pred), (ControllerStatus, pred)]
        for key in wanted:
            self._latest[key] = Track()
        self._groups: dict[str, tuple[tuple[type, int | None], ...]] = {
            "leader": ((LeaderState, None), (LeaderRadar, None), (LeaderPosition, None)),
            "predecessor": ((VehicleState, pred), (VehiclePosition, pred)) if pred >= 1 else (),
            "ego": ((EgoSensors, self.k), (EgoRangeRate, self.k), (VehiclePosition, self.k)),
        }
        self._ids_by_group = {
            g: tuple(can_dbc.frame_id(t, i) for t, i in keys) for g, keys in self._groups.items()
        }
        self._lost_groups: set[str] = set()
        vehicle = self.config.vehicle
        self.plausibility = PlausibilityMonitor(self.k, plausibility or PlausibilityLimits(), self.timing.period_ns,
                                                vehicle.vehicle_length, vehicle.a_min, vehicle.a_max,
                                                plan_a_min=min(self.a_emergency, vehicle.a_min))
        self.actuator_monitor = ActuatorMonitor(vehicle.tau_a, vehicle.dt)
        # the lag the layer assumes: the model's until the monitor identifies a slower actuator (never lowered)
        self.lag_tracker = LagTracker(self.safety.params) if self.safety is not None else None
        if self.safety is not None:
            self.stats.safety_assumed_lag = self.safety.tau_a
        # online adaptation (Controller.estimator): a period without a step is a gap in its samples, and a leader
        # lost for adapt_reset_periods is taken to be a new one (the estimate goes back to the prior)
        self._stepped_last_tick = False
        self._leader_lost_periods = 0
        self.adapt_reset_periods = round(ADAPT_RESET_S / period_s)
        self._last_counter: dict[int, int] = {}
        self._last_tick_ns: int | None = None
        self._monitored: Sample | None = None

    # -- receive ----------------------------------------------------------------------------------------------

    def _reject(self, reason: str) -> None:
        self.stats.rejected[reason] += 1
        self._rejected_since_status = True

    def on_frame(self, msg: can.Message, now_ns: int) -> None:
        """Take one received frame. Never raises for any frame content: each is accepted, ignored or counted."""
        self.stats.received += 1
        try:
            decoded = can_dbc.decode(msg)
        except FrameError as exc:
            self._reject(exc.reason)
            return
        except Exception:  # noqa: BLE001 - a decoder bug must not stop the controller; it is counted
            self._reject("decode_error")
            return
        message = decoded.message
        key = (type(message), getattr(message, "index", None))
        track = self._latest.get(key)
        if track is None:
            self.stats.ignored += 1
            return
        # Plausibility first: a rejected frame must not consume its counter value, or an attacker's frame would
        # make the genuine one that follows it with the same counter look like a repetition.
        problem = self.plausibility.check_frame(message, now_ns, track.cur)
        if isinstance(message, (LeaderState, VehicleState)):
            problem = self._across_rejected(track, message, now_ns, problem)
            track.failed = None if problem is None else Sample(message, now_ns, decoded.counter)
        if problem is None:
            problem = self.monitor.check(decoded.frame_id, decoded.counter)
        if problem is not None:
            self._reject(problem)
            return
        last = self._last_counter.get(decoded.frame_id)
        if last is not None:
            self.stats.counter_gaps += max((decoded.counter - last) % can_dbc.COUNTER_MODULO - 1, 0)
        self._last_counter[decoded.frame_id] = decoded.counter
        position = getattr(message, "position", None)
        fresh_fix = position is None or track.cur is None or position != track.cur.message.position  # type: ignore
        track.push(Sample(message, now_ns, decoded.counter, fresh_fix))
        self.stats.accepted += 1

    def _across_rejected(self, track: Track, message: object, now_ns: int, problem: str | None) -> str | None:
        """A V2V motion frame compared with an accepted one older than ``stale_periods`` (the message is stale:
        its frames have been failing), right after a frame of the same sender that failed its motion check, must
        agree with that frame too (the same check, one period apart). The check against the old accepted frame
        widens with the gap (``PlausibilityLimits.jerk_max``), so after about a second it would pass a forgery
        again and bring the node back to SDHL on it. A single bad frame (a glitch) is not held against the next
        one: that is compared with the accepted frame two periods back, tightly enough. Gaps without a failure
        (lost frames) and a genuine sender next to an injected forgery or a replay are checked as before."""
        if problem is not None or track.failed is None or track.cur is None:
            return problem
        if now_ns - track.cur.at_ns <= self.timing.stale_periods * self.timing.period_ns:
            return None
        return self.plausibility.check_frame(message, now_ns, track.failed)

    def _retract(self, key: tuple[type, int | None], reason: str) -> None:
        """A frame accepted on arrival failed a cross-check: fall back to the previous sample, count it rejected,
        and hold the message non-fresh for ``stale_periods``."""
        self._latest[key].retract(self._now_ns + self.timing.stale_periods * self.timing.period_ns)
        self.stats.accepted -= 1
        self.stats.retracted += 1
        self._reject(reason)

    # -- freshness --------------------------------------------------------------------------------------------

    def _age_periods(self, key: tuple[type, int | None], now_ns: int) -> float:
        track = self._latest[key]
        at = track.at_ns
        age = float("inf") if at is None else (now_ns - at) / self.timing.period_ns
        return max(age, self.timing.stale_periods) if track.held(now_ns) else age

    def _predecessor_degraded(self, now_ns: int) -> bool:
        """The predecessor's fresh status says it is not in SDHL (no status, or a stale one, says nothing)."""
        if self.k == 1:
            return False
        key = (ControllerStatus, self.k - 1)
        status = self._latest[key].message
        return (status is not None and self._age_periods(key, now_ns) < self.timing.stale_periods
                and status.mode != Mode.SDHL)  # type: ignore[attr-defined]

    def _group_state(self, group: str, now_ns: int) -> str:
        """'fresh', 'stale' or 'lost' for a signal group (the worst of its messages)."""
        keys = self._groups[group]
        if not keys:
            return "fresh"
        worst = max(self._age_periods(k, now_ns) for k in keys)
        if worst >= self.timing.lost_periods:
            state = "lost"
        elif worst >= self.timing.stale_periods:
            state = "stale"
        else:
            state = "fresh"
        if state == "lost" and group not in self._lost_groups:
            # the sender's counter may be anywhere after an outage (a restart begins at 0 again): the first frame
            # after it starts a fresh count
            for fid in self._ids_by_group[group]:
                self.monitor.reset(fid)
                self._last_counter.pop(fid, None)
            self._lost_groups.add(group)
        elif state != "lost":
            self._lost_groups.discard(group)
        return state

    # -- the step ---------------------------------------------------------------------------------------------

    def _state(self) -> ControllerInput:
        L = self._latest
        ls: LeaderState = L[(LeaderState, None)].message  # type: ignore[assignment]
        lr: LeaderRadar = L[(LeaderRadar, None)].message  # type: ignore[assignment]
        lp: LeaderPosition = L[(LeaderPosition, None)].message  # type: ignore[assignment]
        ego: EgoSensors = L[(EgoSensors, self.k)].message  # type: ignore[assignment]
        own: VehiclePosition = L[(VehiclePosition, self.k)].message  # type: ignore[assignment]
        length = self.config.vehicle.vehicle_length
        if self.k == 1:
            return ControllerInput(1, ego.speed, ego.accel, ls.speed, ls.accel, ego.radar_gap, lr.radar_gap,
                                   lr.radar_range_rate, ls.speed, ls.accel, ego.radar_gap, hv_accel=self.hv_accel)
        ps: VehicleState = L[(VehicleState, self.k - 1)].message  # type: ignore[assignment]
        plan_slot = L[(VehiclePlan, self.k - 1)]
        plan: tuple[float, ...] = ()
        if plan_slot.message is not None and plan_slot.at_ns is not None and self._plan_fresh:
            plan = plan_slot.message.accels  # type: ignore[attr-defined]
        gap_to_leader = lp.position - length - own.position
        return ControllerInput(self.k, ego.speed, ego.accel, ls.speed, ls.accel, max(gap_to_leader, 0.0),
                               lr.radar_gap, lr.radar_range_rate, ps.speed, ps.accel, ego.radar_gap, plan,
                               self.hv_accel)

    def tick(self, now_ns: int) -> list[can.Message]:
        """One control step at ``now_ns``: returns the command, status and plan frames to send."""
        t0 = self.cpu_clock()
        self._now_ns = now_ns
        self.plausibility.cross_check(self._latest, self._retract)
        self._watch_actuator()
        self._watch_lead()
        self._watch_hv()
        self._last_tick_ns = now_ns
        leader = self._group_state("leader", now_ns)
        pred = self._group_state("predecessor", now_ns)
        ego = self._group_state("ego", now_ns)
        self._plan_fresh = (self.k > 1 and self._age_periods((VehiclePlan, self.k - 1), now_ns)
                            < self.timing.stale_periods)
        if pred == "fresh" and self._predecessor_degraded(now_ns):
            pred = "degraded"
        faults = Fault.NONE
        if leader != "fresh":
            faults |= Fault.LEADER_LOST
        if pred != "fresh":
            faults |= Fault.PREDECESSOR_LOST
        if ego != "fresh":
            faults |= Fault.EGO_LOST
        vmin, vmax = self.config.vehicle.a_min, self.config.vehicle.a_max
        plan: tuple[float, ...] = ()
        result: StepResult | None = None
        stepped = False
        self._leader_lost_periods = 0 if leader == "fresh" else self._leader_lost_periods + 1
        if self._leader_lost_periods == self.adapt_reset_periods:
            self.controller.reset_adaptation()
        ego_msg = self._latest[(EgoSensors, self.k)].message
        rr_msg = self._latest[(EgoRangeRate, self.k)].message
        shaper = self.fallback
        last = round(self.last_command, _COMMAND_DECIMALS)  # a shaped command starts from what the actuator got
        if ego != "fresh" or ego_msg is None or rr_msg is None:
            mode = Mode.STOP
            speed = ego_msg.speed if ego_msg is not None else float("nan")  # type: ignore[attr-defined]
            command = shaper.stop(last, speed)
        elif leader != "fresh" or pred != "fresh":
            mode = Mode.ACC
            command = shaper.acc(last, ego_msg.speed, ego_msg.radar_gap, rr_msg.radar_range_rate, self.lead.value)
        else:
            try:
                state = self._state().validate()
            except Exception:  # noqa: BLE001 - implausible combination of values: treat as a solver fault
                result = None
                ok = False
            else:
                if not self._stepped_last_tick:
                    self.controller.interrupt()
                stepped = True
                s0 = self.cpu_clock()
                result = self.controller.step(state)
                solve_ns = self.cpu_clock() - s0
                ok = self._usable(result, vmin, vmax)
                timeout = self.timing.solve_timeout_ns
                if ok and timeout is not None and solve_ns > timeout:
                    # a plan that comes too late is not applied: the step counts as a solver failure
                    self.stats.solver_timeouts += 1
                    ok = False
                if ok:
                    self.last_input = state
            if ok:
                self._consecutive_failures = 0
                self._consecutive_successes += 1
            else:
                self.stats.solver_failures += 1
                self._consecutive_failures += 1
                self._consecutive_successes = 0
                faults |= Fault.SOLVER_FAULT
            if self._consecutive_failures >= self.stop_after_failures:
                self._solver_stop = True
            elif self._solver_stop and self._consecutive_successes >= self.recover_after_successes:
                self._solver_stop = False
            if self._solver_stop:
                mode = Mode.STOP
                faults |= Fault.SOLVER_FAULT
                command = shaper.stop(last, ego_msg.speed)
            elif ok and result is not None:
                mode = Mode.SDHL
                command = shaper.sdhl(last, result.u0)  # unchanged, or the return to it after a fallback
                plan = shaper.plan(command, result.U[:can_dbc.PLAN_LENGTH])
            else:
                # One failed step: own-radar ACC, said in the status. The same law as the solver's own fallback
                # (which has no history), applied with this node's: its last command and ACC reference gap.
                mode = Mode.ACC
                command = shaper.acc(last, ego_msg.speed, ego_msg.radar_gap, rr_msg.radar_range_rate,
                                     self.lead.value)
        if not math.isfinite(command):  # never reached by the laws above; a last guard, said in the status
            faults |= Fault.SOLVER_FAULT
            command = shaper.stop(last, float("nan"))
        command = min(max(command, vmin), vmax)  # a controller never emits a command outside its bounds
        jerk = self.config.vehicle.jerk_limit(ego_msg.speed) if ego_msg is not None else None
        if jerk is not None:
            # limits profile iso15622: its speed-dependent bounds and jerk limit on every command sent (the safety
            # layer below may still brake harder: an emergency is not a comfort case)
            lo, hi = self.config.vehicle.command_bounds(ego_msg.speed)
            step = jerk * self.timing.period_ns * 1e-9
            command = min(max(min(max(command, last - step), last + step), lo), hi)
        if self.safety is not None:
            command, plan = self._safe(command, plan, now_ns, ego)
        self._stepped_last_tick = stepped
        self.last_result = result
        self.last_command = command
        self._sent.append((now_ns, command))
        applied = shaper.applied
        self.stats.applied[applied.value] += 1
        if applied.shaped:
            self.stats.shaped_at_ns.append(now_ns)
        if self._rejected_since_status:
            faults |= Fault.FRAME_REJECTED
            self._rejected_since_status = False
        if mode != self.mode:
            self.mode_changes.append(ModeChange(now_ns, self.mode, mode, faults))
            self.mode = mode
        compute_ns = self.cpu_clock() - t0
        if self.timing.budget_ns is not None and compute_ns > self.timing.budget_ns:
            faults |= Fault.DEADLINE_MISS
            self.stats.deadline_misses += 1
        self.faults = faults
        self.stats.steps += 1
        self.stats.compute_ns.append(compute_ns)
        solve_us = min(int(compute_ns // 1000), _SOLVE_TIME_MAX_US)
        enc = self.encoder
        return [
            enc.encode(AccelCommand(self.k, round(command, _COMMAND_DECIMALS), mode)),
            enc.encode(ControllerStatus(self.k, mode, faults, solve_us)),
            enc.encode(VehiclePlan(self.k, tuple(plan))),
        ]

    _plan_fresh = False
    _now_ns = 0

    def _safe(self, command: float, plan: tuple[float, ...], now_ns: int, ego_state: str
              ) -> tuple[float, tuple[float, ...]]:
        """The safety layer on ``command`` (in the comfort bounds): the command to send, in [a_emergency, a_max],
        rounded down to the bus's step, and the plan with its first entry the command actually sent."""
        layer = self.safety
        assert layer is not None
        st = self.stats
        ego_track = self._latest[(EgoSensors, self.k)]
        rr_track = self._latest[(EgoRangeRate, self.k)]
        ego: EgoSensors | None = ego_track.message  # type: ignore[assignment]
        rr: EgoRangeRate | None = rr_track.message  # type: ignore[assignment]
        if ego is None or rr is None or ego_track.at_ns is None or rr_track.at_ns is None or ego_state != "fresh":
            st.safety_skipped += 1
            self.last_safety = None
            return command, plan
        age = max(now_ns - ego_track.at_ns, 0) / 1e9
        # the range rate's sample may be older than the gap's: the predecessor may have braked meanwhile
        v_pred_age = max(ego_track.at_ns - rr_track.at_ns, 0) / 1e9
        a_pred = math.nan
        key = (LeaderState, None) if self.k == 1 else (VehicleState, self.k - 1)
        pred_msg = self._latest[key].message
        if pred_msg is not None and self._age_periods(key, now_ns) < self.timing.stale_periods:
            a_pred = pred_msg.accel  # type: ignore[attr-defined]
        # u_prev bounds what the actuator holds from the sample instant on: the command acting then and every later one
        sampled = ego_track.at_ns
        u_prev = self.last_command
        for at, c in reversed(self._sent):
            if c > u_prev:
                u_prev = c
            if at <= sampled:
                break
        h = _SENSOR_HALF_STEP
        inputs = (max(ego.radar_gap - h, 0.0), ego.speed + h, ego.accel + h,
                  max(ego.speed + rr.radar_range_rate - 2.0 * h, 0.0), a_pred)
        # the predecessor's braking: its V2V acceleration when fresh, else the radar's two-period slope
        braking = a_pred if math.isfinite(a_pred) else self.pred_slope.value
        braking = math.nan if braking is None else braking
        matched = self._confirmed_braking(a_pred, braking)
        d = layer.filter(command, *inputs, u_prev=u_prev, age=age, v_pred_age=v_pred_age, braking=matched)
        # Before any excited step has shown the actuator's lag, a predecessor braking harder than the comfort bound
        # (by V2V, or by the radar when V2V is missing) is met as if the actuator were as slow as unverified_lag:
        # the smaller command of the two certificates (docs/safety.md, "Before the lag is seen")
        tracker = self.lag_tracker
        if tracker is not None and not tracker.verified and layer.params.unverified_lag > layer.tau_a:
            if braking < layer.params.a_min:
                slow = layer.filter(command, *inputs, u_prev=u_prev, age=age, v_pred_age=v_pred_age,
                                    tau=layer.params.unverified_lag, braking=matched)
                if slow.u < d.u:
                    d = slow
                    st.safety_unverified_lag += 1
        self.last_safety = d
        if not d.intervened:
            if d.certified and d.slack < st.safety_min_slack:
                st.safety_min_slack = d.slack
            if d.slack >= _ROUNDING_SLACK:
                return command, plan  # rounding to nearest costs < 3 mm of slack (docs/safety.md)
            command = _round_down(command, layer.params.a_emergency)
            return command, ((command,) + tuple(plan[1:])) if plan else plan
        # down to the bus's step (toward braking), never below the capacity: a smaller command is certified too
        u = min(_round_down(d.u, layer.params.a_emergency), layer.params.a_max)
        # a certified change below the bus's step (an interior-point solver's -4.9999999 against the comfort cap of
        # -5) sends the candidate's frame rounded down, as without the change: it is not counted as an intervention
        if not (d.certified and u == _round_down(command, layer.params.a_emergency)):
            st.safety_interventions += 1
            st.safety_reasons[d.reason.value] += 1
            if u < self.config.vehicle.a_min:
                st.safety_emergency += 1
        if d.certified:
            if d.slack < st.safety_min_slack:
                st.safety_min_slack = d.slack
        elif d.reason in (Reason.UNSAFE, Reason.INVALID_INPUT):
            st.safety_uncertified += 1
        if plan:
            plan = (u,) + tuple(plan[1:])
        return u, plan

    def _confirmed_braking(self, a_pred: float, braking: float) -> float:
        """The braking the match rule follows: a V2V reading only as far as the radar confirms it (the last
        period's mean acceleration plus ``match_tolerance``; NaN while the radar has no period yet); the radar's
        own slope when V2V is missing. The unverified-lag rule's trigger keeps the unconfirmed ``braking``: it
        only certifies with a slower lag, it never brakes harder than that certificate needs."""
        if not math.isfinite(a_pred):
            return braking
        rate = self.pred_slope.last_rate  # the predecessor's mean acceleration over the last period, by the radar
        assert self.safety is not None
        return math.nan if rate is None else max(a_pred, rate - self.safety.params.match_tolerance)

    def _watch_hv(self) -> None:
        """Feed the HV's speed (leader speed + its radar range rate) to its slope once per new leader radar sample."""
        cur = self._latest[(LeaderRadar, None)].cur
        ls = self._latest[(LeaderState, None)].message
        if cur is None or ls is None or cur is self._hv_sample:
            return
        self._hv_sample = cur
        self.hv.update(cur.at_ns / 1e9, ls.speed + cur.message.radar_range_rate)  # type: ignore[attr-defined]

    @property
    def hv_accel(self) -> float:
        """The HV's measured acceleration for the step: the slope, 0 until its window is full, within the
        inputs' range."""
        value = self.hv.value
        return 0.0 if value is None else min(max(value, -MAX_ABS_ACCEL), MAX_ABS_ACCEL)

    def _watch_lead(self) -> None:
        """Feed the predecessor-acceleration estimate (ACC's feedforward) once per new range-rate sample."""
        cur = self._latest[(EgoRangeRate, self.k)].cur
        ego = self._latest[(EgoSensors, self.k)].message
        if cur is None or ego is None or cur is self._lead_sample:
            return
        self._lead_sample = cur
        self.lead.update(cur.at_ns / 1e9, cur.message.radar_range_rate, ego.accel)  # type: ignore[attr-defined]
        self.pred_slope.update(cur.at_ns / 1e9, ego.speed + cur.message.radar_range_rate)  # type: ignore[attr-defined]

    @property
    def applied(self) -> Applied:
        """What the last step applied: the SMPC's command unchanged, ACC, STOP, or the return to SDHL."""
        return self.fallback.applied

    @staticmethod
    def _usable(result: StepResult, vmin: float, vmax: float) -> bool:
        """An ``ok`` result whose whole input sequence is finite and inside the bounds (what is broadcast)."""
        if not result.ok:
            return False
        eps = 1e-6
        return all(math.isfinite(u) and vmin - eps <= u <= vmax + eps for u in result.U[:can_dbc.PLAN_LENGTH]) \
            and math.isfinite(result.u0) and vmin - eps <= result.u0 <= vmax + eps

    def _watch_actuator(self) -> None:
        """Feed the actuator monitor once per new ego sample: measured acceleration one period after a command."""
        track = self._latest[(EgoSensors, self.k)]
        cur, prev = track.cur, track.prev
        if cur is None or prev is None or cur is self._monitored or self._last_tick_ns is None:
            return
        self._monitored = cur
        one_period = abs((cur.at_ns - prev.at_ns) - self.timing.period_ns) <= self.timing.period_ns // 4
        if not (one_period and (cur.counter - prev.counter) % can_dbc.COUNTER_MODULO == 1
                and prev.at_ns <= self._last_tick_ns < cur.at_ns):
            self.actuator_monitor.reset()
            return
        old: EgoSensors = prev.message  # type: ignore[assignment]
        new: EgoSensors = cur.message  # type: ignore[assignment]
        if self.actuator_monitor.update(old.accel, new.accel, self.last_command, min(old.speed, new.speed)):
            self.stats.actuator_alarms += 1
        if self.safety is not None and self.lag_tracker is not None:
            # a plant slower than the model, once identified, is what the layer certifies against (docs/safety.md);
            # an actuator that does not respond at all (rho >= 1: no finite lag) is the monitor's alarm, not a lag
            tau = self.safety.assume_lag(self.lag_tracker.update(
                self._lag_evidence(old.accel, new.accel, self.last_command, min(old.speed, new.speed))))
            if tau > self.stats.safety_assumed_lag:
                self.stats.safety_assumed_lag = tau

    def _lag_evidence(self, a_then: float, a_now: float, command: float, speed: float = math.inf) -> float | None:
        """The lag this step supports, or None. The step must have moved the measured acceleration (a frozen sensor
        is not a slow actuator) and be excited (``|a - u|`` >= 1 m/s^2). Then: the monitor's estimate, if the
        step's own lag agrees with it within 30 % (the monitor's memory may still hold data from before a fault);
        before the monitor has one, the step's own lag, if the step is strongly excited (``|a - u|`` >= 3 m/s^2)
        and the car moves (at rest the measured acceleration is 0 whatever the actuator does). The first step of
        a hard brake then identifies the lag one period before the monitor can, which is the period that decides
        an emergency stop behind a predecessor braking at -8 m/s^2 (docs/safety.md)."""
        est = self.actuator_monitor.tau_estimate
        x, y = a_then - command, a_now - command
        if abs(a_now - a_then) < _LAG_MOVED or abs(x) < _LAG_EXCITED:
            return None
        rho = y / x
        if not 0.0 < rho < 1.0:
            return None
        tau = -self.config.vehicle.dt / math.log(rho)
        if est is None:
            first = abs(x) >= _LAG_FIRST_EXCITED and speed >= self.actuator_monitor.limits.min_speed
            return tau if first else None
        return est if abs(tau - est) <= _LAG_AGREE * est else None

    @property
    def rejected(self) -> dict[str, int]:
        return dict(self.stats.rejected)
