"""Software-in-the-loop: the simulated platoon and one controller node per follower, closed over CAN frames.

Each step ``n`` (time ``t = n * dt``):

1. the simulated vehicles broadcast what they measure: the leader's state, radar and position, and for every
   follower ``k`` its ego sensors, range rate, V2V state and position (``can_dbc`` frames, E2E protected);
2. each node, in platoon order, drains its own bus, runs one control step, and sends its command, status and
   plan (so follower ``k`` sees the plan follower ``k - 1`` made in the same period);
3. the simulator drains the commands and advances the world by ``dt`` (a follower whose command did not arrive
   keeps its last one, counted as ``missed_commands``);
4. every frame on the bus is written to a candump ``.log`` stamped with simulated time.

The simulator reaches the controllers only through these frames. Lock-step is the default; ``realtime``
paces the whole step with :class:`~sdhl_runtime.runner.RealtimeRunner` (absolute monotonic deadlines; a step that
starts more than a period late skips the periods it lost). Every clock is injected (``SilOptions.node_clock``,
``runner_cpu_clock``, ``clock`` and ``sleep``), so the timing logic is tested without timing anything. Sensor
values beyond a signal's DBC range saturate there (a radar's maximum range, say), as a real sensor does.

Faults (``SilOptions.faults``, a :class:`hil_sim.faults.FaultSchedule`) act between the senders and the bus, on the
sensor values, on the plant's actuator lag and on a node's controller (each node is built with the injector's
bus, controller wrapper and clock: nothing is patched); what the nodes reveal of them
(rejections, fault flags, mode changes, lost frames, actuator alarms) is recorded as *evidence* per step, and
``metrics["faults"]`` gives each fault's detection latency. Every ``AccelCommand`` on the bus is checked against
the command bounds (``commands_out_of_bounds``): ``[a_emergency, a_max]`` for a command the node's safety layer
set in that step, ``[a_min, a_max]`` for every other.

The safety layer (:mod:`sdhl_runtime.safety`) runs in every node unless ``SilOptions.safety`` is False; the
followers' plant executes commands down to its emergency capacity (``hil_sim.vehicles.Follower``). ``metrics``
gives ``safety`` (on/off), ``safety_interventions``, ``safety_emergency_steps`` and ``safety_min_slack`` per follower
(the smallest certified worst-case margin above ``d0``, m; None with the layer off), and ``safety_reasons``.

Nothing is lost when a run ends early: ``can.log`` and ``trajectories.csv`` are written as the run goes (flushed
each step), ``metrics.json`` says ``"partial": true`` from the start until the run completes. In the main thread,
SIGINT and SIGTERM end the run at the next step boundary (a second signal interrupts at once) and ``run()`` returns
the partial result (if SIGTERM had its default disposition, it is delivered again once the files are written, so
the process still ends); an exception in a node is caught, counted (``node_exceptions``) and ends the run as
partial, with the error named in ``metrics["error"]``; it is then raised as :class:`NodeError`.
"""

from __future__ import annotations

import csv
import gc
import math
import os
import signal
import threading
import time
import uuid
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Sequence

import can
import numpy as np

import can_dbc
from can_dbc import AccelCommand, EgoRangeRate, EgoSensors, LeaderPosition, LeaderRadar, LeaderState, Mode
from can_dbc import Fault, VehiclePosition, VehicleState
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.errors import ConfigError, SdhlError
from sdhl_runtime.jsonio import dumps
from sdhl_runtime.node import ControllerNode, NodeTiming
from sdhl_runtime.plausibility import PlausibilityLimits
from sdhl_runtime.runner import LockstepRunner, RealtimeRunner, TimingStats, drain
from sdhl_runtime.solver import DEFAULT_BUILD_DIR, Controller

from ..jobs import write_json_atomic
from .faults import FaultInjector, FaultSchedule
from ..traffic.metrics import fallback_max_jerk, summarize
from ..traffic.profiles import PiecewiseAccelProfile
from ..traffic.world import TRAJECTORY_COLUMNS, Trajectories, World

