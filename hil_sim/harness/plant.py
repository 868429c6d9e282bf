"""``sdhl plant``: the hil_sim world as a standalone real-time process that talks to controllers only over CAN.

Like a HIL rig driving real ECUs: every period ``n`` (absolute deadlines ``T(n) = t0 + n * dt`` on the monotonic
clock) the plant

1. applies the commands it received during period ``n - 1`` and advances the world by ``dt``;
2. broadcasts what the vehicles measure at ``t(n)``: the leader's state, radar and position, and for every
   follower its ego sensors, range rate, V2V state and position (the same frames as ``sdhl sil``: they are built
   by :meth:`hil_sim.sil.SilRun.vehicle_frames`);
3. until ``T(n + 1)``, takes the frames the controllers send: each ``AccelCommand_k`` is bounds-checked (the
   actuator's envelope [a_emergency, a_max]; below a_min counts as ``commands_below_comfort``), and
   the first one of the period gives follower ``k``'s **command latency**: from the moment the plant sent
   follower ``k``'s last sensor frame of the period (``VehiclePosition_k``, the node's trigger) to the
   command's arrival. A command later than ``late_ms`` is *late*; a period without one is *missing*.

The actuator of a real car does not hold a stale command forever: a follower that has had no command for
``command_timeout_periods`` periods is braked by its actuator (``actuator_stop_decel`` until standstill,
mode ``STOP`` in the trajectories, ``actuator_timeouts`` counted) until commands arrive again.

Before the clock starts the plant can wait for the controllers (``wait_nodes_s``): it broadcasts the initial
state every period, the world frozen at ``t = 0``, until every follower has sent a command. Files, as
``sdhl sil`` writes them: ``trajectories.csv``, ``metrics.json`` (``"partial": true`` until the run completes)
and a candump ``can.log`` of every frame on the bus (the plant's and the controllers'), flushed each period.
"""

from __future__ import annotations

import csv
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable

import can
import numpy as np

import can_dbc
from can_dbc import AccelCommand, Mode, NodeHeartbeat, VehiclePosition
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.runner import histogram_bucket, histogram_labels

from ..traffic.metrics import summarize
from ..traffic.vehicles import FOLLOWER_EMERGENCY_DECEL
from ..traffic.profiles import PiecewiseAccelProfile
from .sil import SilRun, _write_json, write_new_rows
from ..traffic.world import TRAJECTORY_COLUMNS, World, follower_vehicle

# Command-latency histogram bucket upper edges [ms] (the last bucket is open).
LATENCY_EDGES_MS = (1, 2, 5, 10, 20, 50, 100)
_COMMAND_RESOLUTION = 0.005  # half the 0.01 m/s^2 step of AccelDesired


@dataclass
class PlantOptions:
    profile: PiecewiseAccelProfile
    channel: str
    n_followers: int = 2
    interface: str = "socketcan"
    duration: float | None = None
    seed: int = 0
    config: SdhlConfig = field(default_factory=SdhlConfig)
    out: Path = Path("build") / "plant"
    leader_gap: float | None = None
    late_ms: float = 50.0
    command_timeout_periods: int = 3
    actuator_stop_decel: float = 2.0
    wait_nodes_s: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.n_followers <= can_dbc.MAX_FOLLOWERS:
            raise ConfigError("--followers", f"must be in 1..{can_dbc.MAX_FOLLOWERS}, got {self.n_followers}")
        if self.interface not in ("socketcan", "virtual"):
            raise ConfigError("--interface", f"must be socketcan or virtual, got {self.interface!r}")
        for name, value in (("--late-ms", self.late_ms), ("--actuator-stop-decel", self.actuator_stop_decel)):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(name, f"must be > 0, got {value}")
        if not (math.isfinite(self.wait_nodes_s) and self.wait_nodes_s >= 0):
            raise ConfigError("--wait-nodes", f"must be >= 0 seconds, got {self.wait_nodes_s}")
        if self.command_timeout_periods < 1:
            raise ConfigError("--command-timeout", f"must be >= 1 period, got {self.command_timeout_periods}")


