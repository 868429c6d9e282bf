"""The deployment processes on the host, without a CAN bus: an injected clock and fake buses.

``sdhl node``'s process (:mod:`sdhl_runtime.process`) runs against a fake bus that closes the loop with the
simulated world and whose link can go down (``can.CanOperationError`` on send and receive, as socketcan gives
ENETDOWN); ``sdhl plant`` (:mod:`hil_sim.plant`) runs against a fake bus whose "controllers" answer after a
chosen delay or not at all. The multi-process run on a real vcan0 is tests/test_vcan_multiprocess.py.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter, deque
from pathlib import Path

import can
import cantools
import pytest
from _solvers import ensure

import can_dbc
from can_dbc import AccelCommand, Mode, NodeHeartbeat, SolverStatus, VehiclePosition
from hil_sim.plant import Plant, PlantOptions
from hil_sim.profiles import Scenario
from sdhl_runtime import process as process_mod
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.process import NodeOptions, NodeProcess, ResilientBus, enable_realtime
from sdhl_runtime.runner import RealtimeRunner

ROOT = Path(__file__).resolve().parents[1]
MS = 1_000_000
PERIOD = 100 * MS
PHASE = 10 * MS  # the fake world's frames arrive 10 ms into each period of the node's first grid


@pytest.fixture(scope="module")
def build_dir() -> Path:
    return ensure(SdhlConfig())


def scenario(duration: float = 20.0) -> Scenario:
    return Scenario(case=2, accel=-4.0, range=3.0, duration=duration)


class LinkDown(can.CanOperationError):
    pass


class WorldBus(can.BusABC):
    """The simulated platoon behind a fake bus with a fake clock: every period, ``phase_ns`` after its start, the
    world steps with the last commands sent and its frames arrive; ``recv`` advances the clock instead of
    waiting. Between ``down`` times the link is down: send and recv raise, frames of that time are lost."""

    def __init__(self, clock: list[int], n_followers: int = 1, phase_ns: int = PHASE,
                 down: tuple[int, int] | None = None) -> None:
        self.clock = clock
        self._protocol = can.CanProtocol.CAN_20
        self.channel_info = "fake world"
        self.plant = Plant(PlantOptions(profile=scenario().profile(), channel="fake", n_followers=n_followers,
                                        duration=20.0), bus=self)
        self.world = self.plant.world
        self.commands = {k: 0.0 for k in range(1, n_followers + 1)}
        self.modes = {k: Mode.SDHL.name for k in self.commands}
        self.next_at = phase_ns
        self.down = down
        self.queue: deque[can.Message] = deque()
        self.sent: list[tuple[int, can.Message]] = []
        self.opens = 0

    def is_up(self, at: int | None = None) -> bool:
        at = self.clock[0] if at is None else at
        return self.down is None or not self.down[0] <= at < self.down[1]

    def _world(self) -> None:
        while self.clock[0] >= self.next_at:
            if self.next_at > PERIOD:  # the first broadcast is the initial state
                self.world.step(self.commands, self.modes)
            frames = self.plant.vehicle_frames(self.world.t)
            if self.is_up(self.next_at):  # frames sent while the link is down are lost
                self.queue.extend(frames)
            self.next_at += PERIOD

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if not self.is_up():
            self.clock[0] += int((timeout or 0) * 1e9)
            raise LinkDown("Error receiving: [Errno 100] Network is down")
        self._world()
        if self.queue:
            self.clock[0] += 20_000  # 20 us per frame
            return self.queue.popleft()
        self.clock[0] = min(self.clock[0] + int((timeout or 0) * 1e9), max(self.next_at, self.clock[0] + 1))
        self._world()
        return None

    def _recv_internal(self, timeout):  # pragma: no cover - recv is overridden
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self.is_up():
            raise LinkDown("Failed to transmit: [Errno 100] Network is down")
        self.clock[0] += 50_000  # 50 us per frame
        self.sent.append((self.clock[0], msg))
        decoded = can_dbc.decode(msg).message
        if isinstance(decoded, AccelCommand):
            self.commands[decoded.index] = decoded.accel
            self.modes[decoded.index] = decoded.mode.name

    def opener(self):  # socketcan binds to a down interface fine: the failure comes on send/recv
        def open_bus() -> can.BusABC:
            self.opens += 1
            return self
        return open_bus

    def shutdown(self) -> None:  # the fake survives the ResilientBus closing it
        pass


def node_process(build_dir: Path, bus: WorldBus, clock: list[int], tmp_path: Path, follower: int = 1,
                 duration: float = 8.0) -> NodeProcess:
    options = NodeOptions(channel="fake0", follower=follower, interface="virtual", build_dir=build_dir,
                          duration=duration, log=tmp_path / f"node{follower}.log")

    def sleep(s: float) -> None:
        clock[0] += int(s * 1e9)

    return NodeProcess(options, open_bus=bus.opener(), clock=lambda: clock[0], sleep=sleep, wall=lambda: clock[0] / 1e9)


def decoded_sent(bus: WorldBus, msg_type: type) -> list[tuple[int, object]]:
    out = []
    for t, m in bus.sent:
        d = can_dbc.decode(m).message
        if isinstance(d, msg_type):
            out.append((t, d))
    return out


# -- the node process ----------------------------------------------------------------------------------------

def test_node_process_commands_every_period_with_heartbeat_and_log(build_dir: Path, tmp_path: Path) -> None:
    clock = [0]
    bus = WorldBus(clock)
    proc = node_process(build_dir, bus, clock, tmp_path, duration=5.0)
    stats = proc.run()
    proc.close()
    commands = decoded_sent(bus, AccelCommand)
    assert len(commands) == stats["steps"] == 50
    # one command in every period of the world (the first one at start-up, before any data)
    per_period = Counter((t - PHASE) // PERIOD for t, _ in commands)
    assert [per_period[n] for n in range(49)] == [1] * 49
    # triggered on VehiclePosition_1: the command follows its inputs by the compute time, not by the phase
    assert stats["triggered_steps"] >= 48 and stats["resyncs"] == 1
    assert stats["trigger_to_send"]["p99_us"] < 5_000
    assert stats["mode"] == "SDHL" and stats["deadline_misses"] == 0 and stats["bus"]["errors"] == 0
    a_min, a_max = SdhlConfig().vehicle.a_min, SdhlConfig().vehicle.a_max
    assert all(a_min <= c.accel <= a_max for _, c in commands)
    beats = decoded_sent(bus, NodeHeartbeat)
    assert len(beats) == len(commands)
    assert beats[-1][1] == NodeHeartbeat(1, Mode.SDHL, SolverStatus.OK, 0, 0, 0, False, False)
    # the candump log holds every frame received and sent, decodable with cantools and the DBC alone
    db = cantools.database.load_file(can_dbc.DBC_PATH)
    frames = list(can.LogReader(str(tmp_path / "node1.log")))
    assert len(frames) == stats["frames_logged"] == stats["received"] + len(bus.sent)
    names = {db.get_message_by_frame_id(f.arbitration_id).name for f in frames}
    assert {"AccelCommand_1", "NodeHeartbeat_1", "EgoSensors_1", "LeaderState"} <= names


def test_node_process_survives_the_interface_going_down_and_up(build_dir: Path, tmp_path: Path) -> None:
    clock = [0]
    down_at, up_at = 3_000 * MS, 4_000 * MS
    bus = WorldBus(clock, down=(down_at, up_at))
    proc = node_process(build_dir, bus, clock, tmp_path, duration=8.0)
    stats = proc.run()
    proc.close()
    outages = stats["bus"]["outages"]
    assert len(outages) == 1, outages
    assert down_at / 1e9 <= outages[0]["down_s"] <= down_at / 1e9 + 0.11
    assert up_at / 1e9 <= outages[0]["up_s"] <= up_at / 1e9 + 0.25  # reopened within a period or two
    assert stats["bus"]["errors"] >= 1 and stats["bus"]["reopens"] >= 1 and bus.opens >= 2
    assert stats["bus"]["steps_while_down"] >= 9
    # degraded to STOP while down (ego data stale after 3 periods), back to SDHL once frames arrive again
    changes = [(c["t"], c["to"]) for c in stats["mode_changes"] if c["t"] > 1.0]
    stop = next(t for t, to in changes if to == "STOP")
    back = next(t for t, to in changes if to == "SDHL" and t > stop)
    assert down_at / 1e9 < stop <= down_at / 1e9 + 0.45
    assert up_at / 1e9 < back <= up_at / 1e9 + 0.5
    assert stats["mode"] == "SDHL"
    # no command goes out while down; one every period otherwise
    sent_periods = Counter((t - PHASE) // PERIOD for t, _ in decoded_sent(bus, AccelCommand))
    assert all(sent_periods[n] == 1 for n in range(79) if not 29 <= n <= 41)
    assert all(sent_periods[n] == 0 for n in range(30, 40))
    beat = decoded_sent(bus, NodeHeartbeat)[-1][1]
    assert beat.bus_errors == min(stats["bus"]["errors"], can_dbc.HEARTBEAT_COUNT_MAX) and beat.mode == Mode.SDHL


def test_resilient_bus_counts_and_drops_while_it_cannot_reopen() -> None:
    clock = [0]
    attempts = []

    def open_bus() -> can.BusABC:
        attempts.append(clock[0])
        if len(attempts) > 1:
            raise OSError(19, "No such device")
        return inner

    class Broken(can.BusABC):
        def __init__(self) -> None:
            self._protocol = can.CanProtocol.CAN_20
            self.channel_info = "broken"

        def _recv_internal(self, timeout):
            raise can.CanOperationError("Error receiving: [Errno 19] No such device")

        def send(self, msg, timeout=None):
            raise can.CanOperationError("Failed to transmit: [Errno 19] No such device")

    inner = Broken()
    slept = []
    bus = ResilientBus(open_bus, channel="x", retry_ns=PERIOD, clock=lambda: clock[0],
                       sleep=lambda s: slept.append(s))
    msg = can_dbc.encode(VehiclePosition(1, 10.0), 0)
    bus.send(msg)  # fails: closed, counted
    for _ in range(25):
        clock[0] += 10 * MS
        assert bus.recv(timeout=0.01) is None
        bus.send(msg)
    assert bus.down and bus.outages[0].up_ns is None
    assert bus.dropped == 26
    assert 2 <= len(attempts) <= 4  # at most one reopen per period, not one per call
    assert bus.errors == 1 + (len(attempts) - 1)  # the send, then each failed reopen
    assert slept and all(s == 0.01 for s in slept)  # the caller's pace is kept while down


# -- the deadline loop ---------------------------------------------------------------------------------------

class StubNode:
    """Just enough of a ControllerNode for the runner: counts frames and ticks."""

    def __init__(self, clock: list[int]) -> None:
        self.clock = clock
        self.ticks: list[int] = []
        self.frames = 0
        self.timing = type("T", (), {"period_ns": PERIOD})()

    def on_frame(self, msg: can.Message, now_ns: int) -> None:
        self.frames += 1

    def tick(self, now_ns: int) -> list[can.Message]:
        self.ticks.append(now_ns)
        self.clock[0] += 2 * MS
        return [can_dbc.encode(AccelCommand(1, 0.0, Mode.SDHL), 0)]


class TriggerBus(can.BusABC):
    def __init__(self, clock: list[int], trigger_at: list[int], trigger_id: int) -> None:
        self.clock, self.trigger_at, self.trigger_id = clock, deque(trigger_at), trigger_id
        self._protocol = can.CanProtocol.CAN_20
        self.channel_info = "trigger"
        self.sent: list[int] = []

    def recv(self, timeout=None):
        if self.trigger_at and self.clock[0] >= self.trigger_at[0]:
            self.trigger_at.popleft()
            return can.Message(arbitration_id=self.trigger_id, data=bytes(8), is_extended_id=False)
        nxt = self.trigger_at[0] if self.trigger_at else self.clock[0] + int((timeout or 0) * 1e9)
        self.clock[0] = max(self.clock[0] + 1, min(self.clock[0] + int((timeout or 0) * 1e9), nxt))
        return None

    def _recv_internal(self, timeout):  # pragma: no cover
        return None, False

    def send(self, msg, timeout=None):
        self.sent.append(self.clock[0])


def test_runner_steps_on_the_trigger_and_follows_its_phase() -> None:
    clock = [0]
    # triggers at 10 ms into each period (an edge of the window), one period without a trigger (n = 5)
    triggers = [n * PERIOD + 10 * MS for n in range(12) if n != 5]
    bus = TriggerBus(clock, triggers, 0x141)
    node = StubNode(clock)
    runner = RealtimeRunner(node, bus, period_ns=PERIOD, clock=lambda: clock[0], trigger_id=0x141)  # type: ignore[arg-type]
    stats = runner.run(12)
    # the first trigger re-anchors the grid: deadlines half a period after the triggers, no further resync
    assert runner.resyncs == 1
    ticks = node.ticks
    assert len(ticks) == 12 and stats.deadline_misses == 0
    on_trigger = [t for t in ticks if (t - 10 * MS) % PERIOD < MS]
    assert len(on_trigger) == 10  # every triggered period stepped at its trigger, not at a deadline
    untriggered = [t for t in ticks if t not in on_trigger]
    # the start-up step (no data yet), and the period without a trigger, at its re-anchored deadline
    assert untriggered == [0, 5 * PERIOD + 60 * MS]
    assert runner.trigger_to_send_ns and max(runner.trigger_to_send_ns) < 3 * MS


def test_runner_takes_a_backlog_of_triggers_as_one_period() -> None:
    clock = [0]
    # a stall: periods 3..6's frames all arrive at once at 6.05 periods (a receive queue's backlog)
    triggers = [n * PERIOD + 50 * MS for n in range(3)] + [6 * PERIOD + 5 * MS + i * 10_000 for i in range(4)] \
        + [n * PERIOD + 50 * MS for n in range(7, 10)]
    bus = TriggerBus(clock, triggers, 0x141)
    node = StubNode(clock)
    runner = RealtimeRunner(node, bus, period_ns=PERIOD, clock=lambda: clock[0], trigger_id=0x141)  # type: ignore[arg-type]
    runner.run(13)
    burst = [t for t in node.ticks if 6 * PERIOD < t < 7 * PERIOD]  # (6 * PERIOD itself: its deadline)
    assert len(burst) == 1  # not one catch-up command per stale trigger
    assert node.frames == len(triggers)  # every frame still reached the node


def test_runner_stop_flag_ends_the_run_within_one_receive_timeout() -> None:
    clock = [0]
    bus = TriggerBus(clock, [], 0x141)
    node = StubNode(clock)
    runner = RealtimeRunner(node, bus, period_ns=PERIOD, clock=lambda: clock[0])  # type: ignore[arg-type]
    real_recv = bus.recv

    def recv(timeout=None):
        if clock[0] >= 350 * MS:
            runner.stop = True
        return real_recv(timeout)

    bus.recv = recv  # type: ignore[method-assign]
    runner.run(None)
    assert len(node.ticks) == 4 and clock[0] < 370 * MS


# -- real-time scheduling ------------------------------------------------------------------------------------

def test_rt_priority_not_permitted_says_so_and_continues(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    class Libc:
        def mlockall(self, flags):
            import ctypes
            ctypes.set_errno(1)
            return -1

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(process_mod.ctypes, "CDLL", lambda *a, **k: Libc())
    status = enable_realtime(50)
    assert not status.realtime and not status.memory_locked
    assert len(status.messages) == 2
    assert "not permitted" in status.messages[0] and "normal priority" in status.messages[0]
    assert "mlockall" in status.messages[1]
    assert enable_realtime(None).messages == []


# -- the plant -----------------------------------------------------------------------------------------------

class ControllersBus(can.BusABC):
    """The plant's side of a fake bus: 'controllers' answer each VehiclePosition_k with a command after
    ``delay_ns[k]``; follower 2's controller is dead during ``dead`` (no answer)."""

    def __init__(self, clock: list[int], delay_ns: dict[int, int], dead: tuple[int, int]) -> None:
        self.clock, self.delay_ns, self.dead = clock, delay_ns, dead
        self._protocol = can.CanProtocol.CAN_20
        self.channel_info = "controllers"
        self.pending: list[tuple[int, can.Message]] = []
        self.encoders = {k: can_dbc.Encoder() for k in delay_ns}

    def send(self, msg, timeout=None):
        d = can_dbc.decode(msg).message
        if isinstance(d, VehiclePosition) and d.index in self.delay_ns:
            k = d.index
            if k == 2 and self.dead[0] <= self.clock[0] < self.dead[1]:
                return
            reply = self.encoders[k].encode(AccelCommand(k, -0.5, Mode.SDHL))
            self.pending.append((self.clock[0] + self.delay_ns[k], reply))
            self.pending.sort(key=lambda x: x[0])

    def recv(self, timeout=None):
        if self.pending and self.pending[0][0] <= self.clock[0]:
            return self.pending.pop(0)[1]
        step = int((timeout or 0) * 1e9)
        nxt = self.pending[0][0] if self.pending else self.clock[0] + step
        self.clock[0] = max(self.clock[0] + 1, min(self.clock[0] + step, nxt))
        return None

    def _recv_internal(self, timeout):  # pragma: no cover
        return None, False