BUSES = ("virtual", "socketcan")
# DBC ranges a sensor saturates at (see can_dbc/sdhl.dbc)
_SPEED_MAX = 80.0
_ACCEL_ABS = 20.0
_GAP_MAX = 300.0
_RATE_ABS = 40.0


# Fault flags that reveal a fault (FRAME_REJECTED duplicates the rejections, which are recorded by reason).
_EVIDENCE_FLAGS = tuple(f for f in Fault if f and f is not Fault.FRAME_REJECTED)
_COMMAND_RESOLUTION = 0.005  # half the 0.01 m/s^2 step of AccelDesired
_LAYER_MEMORY = 10  # steps a safety-layer command is recognised for (a delayed or replayed frame may carry it)


def _sat(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


class NodeError(SdhlError):
    """A controller node raised inside a step; the run ended there (its files are written, marked partial)."""

    exit_code = 1

    def __init__(self, follower: int, t: float, error: BaseException) -> None:
        self.follower = follower
        self.t = t
        self.error = error
        super().__init__(f"follower {follower}'s node raised {type(error).__name__} at t = {t:.1f} s: {error}")


@dataclass
class SilOptions:
    profile: PiecewiseAccelProfile
    n_followers: int = 2
    controller: str = "sdhl"
    seed: int = 0
    duration: float | None = None
    bus: str = "virtual"
    channel: str | None = None
    realtime: bool = False
    budget_ms: float = 10.0
    config: SdhlConfig = field(default_factory=SdhlConfig)
    build_dir: Path = DEFAULT_BUILD_DIR
    out: Path | None = None
    leader_gap: float | None = None
    metrics_t_start: float = 0.0
    # hooks for tests and ad-hoc faults: a frame filter between the vehicles and the bus, and a per-step callback
    # (a fault schedule is ``faults`` below; see hil_sim.faults)
    frame_filter: Callable[[float, can.Message], Iterable[can.Message]] | None = None
    on_step: Callable[[int, "SilRun"], None] | None = None
    faults: FaultSchedule | None = None  # applied by a hil_sim.faults.FaultInjector seeded with ``seed``
    # value-level hook: (t, vehicle, sensors) -> sensors, vehicle 0 the leader (LeaderSensors), k follower k
    sensor_filter: Callable[[float, int, Any], Any] | None = None
    plant_tau_a: float | Sequence[float] | None = None  # the followers' true actuator lag (default: the model's)
    # a solve slower than this (wall clock, or as reported by an injected solver_timeout) is discarded as a solver
    # failure; off by default, so that a lock-step run does not depend on the load of the machine
    solve_timeout_ms: float | None = None
    plausibility: PlausibilityLimits | None = None  # the nodes' plausibility limits (default: PlausibilityLimits())
    handle_signals: bool = True  # SIGINT/SIGTERM end the run at a step boundary (main thread only)
    safety: bool = True  # the nodes' safety layer (issue 13); False: the controllers' commands as they are
    # called once with the World before the first step (a scripted leader, a cut-in car: see hil_sim.hard)
    world_hook: Callable[[World], None] | None = None
    # The clocks (monotonic ns), injected so that the timing logic is tested without timing anything:
    # the nodes' (ControllerNode(cpu_clock=...): step and solve time, DEADLINE_MISS, the solve timeout),
    node_clock: Callable[[], int] = time.perf_counter_ns
    # the lock-step runners' CPU clock (LockstepRunner(cpu_clock=...): the per-step budget check),
    runner_cpu_clock: Callable[[], int] = time.thread_time_ns
    # and, with ``realtime``, the pacing's clock and sleep (sdhl_runtime.runner.RealtimeRunner).
    clock: Callable[[], int] = time.monotonic_ns
    sleep: Callable[[float], None] = time.sleep

    def __post_init__(self) -> None:
        if self.bus not in BUSES:
            raise ConfigError("--bus", f"must be one of {', '.join(BUSES)}, got {self.bus!r}")
        if not 1 <= self.n_followers <= can_dbc.MAX_FOLLOWERS:
            raise ConfigError("--followers", f"must be in 1..{can_dbc.MAX_FOLLOWERS}, got {self.n_followers}")
        if not (math.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise ConfigError("--budget-ms", f"must be > 0, got {self.budget_ms}")
        timeout = self.solve_timeout_ms
        if timeout is not None and not (math.isfinite(timeout) and timeout > 0):
            raise ConfigError("solve_timeout_ms", f"must be > 0, got {self.solve_timeout_ms}")
        if self.faults is not None and not isinstance(self.faults, FaultSchedule):
            raise ConfigError("--faults", f"must be a FaultSchedule (hil_sim.faults.load_schedule), got "
                                          f"{type(self.faults).__name__}")


@dataclass
class SilResult:
    metrics: dict[str, Any]
    trajectories_csv: Path | None
    metrics_json: Path | None
    can_log: Path | None
    partial: bool
    error: str | None = None  # what ended a partial run ("KeyboardInterrupt", "NodeError: ...")


def open_bus(kind: str, channel: str | None) -> can.BusABC:
    try:
        if kind == "virtual":
            return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        return can.Bus(interface="socketcan", channel=channel or "vcan0", receive_own_messages=False)
    except (OSError, can.CanError, ValueError) as exc:
        raise ConfigError("--bus", f"cannot open {kind} bus on {channel or 'vcan0'}: {exc}") from None


class SilRun:
    """One closed-loop run; ``run()`` returns its metrics, and writes the files when ``options.out`` is set."""

    def __init__(self, options: SilOptions) -> None:
        self.options = o = options
        self.config = o.config.with_controller(o.controller)
        self.world = World(o.profile, o.n_followers, config=self.config, seed=o.seed, duration=o.duration,
                           leader_gap=o.leader_gap, plant_tau_a=o.plant_tau_a)
        self.dt_ns = round(self.config.vehicle.dt * 1e9)
        channel = o.channel if o.channel is not None else (
            f"sdhl-sil-{uuid.uuid4().hex[:8]}" if o.bus == "virtual" else "vcan0")
        self.channel = channel
        self._buses: list[can.BusABC] = []
        quiet = 0.0 if o.bus == "virtual" else 0.002
        self.quiet_s = quiet
        self.sim_bus = self._open()
        self.log_bus = self._open()
        shared = Controller(self.config, build_dir=o.build_dir)  # loads + checks the library once
        self.injector: FaultInjector | None = None
        if o.faults is not None:
            self.injector = FaultInjector(o.faults, dt=self.config.vehicle.dt, n_followers=o.n_followers, seed=o.seed)
        self.nodes: list[ControllerNode] = []
        self.runners: list[LockstepRunner] = []
        timing = NodeTiming(period_ns=self.dt_ns, budget_ns=round(o.budget_ms * 1e6),
                            solve_timeout_ns=None if o.solve_timeout_ms is None else round(o.solve_timeout_ms * 1e6))
        for k in range(1, o.n_followers + 1):
            ctrl: Any = shared if k == 1 else Controller(self.config, build_dir=o.build_dir)
            clock = o.node_clock
            bus: can.BusABC = self._open()
            if self.injector is not None:  # the faults' seams: the node's clock, its controller, its bus
                clock = self.injector.node_clock(k, clock)
                ctrl = self.injector.controller(k, ctrl)
                bus = self._wrap(bus, self.injector.bus(bus))
            node = ControllerNode(k, controller=ctrl, timing=timing, plausibility=o.plausibility, safety=o.safety,
                                  cpu_clock=clock)
            self.nodes.append(node)
            self.runners.append(LockstepRunner(node, bus, budget_ns=round(o.budget_ms * 1e6), quiet_s=quiet,
                                               cpu_clock=o.runner_cpu_clock))
        self._node_by_k = {n.k: n for n in self.nodes}
        if o.world_hook is not None:
            o.world_hook(self.world)
        self.encoder = can_dbc.Encoder()
        self.commands = {k: 0.0 for k in range(1, o.n_followers + 1)}
        self.modes = {k: Mode.SDHL.name for k in range(1, o.n_followers + 1)}
        self.missed_commands = 0
        self.sim_rejected: Counter = Counter()
        self.depths: list[int] = []
        self.log_frames = 0
        self._log_writer: Any = None
        self._csv: IO[str] | None = None
        self._csv_writer: Any = None
        self._rows_written = 0
        self.commands_checked = 0
        # follower -> the commands its safety layer set in the last few steps (a delayed frame may carry one)
        self._layer_set: dict[int, deque[float]] = {}
        self.commands_out_of_bounds: list[dict[str, Any]] = []
        self.node_exceptions = 0
        # (t, follower, what): rejections by reason, fault flags, mode changes, lost frames, actuator alarms and
        # missed commands, as the nodes (and the actuators) reveal them; see hil_sim.faults.FaultInjector.report
        self.evidence: list[tuple[float, int, str]] = []
        self._seen: dict[int, tuple[dict[str, int], int, int, str]] = {
            n.k: ({}, 0, 0, n.mode.name) for n in self.nodes}
        self.result: SilResult | None = None
        self._stop_signal: int | None = None
        self._finishing = False
        self.pacing: TimingStats | None = None  # with ``realtime``: the real-time runner's timing of whole steps

    def _open(self) -> can.BusABC:
        bus = open_bus(self.options.bus, self.channel)
        self._buses.append(bus)
        return bus

    def _wrap(self, bus: can.BusABC, wrapper: can.BusABC) -> can.BusABC:
        """``wrapper`` (which shuts ``bus`` down with itself) replaces ``bus`` among the buses to close."""
        self._buses[self._buses.index(bus)] = wrapper
        return wrapper

    # -- the vehicles' side -----------------------------------------------------------------------------------

    def _sensed(self, t: float, vehicle: int, values: Any) -> Any:
        if self.injector is not None:
            values = self.injector.sensors(t, vehicle, values)
        if self.options.sensor_filter is not None:
            values = self.options.sensor_filter(t, vehicle, values)
        return values

    def vehicle_frames(self, t: float | None = None) -> list[can.Message]:
        w, enc = self.world, self.encoder
        t = w.t if t is None else t
        ls = self._sensed(t, 0, w.leader_sensors())
        out = [
            enc.encode(LeaderState(_sat(ls.speed, 0, _SPEED_MAX), _sat(ls.accel, -_ACCEL_ABS, _ACCEL_ABS))),
            enc.encode(LeaderRadar(_sat(ls.radar_gap, 0, _GAP_MAX), _sat(ls.radar_range_rate, -_RATE_ABS, _RATE_ABS))),
            enc.encode(LeaderPosition(ls.position)),
        ]
        for k in range(1, w.n_followers + 1):
            fs = self._sensed(t, k, w.follower_sensors(k))
            v = _sat(fs.speed, 0, _SPEED_MAX)
            a = _sat(fs.accel, -_ACCEL_ABS, _ACCEL_ABS)
            out += [
                enc.encode(EgoSensors(k, v, a, _sat(fs.radar_gap, 0, _GAP_MAX))),
                enc.encode(EgoRangeRate(k, _sat(fs.radar_range_rate, -_RATE_ABS, _RATE_ABS))),
                enc.encode(VehicleState(k, v, a)),
                enc.encode(VehiclePosition(k, fs.position)),
            ]
        return out

    def _take_commands(self, frames: Iterable[can.Message], got: set[int]) -> None:
        for msg in frames:
            try:
                d = can_dbc.decode(msg)
            except can_dbc.FrameError as exc:
                self.sim_rejected[exc.reason] += 1
                continue
            m = d.message
            if isinstance(m, AccelCommand):
                self.commands_checked += 1
                vmin, vmax = self.config.vehicle.a_min, self.config.vehicle.a_max
                node = self._node_by_k.get(m.index)
                recent = self._layer_set.get(m.index, ())
                if node is not None and node.safety is not None and any(
                        abs(m.accel - u) <= _COMMAND_RESOLUTION for u in recent):
                    vmin = node.safety.params.a_emergency  # only the safety layer may brake below a_min
                if not vmin - _COMMAND_RESOLUTION <= m.accel <= vmax + _COMMAND_RESOLUTION:
                    self.commands_out_of_bounds.append({"t": self.world.t, "follower": m.index, "accel": m.accel})
            if isinstance(m, AccelCommand) and m.index in self.commands:
                self.commands[m.index] = m.accel
                self.modes[m.index] = Mode(m.mode).name
                got.add(m.index)

    def _log(self, t: float) -> None:
        for msg in drain(self.log_bus, 0.0):
            msg.timestamp = t
            msg.channel = "vcan0" if self.options.bus == "socketcan" else "sil0"
            self._log_writer.on_message_received(msg)
            self.log_frames += 1
        log_file = getattr(self._log_writer, "file", None)
        if log_file is not None:
            log_file.flush()  # an interrupted or killed run still leaves every completed step in the log

    def _write_rows(self, final: bool = False) -> None:
        """Append the trajectory rows that are complete (every row but the current one, or all when final)."""
        if self._csv_writer is None:
            return
        self._rows_written = write_new_rows(self.world, self._csv_writer, self._rows_written, final)
        assert self._csv is not None
        self._csv.flush()

    def _record_evidence(self, t: float, missed: Iterable[int]) -> None:
        ev = self.evidence
        for node in self.nodes:
            k, st = node.k, node.stats
            rejected, gaps, alarms, mode = self._seen[k]
            for reason, count in st.rejected.items():
                if count > rejected.get(reason, 0):
                    ev.append((t, k, f"rejected:{reason}"))
            if st.counter_gaps > gaps:
                ev.append((t, k, "frames_lost"))
            if st.actuator_alarms > alarms:
                ev.append((t, k, "actuator_mismatch"))
            for flag in _EVIDENCE_FLAGS:
                if flag & node.faults:
                    ev.append((t, k, f"flag:{flag.name}"))
            if node.mode.name != mode:
                ev.append((t, k, f"mode:{node.mode.name}"))
            self._seen[k] = (dict(st.rejected), st.counter_gaps, st.actuator_alarms, node.mode.name)
        for k in missed:
            ev.append((t, k, "missed_command"))

    # -- the loop ---------------------------------------------------------------------------------------------

    def step(self, n: int) -> None:
        o, w = self.options, self.world
        t = n * self.config.vehicle.dt
        now_ns = n * self.dt_ns
        send = self.sim_bus.send
        if self.injector is not None:
            self.injector.before_step(n, t, self)

        def put(msg: can.Message) -> None:
            for out in (o.frame_filter(t, msg) if o.frame_filter else (msg,)):
                send(out)

        frames = self.vehicle_frames(t)
        if self.injector is not None:
            self.injector.transmit(t, frames, put)
        else:
            for msg in frames:
                put(msg)
        for runner in self.runners:
            try:
                runner.step(now_ns)
            except Exception as exc:  # noqa: BLE001 - a node bug ends the run cleanly, named and counted
                self.node_exceptions += 1
                raise NodeError(runner.node.k, t, exc) from exc
            d = runner.node.last_safety
            if d is not None and d.intervened:
                self._layer_set.setdefault(runner.node.k, deque(maxlen=_LAYER_MEMORY)).append(runner.node.last_command)
            r = runner.node.last_result
            if r is not None:
                self.depths.append(r.depth)
        got: set[int] = set()
        deadline = time.monotonic() + (0.0 if o.bus == "virtual" else 0.05)
        while True:
            self._take_commands(drain(self.sim_bus, self.quiet_s), got)
            if len(got) == w.n_followers or time.monotonic() >= deadline:
                break
        self.missed_commands += w.n_followers - len(got)
        self._record_evidence(t, (k for k in self.commands if k not in got))
        w.step(self.commands, self.modes)
        self._log(t)
        self._write_rows()
        if o.on_step is not None:
            o.on_step(n, self)

    def run(self, progress: Callable[[int, int], None] | None = None) -> SilResult:
        o = self.options
        wall0 = time.perf_counter()
        partial = True
        log_path = csv_path = json_path = None
        if o.out is not None:
            o.out.mkdir(parents=True, exist_ok=True)
            log_path = o.out / "can.log"
            csv_path = o.out / "trajectories.csv"
            json_path = o.out / "metrics.json"
            # a run that dies without a word (SIGKILL) still leaves metrics.json saying it is partial
            _write_json(json_path, {"partial": True, "status": "running", "scenario": o.profile.name,
                                    "controller": o.controller, "seed": o.seed})
            self._log_writer = can.Logger(str(log_path))
            self._csv = csv_path.open("w", newline="")
            self._csv_writer = csv.writer(self._csv)
            self._csv_writer.writerow(TRAJECTORY_COLUMNS)
            self._csv.flush()
        else:
            self._log_writer = _NullWriter()
        n_steps = self.world.n_steps
        late = 0
        error: BaseException | None = None
        restore = self._install_signals() if o.handle_signals else None
        # Everything built so far lives for the whole run: keep it out of the cyclic collector, whose full
        # passes over a large heap otherwise show up as rare multi-millisecond steps (real-time practice).
        gc.collect()
        gc.freeze()
        try:
            if o.realtime:
                late = self._run_realtime(n_steps, progress)
            else:
                for n in range(n_steps):
                    self._advance(n, n_steps, progress)
            partial = False
        except BaseException as exc:  # noqa: BLE001 - the files below are written whatever ended the run
            error = exc
        finally:
            gc.unfreeze()  # a campaign worker runs many SILs: nothing stays frozen after its run
            self._finishing = True  # from here on a signal is noted, never raised: the files must be whole
            wall = time.perf_counter() - wall0
            try:
                metrics = self.metrics(wall, partial, late)
                if error is not None:
                    metrics["error"] = _describe(error, self._stop_signal)
                if o.out is not None:
                    self._log_writer.stop()
                    self._write_rows(final=True)
                    assert self._csv is not None
                    self._csv.close()
                    self._csv = self._csv_writer = None
                    _write_json(json_path, metrics)  # type: ignore[arg-type]
                self.result = SilResult(metrics, csv_path, json_path, log_path, partial,
                                        metrics.get("error"))
            finally:
                self.close()
                if restore is not None:
                    restore()
        if error is not None and not isinstance(error, KeyboardInterrupt):
            raise error
        return self.result

    def _advance(self, n: int, n_steps: int, progress: Callable[[int, int], None] | None) -> None:
        if self._stop_signal is not None:
            raise KeyboardInterrupt
        self.step(n)
        if progress is not None:
            progress(n + 1, n_steps)

    def _run_realtime(self, n_steps: int, progress: Callable[[int, int], None] | None) -> int:
        """Every step paced by :class:`~sdhl_runtime.runner.RealtimeRunner` (the real-time runner of ``sdhl
        node``): step ``n`` starts at the absolute deadline ``t0 + n * dt`` of ``options.clock``, waiting through
        ``options.sleep``; a step that starts more than a period late skips the periods it lost (simulated time
        then lags the clock by them) instead of running a burst of catch-up steps. Returns those lost periods."""
        if n_steps <= 0:
            return 0
        o = self.options
        steps = _SimulatorSteps(self, n_steps, progress)
        pacer = RealtimeRunner(steps, None, period_ns=self.dt_ns, budget_ns=self.dt_ns, clock=o.clock, sleep=o.sleep)

        def after(_window: int, _frames: list[can.Message]) -> None:
            if steps.done >= n_steps:
                pacer.stop = True

        self.pacing = pacer.run(None, on_step=after)
        return self.pacing.late_starts

    def _install_signals(self) -> Callable[[], None] | None:
        """SIGINT/SIGTERM: stop at the next step boundary; a second one interrupts at once (if not finishing)."""
        if threading.current_thread() is not threading.main_thread():
            return None

        def handler(signum: int, frame: Any) -> None:
            first = self._stop_signal is None
            if first:
                self._stop_signal = signum
            if not first and not self._finishing:
                raise KeyboardInterrupt

        old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        for sig in old:
            signal.signal(sig, handler)

        def restore() -> None:
            for sig, h in old.items():
                signal.signal(sig, h)
            # A process that would have died of SIGTERM (default disposition) still does, now that the files are
            # whole; a caller with a handler of its own (the CLI) gets the partial result instead.
            if self._stop_signal == signal.SIGTERM and old[signal.SIGTERM] == signal.SIG_DFL:
                os.kill(os.getpid(), signal.SIGTERM)

        return restore

    def close(self) -> None:
        for bus in self._buses:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - shutting down must not mask the run's own outcome
                pass
        self._buses.clear()

    # -- results ----------------------------------------------------------------------------------------------

    def metrics(self, wall_s: float, partial: bool, late_starts: int) -> dict[str, Any]:
        traj = self.world.trajectories()
        if traj.t.size >= 2:
            m = summarize(traj, t_start=min(self.options.metrics_t_start, float(traj.t[-1]) - self.config.vehicle.dt))
        else:
            m = {}
        compute = np.array([c for r in self.runners for c in r.node.stats.compute_ns], dtype=float) / 1e3
        rejected: Counter = Counter()
        for r in self.runners:
            rejected.update(r.node.stats.rejected)
        mode_changes = [
            {"t": ch.at_ns / 1e9, "follower": r.node.k, "from": ch.old.name, "to": ch.new.name,
             "faults": [f.name for f in can_dbc.Fault if f and f in ch.faults]}
            for r in self.runners for ch in r.node.mode_changes
        ]
        sim_s = (traj.t.size - 1) * self.config.vehicle.dt
        dt = self.config.vehicle.dt
        modes = [m_.name for m_ in Mode]
        time_in_mode = {name: [float(np.count_nonzero(traj.mode[:-1, traj.follower(k)] == name) * dt)
                               for k in range(1, self.options.n_followers + 1)] for name in modes}
        m.update({
            "scenario": self.options.profile.name,
            "controller": self.options.controller,
            "n_followers": self.options.n_followers,
            "seed": self.options.seed,
            "bus": self.options.bus,
            "realtime": self.options.realtime,
            "partial": partial,
            "steps": int(traj.t.size - 1),
            "collisions_detail": [{"t": c.t, "front": c.front, "rear": c.rear} for c in self.world.collisions],
            # per node, the lock-step budget (CPU time); with ``realtime``, the periods the pacing lost too
            "deadline_misses": sum(r.timing.deadline_misses for r in self.runners) + late_starts,
            "budget_ms": self.options.budget_ms,
            "compute_time_us": {
                "median": float(np.median(compute)) if compute.size else None,
                "p99": float(np.percentile(compute, 99)) if compute.size else None,
                "max": float(compute.max()) if compute.size else None,
            },
            "compute_histogram": [r.timing.as_dict() for r in self.runners],
            "rejected_frames": dict(rejected),
            "sim_rejected_frames": dict(self.sim_rejected),
            "missed_commands": self.missed_commands,
            "mode_changes": mode_changes,
            "tree_depth": {"median": float(np.median(self.depths)) if self.depths else None,
                           "min": int(min(self.depths)) if self.depths else None},
            "can_frames_logged": self.log_frames,
            "wall_time_s": wall_s,
            "realtime_factor": sim_s / wall_s if wall_s > 0 else None,
            "time_in_mode": time_in_mode,
            "commands_checked": self.commands_checked,
            "commands_out_of_bounds": len(self.commands_out_of_bounds),
            "commands_out_of_bounds_detail": self.commands_out_of_bounds[:20],
            "node_exceptions": self.node_exceptions,
            "node_stats": [
                {"follower": n.k, "received": n.stats.received, "accepted": n.stats.accepted,
                 "ignored": n.stats.ignored, "rejected": sum(n.stats.rejected.values()),
                 "retracted": n.stats.retracted, "counter_gaps": n.stats.counter_gaps,
                 # wall-clock counts (deadline flags) stay out: apart from the timing fields, metrics.json is
                 # reproducible run to run
                 "solver_failures": n.stats.solver_failures, "solver_timeouts": n.stats.solver_timeouts,
                 "actuator_alarms": n.stats.actuator_alarms,
                 "actuator_tau_estimate": n.actuator_monitor.tau_estimate}
                for n in self.nodes],
            "error": None,
        })
        m["safety"] = "on" if self.options.safety else "off"
        # the online estimate of the leader model at the end of the run, per follower (None: adaptation off)
        m["adaptation"] = [None if getattr(n.controller, "estimator", None) is None
                           else n.controller.estimator.state() for n in self.nodes]
        m["safety_interventions"] = [n.stats.safety_interventions for n in self.nodes]
        m["safety_emergency_steps"] = [n.stats.safety_emergency for n in self.nodes]
        m["safety_uncertified_steps"] = [n.stats.safety_uncertified for n in self.nodes]
        m["safety_skipped_steps"] = [n.stats.safety_skipped for n in self.nodes]
        m["safety_min_slack"] = [None if n.safety is None or not math.isfinite(n.stats.safety_min_slack)
                                 else n.stats.safety_min_slack for n in self.nodes]
        m["safety_reasons"] = [dict(n.stats.safety_reasons) for n in self.nodes]
        m["peak_decel"] = [float(-np.min(traj.a[:, traj.follower(k)])) if traj.t.size else None
                           for k in range(1, self.options.n_followers + 1)]
        m["fallback_max_jerk"] = [self._fallback_max_jerk(traj, node) for node in self.nodes]
        m["fallback_jerk_limit"] = [node.jerk_limit.jerk for node in self.nodes]
        if self.pacing is not None:
            m["realtime_pacing"] = self.pacing.as_dict()  # whole steps against the period
        if self.injector is not None:
            m["fault_schedule"] = self.injector.schedule.name
            m["faults"] = self.injector.report(self.evidence)
        return m

    def _fallback_max_jerk(self, traj: Trajectories, node: ControllerNode) -> float:
        """The largest jerk of the commands follower ``node.k``'s actuator received in its fallback steps: those in
        ACC or STOP and the first one after them (from the trajectories alone, so a return that jumps is caught
        whatever the node says), and those the node says its jerk limit governed (``stats.shaped_at_ns``: the
        whole return to SDHL; step ``n`` ticks at ``n * dt``)."""
        rows = traj.t.size - 1  # the last row holds the state, no command
        if rows < 1:
            return 0.0
        i = traj.follower(node.k)
        fallback = np.isin(traj.mode[:rows, i], (Mode.ACC.name, Mode.STOP.name))
        shaped = fallback.copy()
        shaped[1:] |= fallback[:-1]
        for at_ns in node.stats.shaped_at_ns:
            n = at_ns // self.dt_ns
            if 0 <= n < rows:
                shaped[n] = True
        return fallback_max_jerk(traj.u[:rows, i], shaped, self.config.vehicle.dt)


def _describe(error: BaseException, stop_signal: int | None) -> str:
    if isinstance(error, KeyboardInterrupt):
        return f"interrupted by {signal.Signals(stop_signal).name}" if stop_signal else "KeyboardInterrupt"
    return f"{type(error).__name__}: {error}"


def _write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON atomically (a reader never sees half a file)."""
    write_json_atomic(path, obj, dumps=dumps)


class _SimulatorSteps:
    """The SIL's whole step (vehicles, every node, the world) as what a RealtimeRunner paces: each ``tick`` runs
    the next simulated step. It has no bus: the nodes are stepped in lock-step inside it, at simulated time."""

    def __init__(self, run: SilRun, n_steps: int, progress: Callable[[int, int], None] | None) -> None:
        self.run = run
        self.n_steps = n_steps
        self.progress = progress
        self.done = 0

    def on_frame(self, msg: can.Message, now_ns: int) -> None:  # pragma: no cover - the pacer has no bus
        raise AssertionError("the SIL's real-time pacing receives no frames")

    def tick(self, now_ns: int) -> list[can.Message]:
        self.run._advance(self.done, self.n_steps, self.progress)
        self.done += 1
        return []


class _NullWriter:
    def on_message_received(self, msg: can.Message) -> None:
        pass

    def stop(self) -> None:
        pass


def write_new_rows(world: World, writer: Any, written: int, final: bool = False) -> int:
    """Write the world's trajectory rows from ``written`` on that are complete (every row but the current one, or
    all when ``final``) with the csv ``writer``; returns the number of rows written so far."""
    stop = world.step_index + (1 if final else 0)
    for row in world.rows(written, stop):
        writer.writerow(_format_row(row))
    return max(written, stop)


def _format_row(row: tuple[Any, ...]) -> list[Any]:
    t, vehicle, role, x, v, a, gap, u, mode = row
    return [f"{t:.3f}", vehicle, role, f"{x:.4f}", f"{v:.4f}", f"{a:.4f}",
            "" if gap is None else f"{gap:.4f}", "" if u is None else f"{u:.4f}", mode or ""]