@dataclass
class FollowerLink:
    """What the plant saw of follower ``k``'s controller."""

    k: int
    latencies_ns: list[int] = field(default_factory=list)
    histogram: list[int] = field(default_factory=lambda: [0] * (len(LATENCY_EDGES_MS) + 1))
    commanded: int = 0  # periods with at least one command
    missing: int = 0  # periods without one
    late: int = 0  # periods whose first command came more than late_ms after the trigger frame
    extra: int = 0  # further commands in a period
    missing_at: list[float] = field(default_factory=list)  # world time of each missing period
    heartbeat: NodeHeartbeat | None = None
    heartbeats: int = 0
    actuator_timeouts: int = 0  # times the actuator started braking for want of commands
    stopped_steps: int = 0

    def record(self, latency_ns: int, late_ns: int) -> None:
        self.latencies_ns.append(latency_ns)
        self.commanded += 1
        if latency_ns > late_ns:
            self.late += 1
        self.histogram[histogram_bucket(latency_ns / 1e6, LATENCY_EDGES_MS)] += 1

    def summary(self) -> dict[str, Any]:
        xs = np.array(self.latencies_ns, dtype=float) / 1e6
        labels = histogram_labels(LATENCY_EDGES_MS, "ms")

        def pct(q: float) -> float | None:
            return float(np.percentile(xs, q)) if xs.size else None

        hb = self.heartbeat
        return {
            "follower": self.k, "commanded_periods": self.commanded, "missing": self.missing, "late": self.late,
            "extra_commands": self.extra,
            "latency_ms": {"median": pct(50), "p90": pct(90), "p99": pct(99),
                           "max": float(xs.max()) if xs.size else None},
            "histogram": dict(zip(labels, self.histogram)),
            "missing_at": self.missing_at[:200],
            "actuator_timeouts": self.actuator_timeouts, "actuator_stop_steps": self.stopped_steps,
            "heartbeats": self.heartbeats,
            "last_heartbeat": None if hb is None else {
                "mode": hb.mode.name, "solver_status": hb.solver_status.name, "deadline_misses": hb.deadline_misses,
                "rejected_frames": hb.rejected_frames, "bus_errors": hb.bus_errors, "realtime": hb.realtime,
                "memory_locked": hb.memory_locked},
        }


