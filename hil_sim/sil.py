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
paces the loop by absolute monotonic deadlines. Sensor values beyond a signal's DBC range saturate there
(a radar's maximum range, say), as a real sensor does.
"""

from __future__ import annotations

import csv
import json
import math
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import can
import numpy as np

import can_dbc
from can_dbc import AccelCommand, EgoRangeRate, EgoSensors, LeaderPosition, LeaderRadar, LeaderState, Mode
from can_dbc import VehiclePosition, VehicleState
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.errors import ConfigError, SdhlError
from sdhl_runtime.node import ControllerNode
from sdhl_runtime.runner import LockstepRunner, drain
from sdhl_runtime.solver import DEFAULT_BUILD_DIR, Controller

from .metrics import summarize
from .profiles import PiecewiseAccelProfile
from .world import TRAJECTORY_COLUMNS, World

BUSES = ("virtual", "socketcan")
# DBC ranges a sensor saturates at (see can_dbc/sdhl.dbc)
_SPEED_MAX = 80.0
_ACCEL_ABS = 20.0
_GAP_MAX = 300.0
_RATE_ABS = 40.0


def _sat(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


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
    # hooks for fault injection: a frame filter between the vehicles and the bus, per-node solver wrappers,
    # and a scheduled event list; see hil_sim.faults (issue 7)
    frame_filter: Callable[[float, can.Message], Iterable[can.Message]] | None = None
    on_step: Callable[[int, "SilRun"], None] | None = None

    def __post_init__(self) -> None:
        if self.bus not in BUSES:
            raise ConfigError("--bus", f"must be one of {', '.join(BUSES)}, got {self.bus!r}")
        if not 1 <= self.n_followers <= can_dbc.MAX_FOLLOWERS:
            raise ConfigError("--followers", f"must be in 1..{can_dbc.MAX_FOLLOWERS}, got {self.n_followers}")
        if not (math.isfinite(self.budget_ms) and self.budget_ms > 0):
            raise ConfigError("--budget-ms", f"must be > 0, got {self.budget_ms}")


@dataclass
class SilResult:
    metrics: dict[str, Any]
    trajectories_csv: Path | None
    metrics_json: Path | None
    can_log: Path | None
    partial: bool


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
                           leader_gap=o.leader_gap)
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
        self.nodes: list[ControllerNode] = []
        self.runners: list[LockstepRunner] = []
        for k in range(1, o.n_followers + 1):
            ctrl = shared if k == 1 else Controller(self.config, build_dir=o.build_dir)
            node = ControllerNode(k, controller=ctrl)
            self.nodes.append(node)
            self.runners.append(LockstepRunner(node, self._open(), budget_ns=round(o.budget_ms * 1e6),
                                               quiet_s=quiet))
        self.encoder = can_dbc.Encoder()
        self.commands = {k: 0.0 for k in range(1, o.n_followers + 1)}
        self.modes = {k: Mode.SDHL.name for k in range(1, o.n_followers + 1)}
        self.missed_commands = 0
        self.sim_rejected: Counter = Counter()
        self.depths: list[int] = []
        self.log_frames = 0
        self._log_writer: Any = None

    def _open(self) -> can.BusABC:
        bus = open_bus(self.options.bus, self.channel)
        self._buses.append(bus)
        return bus

    # -- the vehicles' side -----------------------------------------------------------------------------------

    def vehicle_frames(self) -> list[can.Message]:
        w, enc = self.world, self.encoder
        ls = w.leader_sensors()
        out = [
            enc.encode(LeaderState(_sat(ls.speed, 0, _SPEED_MAX), _sat(ls.accel, -_ACCEL_ABS, _ACCEL_ABS))),
            enc.encode(LeaderRadar(_sat(ls.radar_gap, 0, _GAP_MAX), _sat(ls.radar_range_rate, -_RATE_ABS, _RATE_ABS))),
            enc.encode(LeaderPosition(ls.position)),
        ]
        for k in range(1, w.n_followers + 1):
            fs = w.follower_sensors(k)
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

    # -- the loop ---------------------------------------------------------------------------------------------

    def step(self, n: int) -> None:
        o, w = self.options, self.world
        t = n * self.config.vehicle.dt
        now_ns = n * self.dt_ns
        for msg in self.vehicle_frames():
            for out in (o.frame_filter(t, msg) if o.frame_filter else (msg,)):
                self.sim_bus.send(out)
        for runner in self.runners:
            runner.step(now_ns)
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
        w.step(self.commands, self.modes)
        self._log(t)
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
            self._log_writer = can.Logger(str(log_path))
        else:
            self._log_writer = _NullWriter()
        n_steps = self.world.n_steps
        period = self.config.vehicle.dt
        t_start = time.monotonic()
        late = 0
        error: BaseException | None = None
        try:
            for n in range(n_steps):
                if o.realtime:
                    delay = t_start + n * period - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    elif delay < -period:
                        late += 1
                self.step(n)
                if progress is not None:
                    progress(n + 1, n_steps)
            partial = False
        except (KeyboardInterrupt, SdhlError) as exc:
            error = exc
        finally:
            wall = time.perf_counter() - wall0
            metrics = self.metrics(wall, partial, late)
            if error is not None:
                metrics["error"] = f"{type(error).__name__}: {error}"
            if o.out is not None:
                self._log_writer.stop()
                csv_path = o.out / "trajectories.csv"
                write_trajectories(self.world, csv_path)
                json_path = o.out / "metrics.json"
                json_path.write_text(json.dumps(_json_safe(metrics), indent=2, allow_nan=False) + "\n")
            self.close()
        if error is not None and not isinstance(error, KeyboardInterrupt):
            raise error
        return SilResult(metrics, csv_path, json_path, log_path, partial)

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
        })
        return m


def _json_safe(obj: Any) -> Any:
    """NaN/inf become null so every JSON reader can parse metrics.json."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    return obj


class _NullWriter:
    def on_message_received(self, msg: can.Message) -> None:
        pass

    def stop(self) -> None:
        pass


def write_trajectories(world: World, path: Path) -> None:
    """``t, vehicle, role, x, v, a, gap, u, mode``: one row per vehicle and step (DESIGN.md)."""
    traj = world.trajectories()
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRAJECTORY_COLUMNS)
        for t, vehicle, role, x, v, a, gap, u, mode in traj.rows():
            w.writerow([f"{t:.3f}", vehicle, role, f"{x:.4f}", f"{v:.4f}", f"{a:.4f}",
                        "" if gap is None else f"{gap:.4f}", "" if u is None else f"{u:.4f}", mode or ""])
