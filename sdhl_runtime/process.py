"""``sdhl node``: one follower's controller as a long-running process on a CAN interface.

The process wraps today's :class:`~sdhl_runtime.node.ControllerNode` (E2E, freshness, plausibility, modes,
fallback shaper, whatever the node checks) and adds what a car needs around it:

* pacing: :class:`~sdhl_runtime.runner.RealtimeRunner`, a 10 Hz absolute-deadline loop on ``CLOCK_MONOTONIC``,
  triggered by this follower's last sensor frame of the period (``VehiclePosition_k``) so that the command
  follows its inputs by the compute time; without a trigger the step runs at the deadline;
* optional ``SCHED_FIFO`` and ``mlockall`` (:func:`enable_realtime`): where the process may not, one line says so
  and it continues at normal priority; the heartbeat says what it got;
* a heartbeat (``NodeHeartbeat_k``, once per period after the command): mode, solver status, deadline misses,
  rejected frames, bus errors;
* a bus that survives the interface going down and up (:class:`ResilientBus`): a failed send or receive is
  counted, the socket is closed and reopened once per period until a frame goes through again. While the
  interface is down nothing arrives, so the node's own freshness logic takes it to STOP within
  ``stale_periods`` (0.3 s) and back once fresh data arrive; each outage is recorded;
* a candump log of every frame received and sent (flushed each period) and stats at the end; SIGTERM and
  SIGINT end the run at the next receive timeout (at most 50 ms) with exit status 0.

Everything that waits or reads time is injected (``clock``, ``sleep``, the bus factory), so the tests drive a
fake bus and a fake clock through outages without waiting.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import math
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can

import can_dbc
from can_dbc import HEARTBEAT_COUNT_MAX, Fault, Mode, NodeHeartbeat, SolverStatus, VehiclePosition

from .config import SdhlConfig
from .errors import ConfigError
from .node import ControllerNode, NodeTiming
from .runner import RealtimeRunner
from .solver import DEFAULT_BUILD_DIR, Controller

INTERFACES = ("socketcan", "virtual")
_MCL_CURRENT, _MCL_FUTURE = 1, 2  # <sys/mman.h>


# -- real-time scheduling ---------------------------------------------------------------------------------------

@dataclass
class RealtimeStatus:
    """What the process got: SCHED_FIFO at ``priority``, locked memory, and one line per thing it did not get."""

    realtime: bool = False
    priority: int | None = None
    memory_locked: bool = False
    messages: list[str] = field(default_factory=list)


def enable_realtime(priority: int | None, lock_memory: bool = True) -> RealtimeStatus:
    """SCHED_FIFO at ``priority`` (1..99) and ``mlockall(MCL_CURRENT | MCL_FUTURE)``; never raises for a
    permission problem (EPERM: not root and no CAP_SYS_NICE / CAP_IPC_LOCK / rtprio limit), it says so."""
    status = RealtimeStatus()
    if priority is None:
        return status
    if not hasattr(os, "sched_setscheduler"):
        status.messages.append("SCHED_FIFO is not available on this platform; running at normal priority")
        return status
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise ConfigError("--rt-priority", f"must be in {lo}..{hi}, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        status.messages.append(f"SCHED_FIFO priority {priority} not permitted (needs root, CAP_SYS_NICE or an "
                               f"rtprio limit); running at normal priority")
    except OSError as exc:
        status.messages.append(f"SCHED_FIFO priority {priority} failed ({exc.strerror}); running at normal priority")
    else:
        status.realtime, status.priority = True, priority
    if lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            status.memory_locked = True
        else:
            err = ctypes.get_errno()
            why = "not permitted (needs CAP_IPC_LOCK or a memlock limit)" if err in (errno.EPERM, errno.ENOMEM) \
                else os.strerror(err)
            status.messages.append(f"mlockall {why}; memory is not locked")
    return status


# -- a bus that survives the interface going down -------------------------------------------------------------

@dataclass
class Outage:
    """The interface was unusable from ``down_ns`` (the first failure) to ``up_ns`` (the next frame through)."""

    down_ns: int
    up_ns: int | None = None
    reason: str = ""


class ResilientBus(can.BusABC):
    """A bus from ``open_bus()`` that never raises on send or receive: a failure is counted (``errors``), the
    socket is closed, and it is reopened at most once per ``retry_ns`` until a send or a receive succeeds again.

    While it is down, ``recv`` sleeps its timeout (so a caller's loop keeps its pace) and sends are dropped
    (``dropped``). ``log`` (a python-can writer, e.g. ``can.Logger("x.log")``) gets every frame received and
    every frame sent, stamped with ``wall()``. A full transmit queue (ENOBUFS) drops the frame without closing.
    """

    def __init__(self, open_bus: Callable[[], can.BusABC], *, channel: str = "", retry_ns: int = 100_000_000,
                 clock: Callable[[], int] = time.monotonic_ns, sleep: Callable[[float], None] = time.sleep,
                 wall: Callable[[], float] = time.time, log: Any = None) -> None:
        super().__init__(channel=channel)
        self.channel_info = f"resilient:{channel}"
        self._open_bus = open_bus
        self._retry_ns = retry_ns
        self._clock = clock
        self._sleep = sleep
        self._wall = wall
        self.log = log
        self.inner: can.BusABC | None = None
        self.up = False  # a frame went through since the last (re)open
        self.errors = 0
        self.reopens = 0
        self.dropped = 0
        self.frames_logged = 0
        self.outages: list[Outage] = []
        self.errors_by_kind: Counter = Counter()
        self._next_try = 0
        self._channel = channel
        self._connect(first=True)

    # python-can's BusABC wants this; recv is overridden.
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:  # pragma: no cover
        return None, False

    def _connect(self, first: bool = False) -> None:
        self._next_try = self._clock() + self._retry_ns
        try:
            self.inner = self._open_bus()
        except Exception as exc:  # noqa: BLE001 - cannot open now: counted, retried next period
            self.inner = None
            if first:
                raise
            self._fail("open", exc)
            return
        if not first:
            self.reopens += 1

    def _fail(self, what: str, exc: BaseException) -> None:
        self.errors += 1
        self.errors_by_kind[what] += 1
        if self.up or not self.outages or self.outages[-1].up_ns is not None:
            self.outages.append(Outage(self._clock(), None, f"{what}: {exc}"))
        self.up = False
        if self.inner is not None:
            try:
                self.inner.shutdown()
            except Exception:  # noqa: BLE001 - the socket is being thrown away anyway
                pass
            self.inner = None

    def _ok(self) -> None:
        if not self.up:
            self.up = True
            if self.outages and self.outages[-1].up_ns is None:
                self.outages[-1].up_ns = self._clock()

    @property
    def down(self) -> bool:
        return self.outages != [] and self.outages[-1].up_ns is None

    def _ensure(self) -> bool:
        if self.inner is None and self._clock() >= self._next_try:
            self._connect()
        return self.inner is not None

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if not self._ensure():
            self._sleep(timeout or 0.0)
            return None
        assert self.inner is not None
        try:
            msg = self.inner.recv(timeout=timeout)
        except (can.CanError, OSError) as exc:
            self._fail("recv", exc)
            return None
        if msg is not None:
            self._ok()
            self._write(msg)
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._ensure():
            self.dropped += 1
            return
        assert self.inner is not None
        try:
            self.inner.send(msg, timeout=timeout)
        except (can.CanError, OSError) as exc:
            if getattr(exc, "error_code", None) == errno.ENOBUFS or getattr(exc, "errno", None) == errno.ENOBUFS:
                self.errors += 1
                self.errors_by_kind["tx_queue_full"] += 1
                self.dropped += 1
                return
            self.dropped += 1
            self._fail("send", exc)
            return
        self._ok()
        msg.timestamp = self._wall()
        self._write(msg)

    def _write(self, msg: can.Message) -> None:
        if self.log is not None:
            msg.channel = self._channel or msg.channel
            self.log.on_message_received(msg)
            self.frames_logged += 1

    def flush(self) -> None:
        file = getattr(self.log, "file", None)
        if file is not None:
            file.flush()

    def shutdown(self) -> None:
        if self.inner is not None:
            try:
                self.inner.shutdown()
            finally:
                self.inner = None
        if self.log is not None:
            self.log.stop()
            self.log = None
        super().shutdown()


def open_interface(interface: str, channel: str, can_filters: list[dict[str, int]] | None = None) -> can.BusABC:
    """A python-can bus on ``channel``; ``ConfigError`` naming ``--channel`` if it cannot be opened."""
    if interface not in INTERFACES:
        raise ConfigError("--interface", f"must be one of {', '.join(INTERFACES)}, got {interface!r}")
    try:
        return can.Bus(interface=interface, channel=channel, receive_own_messages=False, can_filters=can_filters)
    except (OSError, can.CanError, ValueError) as exc:
        raise ConfigError("--channel", f"cannot open {interface} bus on {channel}: {exc}") from None


def listened_ids(node: ControllerNode) -> list[int]:
    """The frame IDs ``node`` uses (its tracked messages), for the kernel's receive filter: the node then spends
    no time on other followers' traffic. Frames with these IDs are still checked and counted as the node does."""
    keys = getattr(node, "_latest", None)
    if not keys:
        return []
    return sorted({can_dbc.frame_id(t, i) for t, i in keys})


# -- the process ------------------------------------------------------------------------------------------------

@dataclass
class NodeOptions:
    channel: str
    follower: int
    interface: str = "socketcan"
    config: SdhlConfig = field(default_factory=SdhlConfig)
    build_dir: Path = DEFAULT_BUILD_DIR
    rt_priority: int | None = None
    lock_memory: bool = True  # with rt_priority: mlockall as well
    log: Path | None = None
    duration: float | None = None  # seconds of running (None: until SIGTERM/SIGINT)
    trigger: bool = True  # step on this follower's VehiclePosition frame (else at the deadline only)
    budget_ms: float = 10.0
    filters: bool = True  # kernel receive filter on the IDs the node uses
    safety: bool = True  # the node's safety layer (--safety on|off)

    def __post_init__(self) -> None:
        if not 1 <= self.follower <= can_dbc.MAX_FOLLOWERS:
            raise ConfigError("--follower", f"must be in 1..{can_dbc.MAX_FOLLOWERS}, got {self.follower}")
        if self.interface not in INTERFACES:
            raise ConfigError("--interface", f"must be one of {', '.join(INTERFACES)}, got {self.interface!r}")
        if not self.channel:
            raise ConfigError("--channel", "must name a CAN interface (e.g. can0, vcan0)")
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError("--duration", f"must be > 0 seconds, got {self.duration}")
        if not (math.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise ConfigError("--budget-ms", f"must be > 0, got {self.budget_ms}")


def _percentiles(values_ns: list[int]) -> dict[str, float | None]:
    if not values_ns:
        return {"median_us": None, "p99_us": None, "max_us": None}
    xs = sorted(values_ns)

    def pct(q: float) -> float:
        return xs[min(len(xs) - 1, max(0, math.ceil(q * len(xs)) - 1))] / 1e3

    return {"median_us": pct(0.5), "p99_us": pct(0.99), "max_us": xs[-1] / 1e3}


class NodeProcess:
    """Follower ``options.follower``'s controller on ``options.channel``: ``run()`` until the duration is over or
    ``request_stop()`` (a signal handler's job), then ``stats()``."""

    def __init__(self, options: NodeOptions, *, node: ControllerNode | None = None,
                 open_bus: Callable[[], can.BusABC] | None = None, clock: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep, wall: Callable[[], float] = time.time) -> None:
        self.options = o = options
        self.clock = clock
        if node is None:
            period_ns = round(o.config.vehicle.dt * 1e9)
            controller = Controller(o.config, build_dir=o.build_dir)  # refuses a library that does not match
            node = ControllerNode(o.follower, controller=controller, safety=o.safety,
                                  timing=NodeTiming(period_ns=period_ns, budget_ns=round(o.budget_ms * 1e6)))
        self.node = node
        self.period_ns = node.timing.period_ns
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in listened_ids(node)] \
            if o.filters else None
        opener = open_bus or (lambda: open_interface(o.interface, o.channel, filters))
        log = None
        if o.log is not None:
            try:
                o.log.parent.mkdir(parents=True, exist_ok=True)
                log = can.Logger(str(o.log))
            except OSError as exc:
                raise ConfigError("--log", f"cannot write {o.log}: {exc.strerror or exc}") from None
        self.bus = ResilientBus(opener, channel=o.channel, retry_ns=self.period_ns, clock=clock, sleep=sleep,
                                wall=wall, log=log)
        trigger = can_dbc.frame_id(VehiclePosition, o.follower) if o.trigger else None
        self.runner = RealtimeRunner(node, self.bus, period_ns=self.period_ns, budget_ns=round(o.budget_ms * 1e6),
                                     clock=clock, trigger_id=trigger, poll_s=0.05)
        self.encoder = can_dbc.Encoder()
        self.realtime = RealtimeStatus()
        self.mode_steps: Counter = Counter()
        self.steps_while_down = 0
        self.started_ns: int | None = None
        self.ended_ns: int | None = None

    def request_stop(self) -> None:
        self.runner.stop = True

    def solver_status(self) -> SolverStatus:
        if self.node.faults & Fault.SOLVER_FAULT:
            return SolverStatus.FAILED
        return SolverStatus.NOT_RUN if self.node.last_result is None else SolverStatus.OK

    def heartbeat(self) -> list[can.Message]:
        """This period's heartbeat (after the command), and the per-period bookkeeping: log flush, mode time."""
        node, cap = self.node, HEARTBEAT_COUNT_MAX
        self.mode_steps[node.mode.name] += 1
        if self.bus.down:
            self.steps_while_down += 1
        self.bus.flush()
        return [self.encoder.encode(NodeHeartbeat(
            index=node.k, mode=node.mode, solver_status=self.solver_status(),
            deadline_misses=min(self.runner.timing.deadline_misses, cap),
            rejected_frames=min(sum(node.stats.rejected.values()), cap), bus_errors=min(self.bus.errors, cap),
            realtime=self.realtime.realtime, memory_locked=self.realtime.memory_locked))]

    def run(self, realtime: RealtimeStatus | None = None) -> dict[str, Any]:
        if realtime is not None:
            self.realtime = realtime
        o = self.options
        n_steps = None if o.duration is None else max(1, round(o.duration * 1e9 / self.period_ns))
        self.started_ns = self.clock()
        try:
            self.runner.run(n_steps, extra=self.heartbeat)
        finally:
            self.ended_ns = self.clock()
            self.bus.flush()
        return self.stats()

    def close(self) -> None:
        self.bus.shutdown()

    def stats(self) -> dict[str, Any]:
        node, runner, bus = self.node, self.runner, self.bus
        t0 = self.started_ns or 0
        end = self.ended_ns if self.ended_ns is not None else self.clock()
        compute = _percentiles(node.stats.compute_ns)
        return {
            "follower": node.k,
            "channel": self.options.channel,
            "interface": self.options.interface,
            "run_time_s": (end - t0) / 1e9,
            "steps": node.stats.steps,
            "mode": node.mode.name,
            "steps_per_mode": dict(self.mode_steps),
            # the online estimate of the leader model (None: adaptation off)
            "adaptation": None if getattr(node.controller, "estimator", None) is None
            else node.controller.estimator.state(),
            "mode_changes": [{"t": (ch.at_ns - t0) / 1e9, "from": ch.old.name, "to": ch.new.name,
                              "faults": [f.name for f in Fault if f and f in ch.faults]} for ch in node.mode_changes],
            "deadline_misses": runner.timing.deadline_misses,
            "late_starts": runner.timing.late_starts,
            "triggered_steps": runner.triggered_steps,
            "resyncs": runner.resyncs,
            "trigger_to_send": _percentiles(runner.trigger_to_send_ns),
            "compute": compute,
            "compute_histogram": runner.timing.as_dict(),
            "received": node.stats.received,
            "accepted": node.stats.accepted,
            "ignored": node.stats.ignored,
            "rejected": dict(node.stats.rejected),
            "solver_failures": node.stats.solver_failures,
            "bus": {"errors": bus.errors, "errors_by_kind": dict(bus.errors_by_kind), "reopens": bus.reopens,
                    "dropped_frames": bus.dropped, "steps_while_down": self.steps_while_down,
                    "outages": [{"down_s": (x.down_ns - t0) / 1e9,
                                 "up_s": None if x.up_ns is None else (x.up_ns - t0) / 1e9, "reason": x.reason}
                                for x in bus.outages]},
            "realtime": {"sched_fifo": self.realtime.realtime, "priority": self.realtime.priority,
                         "memory_locked": self.realtime.memory_locked, "messages": self.realtime.messages},
            "log": None if self.options.log is None else str(self.options.log),
            "frames_logged": bus.frames_logged,
        }


# -- sdhl node --check ------------------------------------------------------------------------------------------

def check(options: NodeOptions) -> list[dict[str, Any]]:
    """The library, the DBC and the interface, each ``{"check", "ok", "detail"}``; never raises for a failure."""
    results: list[dict[str, Any]] = []

    def record(name: str, fn: Callable[[], str]) -> None:
        try:
            results.append({"check": name, "ok": True, "detail": fn()})
        except Exception as exc:  # noqa: BLE001 - each check reports its own failure as one line
            results.append({"check": name, "ok": False, "detail": f"{type(exc).__name__}: {exc}"})

    def library() -> str:
        ctrl = Controller(options.config, build_dir=options.build_dir)
        return f"{options.config.controller} solver loaded from {options.build_dir} and matches the configuration " \
               f"({type(ctrl).__name__})"

    def dbc() -> str:
        db = can_dbc.load_database()
        k = options.follower
        needed = [can_dbc.frame_id(t, k) for t in can_dbc.FOLLOWER_MESSAGE_TYPES] + \
            [can_dbc.frame_id(t) for t in can_dbc.LEADER_MESSAGE_TYPES]
        missing = [hex(i) for i in needed if i not in {m.frame_id for m in db.messages}]
        if missing:
            raise ValueError(f"{can_dbc.DBC_PATH} lacks frames {', '.join(missing)}")
        beat = NodeHeartbeat(k, Mode.SDHL, SolverStatus.OK, 0, 0, 0)
        if can_dbc.decode(can_dbc.encode(beat, 0)).message != beat:
            raise ValueError("NodeHeartbeat does not survive encode/decode")
        return f"{can_dbc.DBC_PATH.name}: {len(db.messages)} messages, follower {k}'s frames and heartbeat present"

    def interface() -> str:
        ch = options.channel
        if options.interface == "socketcan":
            flags = Path(f"/sys/class/net/{ch}/flags")
            if not flags.exists():
                raise ValueError(f"no network interface {ch} (ip link add dev {ch} type vcan, or bring up can0)")
            if not int(flags.read_text(), 16) & 0x1:
                raise ValueError(f"{ch} is down (ip link set {ch} up)")
        bus = open_interface(options.interface, ch)
        bus.shutdown()
        return f"{options.interface} bus on {ch} opens"

    record("library", library)
    record("dbc", dbc)
    record("interface", interface)
    return results