def test_plant_measures_latency_missing_commands_and_stops_a_silent_follower(tmp_path: Path) -> None:
    clock = [0]
    dead = (5_000 * MS, 7_000 * MS)
    bus = ControllersBus(clock, {1: 3 * MS, 2: 70 * MS}, dead)
    plant = Plant(PlantOptions(profile=scenario(12.0).profile(), channel="fake0", n_followers=2, duration=12.0,
                               out=tmp_path), bus=bus, clock=lambda: clock[0], wall=lambda: clock[0] / 1e9)
    m = plant.run()
    assert not m["partial"] and m["steps"] == 120
    f1, f2 = m["followers"]
    assert f1["missing"] == 0 and f1["late"] == 0 and f1["commanded_periods"] == 120
    assert f1["latency_ms"]["median"] == pytest.approx(3.0, abs=0.05)
    assert f1["histogram"]["<=5ms"] == 120
    # follower 2 answers after 70 ms: late (> 50 ms) every period, and silent for 2 s
    assert f2["missing"] == 20 and f2["late"] == f2["commanded_periods"] == 100
    assert f2["latency_ms"]["p99"] == pytest.approx(70.0, abs=0.05)
    assert f2["actuator_timeouts"] == 1 and f2["actuator_stop_steps"] == 20 - 2
    # the actuator braked follower 2 itself (mode STOP) and handed back to the controller when it returned
    stops = [c for c in m["mode_changes"] if c["follower"] == 2]
    assert [c["to"] for c in stops] == ["STOP", "SDHL"]
    assert 5.2 <= stops[0]["t"] <= 5.4 and 7.0 <= stops[1]["t"] <= 7.2
    assert m["missed_commands"] == 20 and m["late_commands"] == 100
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["partial"] is False and saved["followers"][1]["missing"] == 20
    rows = (tmp_path / "trajectories.csv").read_text().splitlines()
    assert rows[0] == "t,vehicle,role,x,v,a,gap,u,mode" and len(rows) == 1 + 121 * 4
    frames = list(can.LogReader(str(tmp_path / "can.log")))
    assert len(frames) == m["can_frames_logged"] and len(frames) > 120 * 11


