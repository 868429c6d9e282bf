"""The controller node without a bus: injected time, E2E and freshness, modes, counted rejections, runners."""

from __future__ import annotations

import math
import random

import can
import pytest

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
from sdhl_runtime import ControllerNode
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.fallback import Applied, JerkLimit
from sdhl_runtime.node import NodeTiming
from sdhl_runtime.runner import RealtimeRunner
from sdhl_runtime.solver import Controller
from sdhl_runtime.plausibility import PlausibilityLimits
from sdhl_runtime.safety import SafetyParams

from _seams import ManualClock, ScriptedController
from _solvers import ensure

PERIOD = 100_000_000


@pytest.fixture(scope="module")
def build_dir():
    return ensure(SdhlConfig())


class Platoon:
    """Frames of a steady platoon at 17 m/s, with an encoder per sender so counters roll as on a real bus."""

    def __init__(self, k: int = 2, v: float = 17.0) -> None:
        self.k = k
        self.enc = can_dbc.Encoder()
        self.v = v
        d = SdhlConfig().driver  # the leader at the driver model's equilibrium gap for v
        self.leader_gap = d.s_c * (math.atanh(2.0 * v / d.v0 - math.tanh(d.alpha)) + d.alpha)

    def leader(self) -> list[can.Message]:
        e = self.enc
        return [e.encode(LeaderState(self.v, 0.0)), e.encode(LeaderRadar(round(self.leader_gap, 2), 0.0)),
                e.encode(LeaderPosition(1000.0))]

    def predecessor(self) -> list[can.Message]:
        e, p = self.enc, self.k - 1
        if p < 1:
            return []
        return [e.encode(VehicleState(p, self.v, 0.0)), e.encode(VehiclePosition(p, 1000.0 - 19.5 * p)),
                e.encode(VehiclePlan(p, (0.0, 0.0)))]

    def ego(self, gap: float = 15.0) -> list[can.Message]:
        e, k = self.enc, self.k
        return [e.encode(EgoSensors(k, self.v, 0.0, gap)), e.encode(EgoRangeRate(k, 0.0)),
                e.encode(VehiclePosition(k, 1000.0 - 19.5 * k))]

    def all(self) -> list[can.Message]:
        return self.leader() + self.predecessor() + self.ego()


def feed(node: ControllerNode, frames: list[can.Message], now: int) -> None:
    for f in frames:
        node.on_frame(f, now)


def outputs(frames: list[can.Message]) -> dict[type, object]:
    return {type(d.message): d.message for d in map(can_dbc.decode, frames)}


def test_the_package_exports_resolve_and_nothing_else_does():
    """Every name of ``sdhl_runtime.__all__`` resolves (the lazy ones too); a name it does not export is an
    AttributeError, not a half-working lazy import (``ControllerState`` was one)."""
    import sdhl_runtime

    for name in sdhl_runtime.__all__:
        assert getattr(sdhl_runtime, name) is not None, name
    assert sdhl_runtime.ControllerNode is ControllerNode
    with pytest.raises(AttributeError):
        sdhl_runtime.ControllerState  # noqa: B018


def test_steady_platoon_runs_sdhl_and_broadcasts_plan(build_dir):
    node = ControllerNode(follower_index=2, build_dir=build_dir)
    p = Platoon(2)
    for n in range(5):
        feed(node, p.all(), n * PERIOD)
        out = outputs(node.tick(n * PERIOD))
    cmd, status, plan = out[AccelCommand], out[ControllerStatus], out[VehiclePlan]
    assert cmd.mode == Mode.SDHL and status.mode == Mode.SDHL and status.faults == Fault.NONE
    assert abs(cmd.accel) < 0.05  # equilibrium: (almost) nothing to do
    assert len(plan.accels) == can_dbc.PLAN_LENGTH
    assert node.stats.rejected == {} and node.stats.accepted == 5 * 9


def test_leader_loss_switches_to_acc_within_three_periods_and_back(build_dir):
    node = ControllerNode(follower_index=1, build_dir=build_dir)
    p = Platoon(1)
    n = 0
    for n in range(10):
        feed(node, p.all(), n * PERIOD)
        node.tick(n * PERIOD)
    last_leader = n
    switched = None
    for n in range(10, 30):  # the leader falls silent; ego sensors keep coming
        feed(node, p.ego(), n * PERIOD)
        out = outputs(node.tick(n * PERIOD))
        if out[AccelCommand].mode == Mode.ACC and switched is None:
            switched = n
            assert out[ControllerStatus].faults & Fault.LEADER_LOST
    assert switched is not None and switched - last_leader <= 3
    for n in range(30, 33):
        feed(node, p.all(), n * PERIOD)  # it returns, after an outage longer than 'lost': counters re-sync
        out = outputs(node.tick(n * PERIOD))
    assert out[AccelCommand].mode == Mode.SDHL
    assert node.stats.rejected.get("counter_jump", 0) == 0
    assert [(c.old, c.new) for c in node.mode_changes] == [(Mode.SDHL, Mode.ACC), (Mode.ACC, Mode.SDHL)]


def test_ego_sensor_loss_commands_a_controlled_stop(build_dir):
    node = ControllerNode(follower_index=2, build_dir=build_dir)
    p = Platoon(2)
    for n in range(5):
        feed(node, p.all(), n * PERIOD)
        node.tick(n * PERIOD)
    for n in range(5, 14):  # stale after 3 periods, then the stop's deceleration reached at 5 m/s^3 (0.6 s)
        feed(node, p.leader() + p.predecessor(), n * PERIOD)
        out = outputs(node.tick(n * PERIOD))
    assert out[AccelCommand].mode == Mode.STOP
    assert out[ControllerStatus].faults & Fault.EGO_LOST
    assert out[AccelCommand].accel == pytest.approx(node.stop.decel)


def scripted_node(build_dir, k: int = 1, clock: ManualClock | None = None, **kw) -> ControllerNode:
    """A node whose controller is a :class:`ScriptedController` (a slow or failed step on demand)."""
    ctrl = ScriptedController(Controller(SdhlConfig(), build_dir=build_dir), clock)
    if clock is not None:
        kw["cpu_clock"] = clock
    return ControllerNode(follower_index=k, controller=ctrl, **kw)