class Plant:
    """The world on a CAN bus, paced by ``clock``; ``run()`` returns the metrics and writes the files."""

    def __init__(self, options: PlantOptions, *, bus: can.BusABC | None = None,
                 clock: Callable[[], int] = time.monotonic_ns, wall: Callable[[], float] = time.time) -> None:
        self.options = o = options
        self.config = o.config
        self.world = World(o.profile, o.n_followers, config=o.config, seed=o.seed, duration=o.duration,
                           leader_gap=o.leader_gap)
        self.encoder = can_dbc.Encoder()
        self.dt_ns = round(o.config.vehicle.dt * 1e9)
        self.clock = clock
        self.wall = wall
        if bus is None:
            try:
                bus = can.Bus(interface=o.interface, channel=o.channel, receive_own_messages=False)
            except (OSError, can.CanError, ValueError) as exc:
                raise ConfigError("--channel", f"cannot open {o.interface} bus on {o.channel}: {exc}") from None
        self.bus = bus
        ks = range(1, o.n_followers + 1)
        self.links = {k: FollowerLink(k) for k in ks}
        self.commands = {k: 0.0 for k in ks}
        self.modes = {k: Mode.SDHL.name for k in ks}
        self._since_command = {k: 0 for k in ks}
        self._trigger_ids = {can_dbc.frame_id(VehiclePosition, k): k for k in ks}
        self._sent_at: dict[int, int] = {}
        self._got: dict[int, bool] = {k: False for k in ks}
        self.sim_rejected: Counter = Counter()
        self.commands_checked = 0
        self.commands_out_of_bounds: list[dict[str, Any]] = []
        self.commands_below_comfort = 0  # in [a_emergency, a_min): only a node's safety layer sends these
        self.broadcast_lag_ns: list[int] = []  # per period: how late the plant itself was
        self.log_frames = 0
        self.stop = False
        self.waited_s = 0.0
        self.realtime: dict[str, Any] = {"sched_fifo": False}  # what the caller got (sdhl plant --rt-priority)
        self._log: Any = None
        self._csv: IO[str] | None = None
        self._csv_writer: Any = None
        self._rows_written = 0

    # SilRun.vehicle_frames reads ``world``, ``encoder`` and ``_sensed``: the plant's frames are the SIL's.
    vehicle_frames = SilRun.vehicle_frames

    def _sensed(self, t: float, vehicle: int, values: Any) -> Any:
        return values

    def request_stop(self) -> None:
        self.stop = True

    # -- bus ------------------------------------------------------------------------------------------------------

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError):
            self.sim_rejected["send_failed"] += 1
            return
        now = self.clock()
        k = self._trigger_ids.get(msg.arbitration_id)
        if k is not None:
            self._sent_at[k] = now
        msg.timestamp = self.wall()
        self._write(msg)

    def _write(self, msg: can.Message) -> None:
        if self._log is not None:
            msg.channel = self.options.channel
            self._log.on_message_received(msg)
            self.log_frames += 1

    def _receive_until(self, deadline: int) -> None:
        while not self.stop:
            now = self.clock()
            if now >= deadline:
                return
            try:
                msg = self.bus.recv(timeout=min((deadline - now) / 1e9, 0.05))
            except (can.CanError, OSError):
                self.sim_rejected["recv_failed"] += 1
                continue
            if msg is not None:
                self._take(msg, self.clock())

    def _take(self, msg: can.Message, at: int) -> None:
        self._write(msg)
        try:
            m = can_dbc.decode(msg).message
        except can_dbc.FrameError as exc:
            self.sim_rejected[exc.reason] += 1
            return
        if isinstance(m, NodeHeartbeat) and m.index in self.links:
            self.links[m.index].heartbeat = m
            self.links[m.index].heartbeats += 1
        if not isinstance(m, AccelCommand):
            return
        self.commands_checked += 1
        # Over CAN the plant cannot tell which command a node's safety layer set (the SIL, which can, checks
        # [a_emergency, a_max] for those and [a_min, a_max] for the rest): here a command is out of bounds outside
        # the actuator's envelope [a_emergency, a_max], and one below the comfort bound a_min is counted apart.
        vmin, vmax = self.config.vehicle.a_min, self.config.vehicle.a_max
        if not FOLLOWER_EMERGENCY_DECEL - _COMMAND_RESOLUTION <= m.accel <= vmax + _COMMAND_RESOLUTION:
            self.commands_out_of_bounds.append({"t": self.world.t, "follower": m.index, "accel": m.accel})
        elif m.accel < vmin - _COMMAND_RESOLUTION:
            self.commands_below_comfort += 1
        link = self.links.get(m.index)
        if link is None:
            return
        if self._got[m.index]:
            link.extra += 1
        else:
            sent = self._sent_at.get(m.index)
            if sent is not None:
                link.record(at - sent, round(self.options.late_ms * 1e6))
            self._got[m.index] = True
        # the freshest command of the period is what the actuator holds
        self.commands[m.index] = m.accel
        self.modes[m.index] = Mode(m.mode).name

    # -- the loop -------------------------------------------------------------------------------------------------

    def _broadcast(self) -> None:
        for msg in self.vehicle_frames(self.world.t):
            self._send(msg)
        for k in self._got:
            self._got[k] = False

    def _close_period(self) -> None:
        """Account for the period that ends now and set what each actuator applies over the next ``dt``."""
        for k, link in self.links.items():
            if self._got[k]:
                self._since_command[k] = 0
                continue
            link.missing += 1
            link.missing_at.append(round(self.world.t, 3))
            self._since_command[k] += 1
            if self._since_command[k] >= self.options.command_timeout_periods:
                if self._since_command[k] == self.options.command_timeout_periods:
                    link.actuator_timeouts += 1
                link.stopped_steps += 1
                # the actuator's own controlled stop: brake until standstill, then hold
                v = self.world.speed(follower_vehicle(k))
                self.commands[k] = -self.options.actuator_stop_decel if v > 0.05 else 0.0
                self.modes[k] = Mode.STOP.name

    def _wait_for_nodes(self) -> None:
        """Broadcast the initial state each period until every follower has commanded (or the wait is over)."""
        o = self.options
        if o.wait_nodes_s <= 0:
            return
        start = self.clock()
        seen: set[int] = set()
        n = 0
        while not self.stop and self.clock() - start < o.wait_nodes_s * 1e9:
            self._broadcast()
            self._receive_until(start + (n + 1) * self.dt_ns)
            seen |= {k for k, got in self._got.items() if got}
            n += 1
            if len(seen) == len(self.links):
                break
        self.waited_s = (self.clock() - start) / 1e9
        if len(seen) < len(self.links):
            missing = sorted(set(self.links) - seen)
            raise ConfigError("--wait-nodes", f"no command from follower(s) {missing} within {o.wait_nodes_s} s")
        # the warm-up does not count: its latencies are the nodes' start-up, not the run's
        for k in self.links:
            self.links[k] = FollowerLink(k, heartbeat=self.links[k].heartbeat, heartbeats=self.links[k].heartbeats)

    def run(self) -> dict[str, Any]:
        o = self.options
        o.out.mkdir(parents=True, exist_ok=True)
        json_path = o.out / "metrics.json"
        _write_json(json_path, {"partial": True, "status": "running", "scenario": o.profile.name})
        self._log = can.Logger(str(o.out / "can.log"))
        self._csv = (o.out / "trajectories.csv").open("w", newline="")
        self._csv_writer = csv.writer(self._csv)
        self._csv_writer.writerow(TRAJECTORY_COLUMNS)
        partial = True
        error: str | None = None
        wall0 = time.perf_counter()
        try:
            self._wait_for_nodes()
            n_steps = self.world.n_steps
            t0 = self.clock()
            self._broadcast()
            for n in range(1, n_steps + 1):
                deadline = t0 + n * self.dt_ns
                self._receive_until(deadline)
                if self.stop:
                    break
                self.broadcast_lag_ns.append(self.clock() - deadline)
                self._close_period()
                self.world.step(self.commands, self.modes)
                self._flush()
                if n < n_steps:
                    self._broadcast()
            partial = self.stop
            if self.stop:
                error = "stopped by a signal"
        except ConfigError:
            raise
        except Exception as exc:  # noqa: BLE001 - the files below are written whatever ended the run
            error = f"{type(exc).__name__}: {exc}"
            raise
        finally:
            metrics = self.metrics(time.perf_counter() - wall0, partial, error)
            self._flush(final=True)
            self._log.stop()
            self._log = None
            assert self._csv is not None
            self._csv.close()
            _write_json(json_path, metrics)
            self.metrics_path = json_path
        return metrics

    def _flush(self, final: bool = False) -> None:
        self._rows_written = write_new_rows(self.world, self._csv_writer, self._rows_written, final)
        assert self._csv is not None
        self._csv.flush()
        file = getattr(self._log, "file", None)
        if file is not None:
            file.flush()

    def close(self) -> None:
        self.bus.shutdown()

    # -- results --------------------------------------------------------------------------------------------------

    def metrics(self, wall_s: float, partial: bool, error: str | None) -> dict[str, Any]:
        traj = self.world.trajectories()
        m: dict[str, Any] = summarize(traj) if traj.t.size >= 2 else {}
        dt = self.config.vehicle.dt
        ks = list(self.links)
        time_in_mode = {mode.name: [float(np.count_nonzero(traj.mode[:-1, traj.follower(k)] == mode.name) * dt)
                                    for k in ks] for mode in Mode}
        mode_changes = []
        for k in ks:
            col = traj.mode[:-1, traj.follower(k)]
            for i in range(1, col.size):
                if col[i] != col[i - 1]:
                    mode_changes.append({"t": float(traj.t[i]), "follower": k, "from": str(col[i - 1]),
                                         "to": str(col[i])})
        followers = [self.links[k].summary() for k in ks]
        all_lat = np.array([x for k in ks for x in self.links[k].latencies_ns], dtype=float) / 1e6
        m.update({
            "scenario": self.options.profile.name, "n_followers": self.options.n_followers, "seed": self.options.seed,
            "bus": self.options.interface, "channel": self.options.channel, "realtime": True, "plant": True,
            "partial": partial, "error": error, "steps": int(traj.t.size - 1),
            "collisions_detail": [{"t": c.t, "front": c.front, "rear": c.rear} for c in self.world.collisions],
            "missed_commands": sum(f["missing"] for f in followers),
            "late_commands": sum(f["late"] for f in followers),
            "late_ms": self.options.late_ms,
            "command_latency_ms": {
                "median": float(np.percentile(all_lat, 50)) if all_lat.size else None,
                "p90": float(np.percentile(all_lat, 90)) if all_lat.size else None,
                "p99": float(np.percentile(all_lat, 99)) if all_lat.size else None,
                "max": float(all_lat.max()) if all_lat.size else None},
            "followers": followers,
            "time_in_mode": time_in_mode, "mode_changes": mode_changes,
            "commands_checked": self.commands_checked, "commands_out_of_bounds": len(self.commands_out_of_bounds),
            "commands_below_comfort": self.commands_below_comfort,
            "commands_out_of_bounds_detail": self.commands_out_of_bounds[:20],
            "sim_rejected_frames": dict(self.sim_rejected), "plant_broadcast_lag_ms": _lag(self.broadcast_lag_ns),
            "can_frames_logged": self.log_frames, "waited_for_nodes_s": self.waited_s, "wall_time_s": wall_s,
            "scheduling": self.realtime,
        })
        return m


def _lag(values_ns: list[int]) -> dict[str, float | None]:
    xs = np.array(values_ns, dtype=float) / 1e6
    if not xs.size:
        return {"median": None, "p99": None, "max": None}
    return {"median": float(np.percentile(xs, 50)), "p99": float(np.percentile(xs, 99)), "max": float(xs.max())}