# -- the CLI -------------------------------------------------------------------------------------------------

def sdhl(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "sdhl_runtime.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def test_cli_bad_input_is_one_line_and_exit_2() -> None:
    for args, field in ((["node", "--channel", "vcan0", "--follower", "0"], "--follower"),
                        (["node", "--channel", "vcan0", "--follower", "1", "--rt-priority", "200"], "--rt-priority"),
                        (["plant", "--channel", "vcan0", "--grid", "2:-6"], "--grid"),
                        (["plant", "--channel", "vcan0", "--grid", "2:-6:5", "--case", "1"], "--case")):
        r = sdhl(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and field in r.stderr and "Traceback" not in r.stderr


def test_node_check_reports_each_part(build_dir: Path) -> None:
    ok = sdhl("node", "--check", "--channel", "chk", "--interface", "virtual", "--follower", "2",
              "--build-dir", str(build_dir), "--json")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    report = json.loads(ok.stdout)
    assert report["ok"] and [c["check"] for c in report["checks"]] == ["library", "dbc", "interface"]
    bad = sdhl("node", "--check", "--channel", "nosuchcan9", "--follower", "1", "--build-dir", str(build_dir))
    assert bad.returncode == 1
    lines = bad.stdout.strip().splitlines()
    assert lines[0].startswith("ok   library") and lines[1].startswith("ok   dbc")
    assert lines[2].startswith("FAIL interface") and "nosuchcan9" in lines[2]
    missing = sdhl("node", "--check", "--channel", "chk", "--interface", "virtual", "--follower", "1",
                   "--build-dir", str(build_dir / "nothing-here"))
    assert missing.returncode == 1 and missing.stdout.startswith("FAIL library")


def test_node_stops_cleanly_on_sigterm_with_stats_and_a_flushed_log(build_dir: Path, tmp_path: Path) -> None:
    log, stats = tmp_path / "node.log", tmp_path / "stats.json"
    proc = subprocess.Popen([sys.executable, "-m", "sdhl_runtime.cli", "node", "--channel", "term0",
                             "--interface", "virtual", "--follower", "1", "--build-dir", str(build_dir),
                             "--log", str(log), "--stats", str(stats)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (log.exists() and log.stat().st_size > 0) and time.monotonic() < deadline:
        time.sleep(0.1)  # the log is flushed every period: it grows while the process runs
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    s = json.loads(stats.read_text())
    assert s["steps"] >= 3 and s["mode"] == "STOP"  # nobody sends it sensor data: a controlled stop
    frames = list(can.LogReader(str(log)))
    assert len(frames) == s["frames_logged"] == 4 * s["steps"]  # command, status, plan, heartbeat per step
    assert "follower 1 on term0" in out


def test_plant_bounds_are_the_actuator_envelope_emergency_braking_counted_apart(tmp_path: Path) -> None:
    """Over CAN the plant cannot see which command a node's safety layer set: below the comfort bound a_min and
    down to the emergency capacity is counted as emergency braking, beyond it is out of bounds."""
    plant = Plant(PlantOptions(profile=scenario(12.0).profile(), channel="fake0", n_followers=2, duration=12.0,
                               out=tmp_path), bus=ControllersBus([0], {1: MS, 2: MS}, (0, 0)),
                  clock=lambda: 0, wall=lambda: 0.0)
    enc = can_dbc.Encoder()
    for k, accel in ((1, -3.0), (1, -7.5), (2, -9.0), (2, -9.5), (1, 3.5)):
        plant._take(enc.encode(AccelCommand(k, accel, Mode.SDHL)), 0)
    assert plant.commands_checked == 5 and plant.commands_below_comfort == 2
    assert [(c["follower"], c["accel"]) for c in plant.commands_out_of_bounds] == [(2, -9.5), (1, 3.5)]