def test_solver_failures_fall_back_then_stop_then_recover(build_dir):
    node = scripted_node(build_dir)
    p = Platoon(1)
    n = 0

    def run(steps: int) -> list[dict]:
        nonlocal n
        seen = []
        for _ in range(steps):
            feed(node, p.all(), n * PERIOD)
            seen.append(outputs(node.tick(n * PERIOD)))
            n += 1
        return seen

    run(3)
    node.controller.fail = True  # the solver reports a numerical failure
    first, second, third = run(3)
    assert first[AccelCommand].mode == Mode.ACC and first[ControllerStatus].faults & Fault.SOLVER_FAULT
    assert third[AccelCommand].mode == Mode.STOP
    node.controller.fail = False
    after = run(node.recover_after_successes + 1)
    assert after[0][AccelCommand].mode == Mode.STOP  # held until the solver has proven itself again
    assert after[-1][AccelCommand].mode == Mode.SDHL
    for out in first, second, third, *after:
        assert -5.0 <= out[AccelCommand].accel <= 3.0


def test_replayed_and_corrupted_frames_are_counted_not_used(build_dir):
    node = ControllerNode(follower_index=1, build_dir=build_dir)
    p = Platoon(1)
    frames = p.all()
    feed(node, frames, 0)
    feed(node, frames, PERIOD // 2)  # the same frames again: repeated counters
    bad = can.Message(arbitration_id=frames[0].arbitration_id, data=bytes([frames[0].data[0] ^ 1]) +
                      bytes(frames[0].data[1:]), is_extended_id=False)
    node.on_frame(bad, PERIOD // 2)
    assert node.stats.rejected["repeated_counter"] == len(frames)
    assert node.stats.rejected["bad_crc"] == 1
    out = outputs(node.tick(PERIOD))
    assert out[ControllerStatus].faults & Fault.FRAME_REJECTED


def test_ten_thousand_random_frames_never_raise_and_are_all_accounted(build_dir):
    node = ControllerNode(follower_index=2, build_dir=build_dir)
    p = Platoon(2)
    rnd = random.Random(7)
    valid = [f for _ in range(40) for f in p.all()]
    ids = list(can_dbc.frame_ids())
    for i in range(10_000):
        kind = rnd.random()
        if kind < 0.25:
            msg = rnd.choice(valid)  # replays: accepted once, then repeated, old or jumping counters
        elif kind < 0.5:
            f = rnd.choice(valid)
            data = bytearray(f.data)
            data[rnd.randrange(8)] ^= 1 << rnd.randrange(8)
            msg = can.Message(arbitration_id=f.arbitration_id, data=data, is_extended_id=False)
        elif kind < 0.75:
            n = rnd.randrange(0, 9)
            msg = can.Message(arbitration_id=rnd.choice(ids), data=bytes(rnd.randrange(256) for _ in range(n)),
                              is_extended_id=False)
        else:
            ext = rnd.random() < 0.1
            msg = can.Message(arbitration_id=rnd.randrange(1 << (29 if ext else 11)), is_extended_id=ext,
                              is_remote_frame=rnd.random() < 0.05, data=bytes(rnd.randrange(256) for _ in range(8)))
        node.on_frame(msg, i * 1000)
        if i % 100 == 0:
            for out in node.tick(i * 1000):
                d = can_dbc.decode(out)
                if isinstance(d.message, AccelCommand):
                    assert -5.0 <= d.message.accel <= 3.0
    st = node.stats
    assert st.received == 10_000
    assert st.accepted + st.ignored + sum(st.rejected.values()) == st.received
    assert set(st.rejected) <= set(can_dbc.REJECT_REASONS)


# --- fallbacks that are not felt (issue 12, item 4) -----------------------------------------------------------

STEP = JerkLimit().jerk * PERIOD / 1e9  # 0.5 m/s^2: the most a shaped command moves in one step


class Drive:
    """A node fed a platoon's frames at injected times, recording every command, mode and what was applied."""

    def __init__(self, node: ControllerNode, platoon: Platoon) -> None:
        self.node, self.p, self.n = node, platoon, 0
        self.seen: list[tuple[float, Mode, Applied, tuple[float, ...]]] = []

    def run(self, steps: int, frames=None) -> list[tuple[float, Mode, Applied, tuple[float, ...]]]:
        out = []
        for _ in range(steps):
            now = self.n * PERIOD
            feed(self.node, (frames or self.p.all)(), now)
            o = outputs(self.node.tick(now))
            cmd = o[AccelCommand]
            assert cmd.accel == pytest.approx(self.node.last_command, abs=0.005)
            assert -5.0 <= cmd.accel <= 3.0  # the bounds always hold
            out.append((cmd.accel, cmd.mode, self.node.applied, o[VehiclePlan].accels))
            self.n += 1
        self.seen += out
        return out

    def steps(self) -> list[float]:
        """|change| of the command (as sent) into each step whose command the jerk limit governed."""
        u = [s[0] for s in self.seen]
        return [abs(u[i] - u[i - 1]) for i in range(1, len(u)) if self.seen[i][2].shaped]


@pytest.mark.parametrize("v", [15.0, 17.0])
def test_one_failed_solve_at_a_platoon_gap_moves_the_command_by_at_most_jerk_dt(build_dir, v):
    """The SMPC fails for one step at 15 m: the old 5 m + 1.8 s ACC commanded about -4 m/s^2 at once."""
    node = scripted_node(build_dir)
    d = Drive(node, Platoon(1, v))
    settled = d.run(10)[-1][0]
    node.controller.fail = True  # one numerical failure
    (failed,) = d.run(1)
    node.controller.fail = False
    assert failed[1] == Mode.ACC and failed[2] is Applied.ACC
    assert abs(failed[0] - settled) <= STEP + 1e-9
    assert failed[0] >= settled - 0.1  # holding the platoon's gap asks for (almost) nothing: no phantom brake
    after = d.run(6)
    assert after[0][1] == Mode.SDHL and after[0][2] is Applied.RETURN  # the mode says SDHL; the return is bumpless
    assert after[-1][2] is Applied.SDHL
    assert max(d.steps()) <= STEP + 1e-9
    assert node.stats.applied["acc"] == 1 and node.stats.applied["return"] >= 1
    assert node.stats.shaped_at_ns[0] == 10 * PERIOD


def test_leader_loss_acc_ramps_from_the_last_command_and_keeps_the_platoon_gap(build_dir):
    node = ControllerNode(follower_index=1, build_dir=build_dir)
    p = Platoon(1)
    d = Drive(node, p)
    d.run(10)
    acc = d.run(30, frames=p.ego)  # the leader falls silent
    modes = [s[1] for s in acc]
    assert Mode.ACC in modes
    first = modes.index(Mode.ACC)
    in_acc = acc[first:]
    assert all(s[2] is Applied.ACC for s in in_acc)
    # the reference opens from the platoon's 15 m at 1 m/s (these frames hold the gap at 15 m, so the gap error
    # grows 0.1 m a step): a gentle, growing deceleration from nothing, not the old law's -4.7 m/s^2 at once
    assert node.fallback.acc_reference == pytest.approx(15.0 + 0.1 * (len(in_acc) - 1))
    k_gap = node.acc.k_gap
    assert [s[0] for s in in_acc] == pytest.approx([-k_gap * 0.1 * i for i in range(len(in_acc))], abs=0.01)
    back = d.run(8)  # the leader returns
    assert back[-1][1] == Mode.SDHL and back[-1][2] is Applied.SDHL
    assert max(d.steps()) <= STEP + 1e-9


def test_ego_loss_stop_ramps_at_the_jerk_limit(build_dir):
    node = ControllerNode(follower_index=2, build_dir=build_dir)
    p = Platoon(2)
    d = Drive(node, p)
    start = d.run(5)[-1][0]
    stop = [s for s in d.run(12, frames=lambda: p.leader() + p.predecessor()) if s[1] == Mode.STOP]
    assert [s[2] for s in stop] == [Applied.STOP] * len(stop)
    expected = [max(start - STEP * (i + 1), node.stop.decel) for i in range(len(stop))]
    assert [s[0] for s in stop] == pytest.approx(expected, abs=0.01)
    assert stop[-1][0] == pytest.approx(node.stop.decel)
    assert max(d.steps()) <= STEP + 1e-9


def test_return_from_a_solver_stop_to_sdhl_is_bumpless(build_dir):
    node = scripted_node(build_dir)
    d = Drive(node, Platoon(1))
    d.run(5)
    node.controller.fail = True  # failures: ACC, then STOP
    failing = d.run(8)
    assert [s[1] for s in failing][:3] == [Mode.ACC, Mode.ACC, Mode.STOP]
    assert failing[-1][0] == pytest.approx(node.stop.decel)
    node.controller.fail = False
    held = d.run(node.recover_after_successes - 1)
    assert all(s[1] == Mode.STOP for s in held)  # held until the solver has proven itself
    back = d.run(10)
    ramp = [s for s in back if s[2] is Applied.RETURN]
    assert ramp and all(s[1] == Mode.SDHL for s in ramp)  # the mode keeps its meaning
    assert ramp[0][0] == pytest.approx(node.stop.decel + STEP)
    assert ramp[0][3][0] == pytest.approx(ramp[0][0], abs=0.01)  # the plan broadcast starts with the ramp
    assert back[-1][2] is Applied.SDHL
    assert back[-1][0] == pytest.approx(node.last_result.u0, abs=0.005)  # then the SMPC's command, unchanged
    assert max(d.steps()) <= STEP + 1e-9


def test_the_jerk_limit_is_a_node_parameter(build_dir):
    node = ControllerNode(follower_index=2, build_dir=build_dir, jerk_limit=JerkLimit(2.0))
    p = Platoon(2)
    d = Drive(node, p)
    d.run(5)
    d.run(12, frames=lambda: p.leader() + p.predecessor())
    assert max(d.steps()) == pytest.approx(0.2, abs=1e-9)
    with pytest.raises(ConfigError) as err:
        ControllerNode(follower_index=2, build_dir=build_dir, jerk_limit=5.0)
    assert err.value.field == "jerk_limit"


class FakeClockBus(can.BusABC):
    """A bus whose recv advances an injected clock instead of waiting, delivering scripted frames (``recv`` itself
    is overridden: BusABC.recv re-polls by the real clock)."""

    def __init__(self, clock: ManualClock, frames_at: dict[int, list[can.Message]]) -> None:
        self.clock = clock
        self.frames_at = frames_at
        self.sent: list[tuple[int, can.Message]] = []
        self._protocol = can.CanProtocol.CAN_20
        self.channel_info = "fake"

    def recv(self, timeout=None):
        due = sorted(t for t in self.frames_at if t <= self.clock.now)
        for t in due:
            if self.frames_at[t]:
                return self.frames_at[t].pop(0)
            del self.frames_at[t]
        self.clock.advance(int((timeout or 0) * 1e9))
        return None

    def _recv_internal(self, timeout):  # pragma: no cover - recv is overridden
        return None, False

    def send(self, msg, timeout=None):
        self.sent.append((self.clock.now, msg))


def test_realtime_runner_uses_absolute_deadlines_and_counts_misses(build_dir):
    clock = ManualClock()
    p = Platoon(1)
    frames_at = {n * PERIOD - PERIOD // 2: p.all() for n in range(1, 8)}
    bus = FakeClockBus(clock, frames_at)
    node = scripted_node(build_dir, clock=clock)
    costs = iter([1_000_000] * 3 + [150_000_000] + [1_000_000] * 10)  # the 4th step overruns its period

    def on_step(n, out):
        node.controller.solve_ns = next(costs)  # the next step's solve takes this long on the runner's clock

    node.controller.solve_ns = next(costs)
    runner = RealtimeRunner(node, bus, period_ns=PERIOD, budget_ns=10_000_000, clock=clock)
    stats = runner.run(7, on_step=on_step)
    send_times = [t for t, m in bus.sent if can_dbc.decode(m).name.startswith("AccelCommand")]
    assert len(send_times) == 7
    # the overrunning step, and the next one, whose deadline passed while the overrun was still computing
    assert stats.deadline_misses == 2
    # absolute deadlines: after the overrun, the runner catches up instead of drifting by 150 ms
    assert send_times[-1] - 6 * PERIOD < PERIOD
    assert sum(stats.histogram) == 7


class Ticks:
    """Something a runner paces without a bus: each tick takes ``cost_ns`` of the clock (one entry per tick)."""

    def __init__(self, clock: ManualClock, costs: list[int]) -> None:
        self.clock = clock
        self.costs = costs
        self.at: list[int] = []

    def on_frame(self, msg, now_ns):  # pragma: no cover - no bus, no frames
        raise AssertionError

    def tick(self, now_ns):
        self.at.append(now_ns)
        self.clock.advance(self.costs[len(self.at) - 1])
        return []


def test_realtime_runner_without_a_bus_waits_for_its_deadlines_in_the_injected_sleep():
    """The SIL's pacing: no bus, the deadlines t0 + n * period slept for; a step over the budget is one miss, a
    step that starts more than a period late skips the periods it lost (no burst of catch-up steps)."""
    clock = ManualClock(now=5_000)
    costs = [1_000_000, 10_000_000, 10_000_001, 1_000_000, 250_000_000, 1_000_000, 1_000_000]
    ticks = Ticks(clock, costs)
    runner = RealtimeRunner(ticks, None, period_ns=PERIOD, budget_ns=10_000_000, clock=clock, sleep=clock.sleep)
    def until_done(n, out):
        runner.stop = len(ticks.at) == len(costs)

    stats = runner.run(None, on_step=until_done)
    t0 = 5_000
    # on time until the 250 ms step (the 5th, at t0 + 4 periods). It ends at t0 + 650 ms: the period with deadline
    # t0 + 500 is lost (skipped, not caught up), the 6th step runs at once, in the period with deadline t0 + 600,
    # and the 7th on time again at t0 + 700 (absolute deadlines: no drift)
    assert ticks.at == [t0, t0 + PERIOD, t0 + 2 * PERIOD, t0 + 3 * PERIOD, t0 + 4 * PERIOD, t0 + 650_000_000,
                        t0 + 7 * PERIOD]
    assert stats.steps == 7 and stats.late_starts == 1
    # exactly the budget is not a miss, 1 ns over is; the 250 ms step is one; the 6th, whose command goes out 51 ms
    # after its deadline, another
    assert stats.deadline_misses == 3
    assert all(0 < s <= runner.poll_s for s in clock.slept)  # every wait is the injected sleep, in short slices
    with pytest.raises(ValueError, match="trigger"):
        RealtimeRunner(ticks, None, period_ns=PERIOD, trigger_id=0x141)
    with pytest.raises(ValueError, match="extra"):
        runner.run(1, extra=lambda: [])


# --- the deadline and the solve timeout on the node's injected clock ----------------------------------------------

BUDGET = 10_000_000
TIMEOUT = 50_000_000


def _drive(node: ControllerNode, p: Platoon, start: int, solve_ns: list[int]) -> list[dict]:
    """One step per entry, each solve taking that long on the node's clock."""
    out = []
    for i, ns in enumerate(solve_ns):
        node.controller.solve_ns = ns
        n = start + i
        feed(node, p.all(), n * PERIOD)
        out.append(outputs(node.tick(n * PERIOD)))
    return out


@pytest.mark.parametrize("over", [0, 1], ids=["at_budget", "1ns_over"])
def test_a_step_over_the_budget_is_flagged_deadline_miss_once_and_still_commands(build_dir, over):
    """The node's budget (``NodeTiming.budget_ns``) on its injected clock: a step computing exactly the budget is
    on time; 1 ns more sets DEADLINE_MISS in that step's status and counts one miss, and nothing else changes:
    the step's SMPC command goes out in SDHL (a late command beats none), the next step is clean again."""
    clock = ManualClock()
    node = scripted_node(build_dir, clock=clock, timing=NodeTiming(period_ns=PERIOD, budget_ns=BUDGET))
    p = Platoon(1)
    before = _drive(node, p, 0, [1_000_000] * 5)
    (slow,) = _drive(node, p, 5, [BUDGET + over])
    after = _drive(node, p, 6, [1_000_000] * 3)
    assert all(o[ControllerStatus].faults == Fault.NONE for o in before + after)
    assert node.stats.compute_ns[5] == BUDGET + over
    assert slow[ControllerStatus].faults == (Fault.DEADLINE_MISS if over else Fault.NONE)
    assert node.stats.deadline_misses == over
    assert slow[ControllerStatus].solve_time_us == (BUDGET + over) // 1000
    assert slow[AccelCommand].mode == Mode.SDHL and node.applied is Applied.SDHL
    assert node.stats.solver_failures == 0


@pytest.mark.parametrize("over", [0, 1], ids=["at_timeout", "1ns_over"])
def test_a_solve_over_the_timeout_is_one_solver_failure_with_the_acc_fallback(build_dir, over):
    """``NodeTiming.solve_timeout_ns`` on the node's clock: a solve of exactly the timeout is used; 1 ns more and
    its plan is discarded: that step is ACC with SOLVER_FAULT (the jerk-limited fallback), one timeout and one
    failure are counted, and the next good solve returns to SDHL (no STOP for a single failure)."""
    clock = ManualClock()
    node = scripted_node(build_dir, clock=clock, timing=NodeTiming(period_ns=PERIOD, solve_timeout_ns=TIMEOUT))
    p = Platoon(1)
    _drive(node, p, 0, [1_000_000] * 5)
    last = node.last_command
    (slow,) = _drive(node, p, 5, [TIMEOUT + over])
    assert node.stats.solver_timeouts == over and node.stats.solver_failures == over
    if over:
        assert slow[AccelCommand].mode == Mode.ACC and slow[ControllerStatus].faults == Fault.SOLVER_FAULT
        assert node.applied is Applied.ACC
        assert abs(slow[AccelCommand].accel - last) <= node.jerk_limit.jerk * PERIOD * 1e-9 + 1e-9
    else:
        assert slow[AccelCommand].mode == Mode.SDHL and slow[ControllerStatus].faults == Fault.NONE
    (nxt,) = _drive(node, p, 6, [1_000_000])
    assert nxt[AccelCommand].mode == Mode.SDHL and nxt[ControllerStatus].faults == Fault.NONE


def test_slow_solves_in_a_row_stop_the_car_until_ten_good_solves(build_dir):
    """Three solves over the timeout: ACC, ACC, then STOP (``stop_after_failures``); the stop is held until the
    solver has been on time ``recover_after_successes`` steps in a row. Each slow solve counted once."""
    clock = ManualClock()
    node = scripted_node(build_dir, clock=clock,
                         timing=NodeTiming(period_ns=PERIOD, budget_ns=BUDGET, solve_timeout_ns=TIMEOUT))
    p = Platoon(1)
    _drive(node, p, 0, [1_000_000] * 5)
    slow = _drive(node, p, 5, [TIMEOUT + 1] * 3)
    assert [o[AccelCommand].mode for o in slow] == [Mode.ACC, Mode.ACC, Mode.STOP]
    # a solve over the timeout is over the budget too: both flags, each step
    assert all(o[ControllerStatus].faults == Fault.SOLVER_FAULT | Fault.DEADLINE_MISS for o in slow)
    assert node.stats.solver_timeouts == 3 and node.stats.deadline_misses == 3
    good = _drive(node, p, 8, [1_000_000] * node.recover_after_successes)
    modes = [o[AccelCommand].mode for o in good]
    assert modes == [Mode.STOP] * (node.recover_after_successes - 1) + [Mode.SDHL]
    assert node.stats.solver_timeouts == 3 and node.stats.deadline_misses == 3 and node.stats.solver_failures == 3


# --- the safety layer in the node (issue 13) ---------------------------------------------------------------------


def closing_frames(enc: can_dbc.Encoder, v: float = 25.0, gap: float = 20.0, closing: float = 3.0,
                   a_lead: float = -8.0, leader: bool = True) -> list[can.Message]:
    """Follower 1 at ``v``, ``gap`` m behind a leader ``closing`` m/s slower that brakes at ``a_lead`` (consistent
    positions and range rates, so the plausibility checks accept every frame)."""
    L = SdhlConfig().vehicle.vehicle_length
    v_l = v - closing
    out = [enc.encode(EgoSensors(1, v, 0.0, gap)), enc.encode(EgoRangeRate(1, -closing)),
           enc.encode(VehiclePosition(1, 1000.0))]
    if leader:
        out += [enc.encode(LeaderState(v_l, a_lead)), enc.encode(LeaderRadar(30.0, 0.0)),
                enc.encode(LeaderPosition(1000.0 + gap + L))]
    return out


@pytest.mark.parametrize("leader", [True, False], ids=["sdhl", "acc"])
def test_safety_layer_brakes_below_the_comfort_bound_when_only_that_is_safe(build_dir, leader):
    """25 m/s, 20 m behind a car 3 m/s slower: -5 m/s^2 cannot be certified; the layer commands about -7.77, in
    SDHL and in ACC alike, rounded down to the bus's step, and counts it. Without it the command stays in
    the comfort bounds (and is not safe). The actuator's lag has been seen (the model's): an unseen one would meet
    the leader's -8 m/s^2 with 0.8 s and -9 (test_a_hard_brake_before_the_lag_is_seen_...)."""
    on = ControllerNode(follower_index=1, build_dir=build_dir)
    on.lag_tracker.verified = True
    off = ControllerNode(follower_index=1, build_dir=build_dir, safety=False)
    frames = closing_frames(can_dbc.Encoder(), leader=leader)
    feed(on, frames, 0)
    feed(off, frames, 0)
    cmd_on = outputs(on.tick(0))[AccelCommand]
    cmd_off = outputs(off.tick(0))[AccelCommand]
    assert cmd_on.mode == cmd_off.mode == (Mode.SDHL if leader else Mode.ACC)
    d = on.last_safety
    assert d is not None and d.intervened and d.reason.value == "emergency" and d.certified
    assert -9.0 < cmd_on.accel < -5.0
    assert cmd_on.accel <= d.u + 1e-9  # rounded toward braking, never up
    assert abs(cmd_on.accel * 100 - round(cmd_on.accel * 100)) < 1e-6
    assert on.last_command == pytest.approx(cmd_on.accel)  # what the next step's shaper starts from
    assert on.stats.safety_interventions == 1 and on.stats.safety_emergency == 1
    assert sum(on.stats.safety_reasons.values()) == 1
    assert -5.0 <= cmd_off.accel <= 3.0  # a controller without the layer keeps its comfort bounds
    assert off.last_safety is None and off.stats.safety_interventions == 0
    # the worst case the layer certifies against: the comfort command does not keep d0, the layer's does
    assert on.safety.slack(cmd_off.accel, 20.0, 25.0, 0.0, 22.0, u_prev=0.0) < 0.0
    assert on.safety.slack(cmd_on.accel, 20.0, 25.0, 0.0, 22.0, u_prev=0.0) >= 0.0


def test_a_layer_change_below_the_bus_step_is_sent_but_not_counted(build_dir, monkeypatch):
    """An interior-point solver returns -4.9999999 where the comfort barrier caps at -5: the frame is -5.00 either
    way, so the step is not an intervention (the hard grid's SDHL follower counted ~1500 such steps standing behind
    its stopped predecessor, the baseline's exact -5 none). A cap one bus step or more below the candidate is
    counted."""
    from sdhl_runtime.safety import Reason, SafetyDecision

    node = ControllerNode(follower_index=1, build_dir=build_dir)
    frames = closing_frames(can_dbc.Encoder(), v=10.0, gap=20.0, closing=0.0)
    feed(node, frames, 0)
    node.tick(0)
    before = node.stats.safety_interventions
    cap = SafetyDecision(-5.0, True, Reason.OPENING, True, 3.0, -0.5, 0.0, "")
    monkeypatch.setattr(type(node.safety), "filter", lambda *a, **k: cap)
    u, plan = node._safe(-4.9999999, (-4.9999999, -4.0), 0, "fresh")
    assert u == -5.0 and plan == (-5.0, -4.0) and node.stats.safety_interventions == before
    u, plan = node._safe(-4.97, (-4.97, -4.0), 0, "fresh")
    assert u == -5.0 and plan[0] == -5.0 and node.stats.safety_interventions == before + 1
    assert node.stats.safety_reasons["opening"] >= 1


def test_safety_layer_is_silent_in_steady_following_and_broadcasts_its_command(build_dir):
    node = ControllerNode(follower_index=2, build_dir=build_dir)
    p = Platoon(2)
    for n in range(30):
        feed(node, p.all(), n * PERIOD)
        node.tick(n * PERIOD)
    assert node.stats.safety_interventions == 0 and node.stats.safety_skipped == 0
    assert node.stats.safety_min_slack > 1.0  # certified with room at 17 m/s, 15 m
    # an emergency command is in the plan the car behind receives, and that car accepts it
    behind = ControllerNode(follower_index=2, build_dir=build_dir)
    enc = can_dbc.Encoder()
    plan = enc.encode(VehiclePlan(1, (-8.95, -9.0, -9.0)))
    behind.on_frame(plan, 0)
    assert behind.stats.rejected == {} and behind.stats.accepted == 1


def test_safety_layer_skips_without_fresh_ego_sensors_and_counts_it(build_dir):
    node = ControllerNode(follower_index=2, build_dir=build_dir)
    p = Platoon(2)
    for n in range(3):
        feed(node, p.all(), n * PERIOD)
        node.tick(n * PERIOD)
    for n in range(3, 10):  # ego frames stop: STOP mode, nothing current to certify with
        feed(node, p.leader() + p.predecessor(), n * PERIOD)
        out = outputs(node.tick(n * PERIOD))
    assert out[AccelCommand].mode == Mode.STOP and out[AccelCommand].accel >= -5.0
    assert node.stats.safety_skipped >= 5 and node.stats.safety_interventions == 0


def test_safety_parameter_is_checked(build_dir):
    with pytest.raises(ConfigError, match="safety"):
        ControllerNode(follower_index=1, build_dir=build_dir, safety="on")  # type: ignore[arg-type]


def _lagged_plant_run(build_dir, tau_plant: float, steps: int = 40) -> ControllerNode:
    """Follower 1 closing on a steady leader at 4 m/s: the node's commands drive a first-order plant with lag
    ``tau_plant``, whose measured acceleration the node receives (the actuator monitor's data)."""
    node = ControllerNode(follower_index=1, build_dir=build_dir)
    p = Platoon(1)
    e = p.enc
    v, a, gap, u = p.v + 4.0, 0.0, 15.0, 0.0  # closing at 4 m/s: the node brakes
    rho = math.exp(-0.1 / tau_plant)
    for n in range(steps):
        feed(node, p.leader() + [e.encode(EgoSensors(1, round(v, 2), round(a, 2), round(gap, 2))),
                                 e.encode(EgoRangeRate(1, round(p.v - v, 2))),
                                 e.encode(VehiclePosition(1, 1000.0 - 19.5))], n * PERIOD)
        u = outputs(node.tick(n * PERIOD))[AccelCommand].accel
        a_next = u + (a - u) * rho  # exact for the held command
        v_next = v + 0.1 * u + (a - u) * tau_plant * (1.0 - rho)
        gap += 0.1 * (p.v - 0.5 * (v + v_next))
        v, a = v_next, a_next
    return node


def test_a_slower_actuator_once_identified_is_what_the_layer_assumes(build_dir):
    slow = _lagged_plant_run(build_dir, 0.8)
    assert slow.actuator_monitor.tau_estimate == pytest.approx(0.8, abs=0.05)
    hyst = slow.safety.params.lag_hysteresis
    assert slow.safety.tau_a == pytest.approx(0.8 + hyst, abs=0.05)  # the estimate plus the hysteresis
    assert slow.stats.safety_assumed_lag == slow.safety.tau_a
    assert slow.lag_tracker.raises >= 1
    # a plant as the model: the layer keeps the model's lag (the hysteresis absorbs the estimate's noise)
    model = _lagged_plant_run(build_dir, 0.4)
    assert model.actuator_monitor.tau_estimate == pytest.approx(0.4, abs=0.03)
    assert model.safety.tau_a == 0.4 and model.lag_tracker.raises == 0


def _brake_behind(node: ControllerNode, brake: float, v2v: bool = True, steps: int = 3) -> list[float]:
    """Follower 2 in the steady platoon; then its predecessor brakes at ``brake`` (its broadcast acceleration, or only
    what the radar sees when ``v2v`` is False). The ego's acceleration reads 0 throughout (no lag evidence).
    Returns the commands of the braking steps."""
    p = Platoon(2)
    e = p.enc
    for n in range(20):
        feed(node, p.all(), n * PERIOD)
        node.tick(n * PERIOD)
    vp, gap, sent = p.v, 15.0, []
    for n in range(20, 20 + steps):
        vp_next = vp + 0.1 * brake
        gap += 0.1 * (0.5 * (vp + vp_next) - p.v)
        vp = vp_next
        frames = p.leader() + [e.encode(EgoSensors(2, p.v, 0.0, round(gap, 2))),
                               e.encode(EgoRangeRate(2, round(vp - p.v, 2))), e.encode(VehiclePosition(2, 961.0))]
        if v2v:
            frames += [e.encode(VehicleState(1, round(vp, 2), brake)),
                       e.encode(VehiclePosition(1, 980.5 + gap - 15.0)), e.encode(VehiclePlan(1, (brake, brake)))]
        feed(node, frames, n * PERIOD)
        sent.append(outputs(node.tick(n * PERIOD))[AccelCommand].accel)
    return sent


def test_a_hard_brake_before_the_lag_is_seen_is_met_with_the_unverified_lag(build_dir):
    """Before any step has shown the actuator's lag, a predecessor braking beyond the comfort bound is met as if
    the actuator lagged 0.8 s: at 17 m/s and 15 m that is not certified at all, so the layer brakes at once, where
    the model's 0.4 s certifies the controller's -5 (the baseline's unseen-lag contact of the hard grid)."""
    def node(**kw: float) -> ControllerNode:  # the match rule off: the certificates alone
        return ControllerNode(follower_index=2, build_dir=build_dir, safety=SafetyParams.from_config(
            SdhlConfig(), dt=0.1, sensor_step=0.01, match=False, **kw))

    fresh, seen = node(), node()
    seen.lag_tracker.verified = True  # an earlier excited step confirmed the model's lag
    a_e = fresh.safety.params.a_emergency
    cmd_fresh, cmd_seen = _brake_behind(fresh, -8.0), _brake_behind(seen, -8.0)
    assert cmd_seen == [-5.0, -5.0, -5.0] and seen.stats.safety_unverified_lag == 0
    assert cmd_fresh[0] < -8.0 and cmd_fresh[1:] == [a_e, a_e]
    assert fresh.stats.safety_unverified_lag == 3 and fresh.safety.tau_a == 0.4  # nothing was identified
    # a brake within the comfort bound is not an emergency: the model's lag, whatever is known of the actuator
    mild = node()
    assert min(_brake_behind(mild, -4.0)) >= -5.0 and mild.stats.safety_unverified_lag == 0
    # without V2V, the radar's two-period slope of the predecessor's speed says it: from the second braking step
    blind, blind_seen = node(), node()
    blind_seen.lag_tracker.verified = True
    cmd_blind, cmd_blind_seen = _brake_behind(blind, -8.0, v2v=False), _brake_behind(blind_seen, -8.0, v2v=False)
    assert cmd_blind[0] == cmd_blind_seen[0] and cmd_blind[1:] == [a_e, a_e] and min(cmd_blind_seen) >= -5.0
    assert blind.stats.safety_unverified_lag == 2
    # the rule switched off (unverified_lag = tau_a): the model's lag only
    off = node(unverified_lag=0.4)
    assert _brake_behind(off, -8.0) == cmd_seen and off.stats.safety_unverified_lag == 0


def test_a_predecessor_braking_beyond_the_comfort_bound_is_matched_while_the_follower_closes(build_dir):
    """The match rule (docs/safety.md, "Braking with the predecessor"): a predecessor braking at -8 is followed at
    -8 from the first step V2V says so, where the certificate alone accepts the controller's -5 (and spends the gap
    down to d0 later, at the emergency capacity). Without V2V, the radar's slope says it from the second braking
    step. A -4 brake is left to the controller; a brake beyond the capacity is met at the capacity."""
    def node(**kw: float) -> ControllerNode:
        n = ControllerNode(follower_index=2, build_dir=build_dir, safety=SafetyParams.from_config(
            SdhlConfig(), dt=0.1, sensor_step=0.01, **kw))
        n.lag_tracker.verified = True  # the model's lag was seen: the unverified-lag rule stays out of it
        return n

    on, off = node(), node(match=False)
    assert _brake_behind(off, -8.0) == [-5.0, -5.0, -5.0] and off.stats.safety_reasons["match"] == 0
    assert _brake_behind(on, -8.0) == [-8.0, -8.0, -8.0] and on.stats.safety_reasons["match"] == 3
    assert on.stats.safety_interventions == 3 and on.stats.safety_emergency == 3
    mild = node()
    assert min(_brake_behind(mild, -4.0)) >= -5.0 and mild.stats.safety_reasons["match"] == 0
    blind = node()
    cmd = _brake_behind(blind, -8.0, v2v=False)
    # the radar slope of two 0.01-rounded readings: -8 to within a reading's step over 0.1 s
    assert cmd[0] >= -5.0 and all(-8.2 <= c <= -7.8 for c in cmd[1:]) and blind.stats.safety_reasons["match"] == 2
    hard = node()
    assert _brake_behind(hard, -10.0) == [hard.safety.params.a_emergency] * 3


def _forged_brake(build_dir, plausible: bool = True, **safety: float) -> tuple[list[float], list[int], ControllerNode]:
    """Follower 2 in the steady platoon, then 2 s of frames from a predecessor that reports -9 m/s^2 while its speed
    and position stay those of a cruising car (valid E2E), then 1 s of the genuine ones. The commands and modes of
    the forged and the genuine steps."""
    node = ControllerNode(follower_index=2, build_dir=build_dir, safety=SafetyParams.from_config(
        SdhlConfig(), dt=0.1, sensor_step=0.01, **safety),
        plausibility=None if plausible else PlausibilityLimits(enabled=False))
    node.lag_tracker.verified = True
    p = Platoon(2)
    e = p.enc
    for n in range(20):
        feed(node, p.all(), n * PERIOD)
        node.tick(n * PERIOD)
    sent, modes = [], []
    for n in range(20, 50):
        forged = n < 40
        frames = p.leader() + ([e.encode(VehicleState(1, p.v, -9.0)), e.encode(VehiclePosition(1, 980.5)),
                                e.encode(VehiclePlan(1, (0.0, 0.0)))] if forged else p.predecessor()) + p.ego()
        feed(node, frames, n * PERIOD)
        cmd = outputs(node.tick(n * PERIOD))[AccelCommand]
        sent.append(cmd.accel)
        modes.append(cmd.mode)
    return sent, modes, node


def test_a_forged_v2v_brake_is_matched_only_as_far_as_the_radar_confirms_it(build_dir):
    """The match rule alone (plausibility off, so every forged frame reaches it): a V2V -9 from a predecessor the
    radar sees cruising is not followed at the capacity; with an unbounded tolerance (the V2V-only rule of before)
    it is, on every forged step. A genuine -8 brake, which the radar sees within the same period, is still matched
    from its first step (docs/safety.md, "What it trusts")."""
    sent, _, node = _forged_brake(build_dir, plausible=False)
    assert min(sent) >= node.config.vehicle.a_min and node.stats.safety_reasons["match"] == 0
    assert node.stats.safety_emergency == 0
    blind, _, blind_node = _forged_brake(build_dir, plausible=False, match_tolerance=1e9)
    assert blind[:20] == [blind_node.safety.params.a_emergency] * 20
    assert blind_node.stats.safety_reasons["match"] == 20
    genuine = ControllerNode(follower_index=2, build_dir=build_dir, safety=SafetyParams.from_config(
        SdhlConfig(), dt=0.1, sensor_step=0.01))
    genuine.lag_tracker.verified = True
    assert _brake_behind(genuine, -8.0) == [-8.0, -8.0, -8.0] and genuine.stats.safety_reasons["match"] == 3


def test_a_forged_v2v_brake_is_caught_on_every_frame_and_the_node_leaves_sdhl(build_dir):
    """With the plausibility checks: the first forged frame passes (a brake may start within a period), every later
    one fails (compared with the last accepted report across the rejected ones too, the span widened by the jerk
    the gap allows, and against the forger's previous frame), so the predecessor's state ages as if lost: ACC from
    the fourth forged step, as after a loss, to the end of the forgery, and SDHL again with the first genuine
    frame. Before, every other forged frame passed, and the node stayed in SDHL on them."""
    sent, modes, node = _forged_brake(build_dir)
    # all forged frames but the first fail: those whose gap to the last accepted one is 1.1 s or more, which the
    # jerk allowance would pass, must agree with the forger's previous (rejected) frame too; the genuine frames
    # that follow agree with it, since a brake that ends within a period is possible
    assert node.stats.rejected == {"implausible_accel": 19}
    assert set(modes[:3]) == {Mode.SDHL} and set(modes[3:20]) == {Mode.ACC} and set(modes[20:]) == {Mode.SDHL}
    assert min(sent) >= node.config.vehicle.a_min and node.stats.safety_emergency == 0


def test_steady_following_identifies_nothing_and_keeps_the_model_lag(build_dir):
    node = ControllerNode(follower_index=2, build_dir=build_dir)
    p = Platoon(2)
    for n in range(30):
        feed(node, p.all(), n * PERIOD)
        node.tick(n * PERIOD)
    assert node.actuator_monitor.tau_estimate is None
    assert node.safety.tau_a == 0.4 and node.stats.safety_interventions == 0


def test_sdhl_node_safety_switch_reaches_the_node(build_dir):
    import argparse

    from sdhl_runtime.cli import node as node_cli
    from sdhl_runtime.process import NodeProcess

    parser = argparse.ArgumentParser()
    node_cli.add_parser(parser.add_subparsers())
    for flag, on in (("on", True), ("off", False)):
        args = parser.parse_args(["node", "--channel", "vcan0", "--follower", "1", "--safety", flag,
                                  "--build-dir", str(build_dir)])
        opts = node_cli._options(args)  # noqa: SLF001 - the CLI's options as the command builds them
        assert opts.safety is on
        proc = NodeProcess(opts, open_bus=lambda: None)
        assert (proc.node.safety is not None) is on
    with pytest.raises(SystemExit):
        parser.parse_args(["node", "--channel", "vcan0", "--follower", "1", "--safety", "maybe"])


def test_a_frozen_acceleration_sensor_is_not_taken_for_a_slow_actuator(build_dir):
    """The lag evidence gate: the monitor's estimate reaches the tracker only at a step whose acceleration moved,
    that was excited, and whose own lag agrees with the estimate (a stuck sensor drifts the estimate toward 1)."""
    node = ControllerNode(follower_index=1, build_dir=build_dir)
    mon = node.actuator_monitor
    rho = math.exp(-0.1 / 0.8)
    a, u = 0.0, -5.0
    for _ in range(6):  # a 0.8 s actuator braking: the estimate is 0.8 s
        a_next = u + (a - u) * rho
        mon.update(a, a_next, u, 17.0)
        a = a_next
    assert mon.tau_estimate == pytest.approx(0.8, abs=1e-6)
    a_next = u + (a - u) * rho
    assert node._lag_evidence(a, a_next, u) == pytest.approx(0.8)  # noqa: SLF001 - a consistent step
    assert node._lag_evidence(a, a, u) is None  # noqa: SLF001 - frozen: the acceleration did not move
    assert node._lag_evidence(-4.5, -4.6, -5.0) is None  # noqa: SLF001 - |a - u| < 1 m/s^2: not excited
    fast = u + (a - u) * math.exp(-0.1 / 0.3)
    assert node._lag_evidence(a, fast, u) is None  # noqa: SLF001 - this step says 0.3 s, the estimate 0.8 s


def test_the_first_hard_step_identifies_a_slow_lag_before_the_monitor_can(build_dir):
    """Before the monitor has an estimate (it needs two excited steps), one step whose command is >= 3 m/s^2 from the
    measured acceleration, with the car moving, is evidence on its own: its own lag. That is one period earlier,
    the period that decides an emergency stop behind a -8 m/s^2 predecessor on a 0.8 s actuator (docs/safety.md)."""
    node = ControllerNode(follower_index=1, build_dir=build_dir)
    assert node.actuator_monitor.tau_estimate is None
    rho = math.exp(-0.1 / 0.8)
    a, u = 0.0, -5.0
    a_next = u + (a - u) * rho
    assert node._lag_evidence(a, a_next, u, 17.0) == pytest.approx(0.8)  # noqa: SLF001 - the step's own lag
    assert node._lag_evidence(a, a_next, u, 0.5) is None  # noqa: SLF001 - at rest the measured accel says nothing
    assert node._lag_evidence(a, a, u, 17.0) is None  # noqa: SLF001 - frozen
    u2 = -2.0  # |a - u| = 2 m/s^2: enough for the monitor's estimate to count, not for a single step
    assert node._lag_evidence(a, u2 + (a - u2) * rho, u2, 17.0) is None  # noqa: SLF001
    tracker = node.lag_tracker
    assert tracker.update(node._lag_evidence(a, a_next, u, 17.0)) == pytest.approx(0.85)  # noqa: SLF001


class _Recording(ScriptedController):
    """A real controller that keeps the states the node hands it."""

    def __init__(self, inner: Controller) -> None:
        super().__init__(inner)
        self.states: list = []

    def step(self, s):  # type: ignore[override]
        self.states.append(s)
        return super().step(s)


def test_the_node_measures_the_hvs_acceleration_from_the_leaders_speed_and_radar(build_dir):
    """The step's IN_A_HV: the slope of the HV's speed (the leader's broadcast speed plus its radar range rate) over
    the last 0.5 s, 0 until six samples have come in, restarted by a pause of the leader's radar frames."""
    rec = _Recording(Controller(SdhlConfig(), build_dir=build_dir))
    node = ControllerNode(follower_index=1, controller=rec)
    p = Platoon(1)
    enc = p.enc

    def frames(n: int) -> list[can.Message]:
        # the leader keeps 17 m/s; the HV ahead of it brakes at 2 m/s^2 from 17 m/s (the range rate falls)
        rr = round(-0.2 * n, 2)
        return [enc.encode(LeaderState(p.v, 0.0)), enc.encode(LeaderRadar(round(p.leader_gap + 0.0, 2), rr)),
                enc.encode(LeaderPosition(1000.0))] + p.ego()

    got = []
    for n in range(10):
        feed(node, frames(n), n * PERIOD)
        node.tick(n * PERIOD)
        got.append(rec.states[-1].hv_accel)
    assert got[:5] == [0.0] * 5  # the window is not full
    assert got[5:] == pytest.approx([-2.0] * 5, abs=1e-9)
    # four periods without the leader's radar: the next samples start a new window
    for n in range(14, 20):
        feed(node, frames(n), n * PERIOD)
        node.tick(n * PERIOD)
        got.append(rec.states[-1].hv_accel)
    assert got[10:15] == [0.0] * 5 and got[15] == pytest.approx(-2.0, abs=1e-9)
