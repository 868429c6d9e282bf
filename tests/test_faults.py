"""Fault injection (issue 7): schedules, the injector, one named SIL scenario per fault class with physical pass
criteria, spoofing with valid E2E against the plausibility limits, node exceptions, interrupted runs, the campaign."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

import can_dbc
from can_dbc import AccelCommand, EgoRangeRate, EgoSensors, LeaderPosition, LeaderRadar, LeaderState, Mode
from can_dbc import VehiclePlan, VehiclePosition, VehicleState
from hil_sim.faults import (
    FAULT_CLASSES,
    FaultInjector,
    FaultSchedule,
    FaultyBus,
    FaultyController,
    SkewedClock,
    builtin_schedules,
    listeners,
    load_schedule,
    load_schedules,
    schedule_from_mapping,
)
from hil_sim.profiles import Scenario
from hil_sim.sil import NodeError, SilOptions, SilRun
from hil_sim.world import TRAJECTORY_COLUMNS, World
from sdhl_runtime import ControllerNode
from sdhl_runtime.cli import main
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.fallback import JerkLimit
from sdhl_runtime.plausibility import PLAUSIBILITY_REJECT_REASONS, PlausibilityLimits
from sdhl_runtime.runner import drain
from sdhl_runtime.solver import Controller
from sdhl_runtime.state import ControllerInput

from _seams import ManualClock
from _solvers import ROOT, ensure

DOCS = ROOT / "docs" / "faults"
PERIOD = 100_000_000
BUILTIN = {s.name: s for s in builtin_schedules()}


@pytest.fixture(scope="module")
def build_dir():
    ensure(SdhlConfig(controller="baseline"))
    return ensure(SdhlConfig())


def sil(build_dir, schedule=None, case=2, accel=-6.0, rng=5.0, duration=40.0, seed=1, controller="sdhl", **kw):
    scenario = Scenario(case=case, accel=accel, range=rng, duration=duration, seed=seed)
    run = SilRun(SilOptions(profile=scenario.profile(), controller=controller, duration=duration, seed=seed,
                            build_dir=build_dir, faults=schedule, **kw))
    return run, run.run().metrics


# --- schedules ---------------------------------------------------------------------------------------------

def test_every_class_has_a_builtin_schedule_and_a_documented_example_file():
    kinds = {f.kind for s in BUILTIN.values() for f in s.faults}
    assert kinds == set(FAULT_CLASSES)
    docs = {s.name: s for s in load_schedules(DOCS)}
    assert docs == BUILTIN  # docs/faults/*.toml are the built-in set, as files
    assert "none" in docs and docs["none"].faults == ()


def test_toml_and_json_schedules_are_the_same(tmp_path):
    toml_path = DOCS / "09_spoof_ramp.toml"
    json_path = tmp_path / "spoof_ramp.json"
    json_path.write_text(json.dumps(BUILTIN["spoof_ramp"].to_mapping()))
    assert load_schedule(json_path) == load_schedule(toml_path) == BUILTIN["spoof_ramp"]


@pytest.mark.parametrize("fault, field", [
    ({"kind": "explode"}, "faults[0].kind"),
    ({"kind": "drop", "messages": ["LeaderState"], "p": 1.5}, "faults[0].p"),
    ({"kind": "drop", "messages": ["NoSuchMessage"]}, "faults[0].messages[0]"),
    ({"kind": "drop"}, "faults[0].messages"),
    ({"kind": "drop", "messages": ["LeaderState"], "start": 5.0, "end": 2.0}, "faults[0].end"),
    ({"kind": "drop", "messages": ["LeaderState"], "probability": 0.5}, "faults[0].probability"),
    ({"kind": "spoof", "messages": ["LeaderState"], "offset": {"radar_gap": 1.0}}, "faults[0].offset.radar_gap"),
    ({"kind": "spoof", "messages": ["LeaderState"]}, "faults[0].offset"),
    ({"kind": "noise", "messages": ["AccelCommand_1"], "std": {"speed": 1.0}}, "faults[0].messages[0]"),
    ({"kind": "noise", "messages": ["EgoSensors_1"], "std": {"speed": -1.0}}, "faults[0].std"),
    ({"kind": "actuator_lag", "followers": [1], "tau_a": 0.0}, "faults[0].tau_a"),
    ({"kind": "solver_timeout", "followers": [9]}, "faults[0].followers[0]"),
    ({"kind": "solver_timeout", "messages": ["LeaderState"]}, "faults[0].messages"),
    ({"kind": "delay", "messages": ["Leader*"], "delay": "2"}, "faults[0].delay"),
])
def test_bad_schedule_fields_are_named(fault, field):
    with pytest.raises(ConfigError) as err:
        schedule_from_mapping({"name": "bad", "faults": [fault]})
    assert field in str(err.value)


def test_a_follower_the_platoon_lacks_is_refused():
    sched = schedule_from_mapping({"name": "x", "faults": [{"kind": "solver_nonfinite", "followers": [3]}]})
    with pytest.raises(ConfigError, match="followers"):
        FaultInjector(sched, dt=0.1, n_followers=2)


def test_listeners_are_the_followers_that_receive_the_altered_messages():
    spec = schedule_from_mapping({"name": "x", "faults": [
        {"kind": "drop", "messages": ["Vehicle*_1"]}, {"kind": "drop", "messages": ["EgoSensors_2"]},
        {"kind": "bias", "messages": ["EgoSensors_1"], "offset": {"speed": 1.0}},
        {"kind": "drop", "messages": ["LeaderRadar"]}]}).faults
    assert [listeners(f, 3) for f in spec] == [(1, 2), (2,), (1, 2), (1, 2, 3)]


# --- the injector, frame by frame --------------------------------------------------------------------------

def _frames(t_steps: int, msg_factory) -> list[list[can.Message]]:
    enc = can_dbc.Encoder()
    return [[enc.encode(msg_factory(n))] for n in range(t_steps)]


def _inject(spec: dict, steps: int = 20, factory=lambda n: LeaderState(17.0 + 0.01 * n, 0.1), seed: int = 0):
    inj = FaultInjector(schedule_from_mapping({"name": "t", "faults": [spec]}), dt=0.1, n_followers=2, seed=seed)
    delivered: list[tuple[int, can.Message]] = []
    step = [0]  # the step in which a frame reaches the bus (a held frame is sent later than it was made)
    for n, frames in enumerate(_frames(steps, factory)):
        step[0] = n
        inj.before_step(n, n * 0.1, None)
        inj.transmit(n * 0.1, frames, lambda m: delivered.append((step[0], m)))
    return inj, delivered


def test_delay_delivers_whole_and_fractional_periods_later_in_order():
    inj, got = _inject({"kind": "delay", "messages": ["LeaderState"], "delay": 1.5})
    steps = [n for n, _ in got]
    counters = [can_dbc.decode(m).counter for _, m in got]
    assert steps[:3] == [2, 3, 4]  # sent at step 0 with 1.5 periods of delay: arrives in step 2
    assert counters == [i % can_dbc.COUNTER_MODULO for i in range(len(counters))]  # in order, none lost
    assert inj.onset == [0.0] and inj.counts[0]["delayed"] == 20


def test_jitter_is_seeded_and_reorders():
    spec = {"kind": "delay", "messages": ["LeaderState"], "delay": 1.0, "jitter": 1.0}
    a = [can_dbc.decode(m).counter for _, m in _inject(spec, 60, seed=3)[1]]
    b = [can_dbc.decode(m).counter for _, m in _inject(spec, 60, seed=3)[1]]
    c = [can_dbc.decode(m).counter for _, m in _inject(spec, 60, seed=4)[1]]
    assert a == b and a != c
    # some frame overtook an older one
    assert any(0 < (x - y) % can_dbc.COUNTER_MODULO < can_dbc.COUNTER_MODULO // 2 for x, y in zip(a, a[1:]))


def test_spoof_and_stuck_frames_carry_valid_e2e_and_the_genuine_counter():
    _, spoofed = _inject({"kind": "spoof", "messages": ["LeaderState"], "start": 0.5, "offset": {"speed": 2.0}})
    _, genuine = _inject({"kind": "drop", "messages": ["LeaderState"], "p": 0.0})
    for (_, s), (_, g) in zip(spoofed, genuine):
        ds, dg = can_dbc.decode(s), can_dbc.decode(g)  # decode checks the CRC
        assert ds.counter == dg.counter
        assert ds.message.speed == pytest.approx(dg.message.speed + (2.0 if ds.frame_id and s is not g and
                                                                     ds.message != dg.message else 0.0))
    assert sum(can_dbc.decode(s).message != can_dbc.decode(g).message for (_, s), (_, g) in zip(spoofed, genuine)) \
        == 15
    _, stuck = _inject({"kind": "stuck", "messages": ["LeaderState"], "start": 0.5})
    decoded = [can_dbc.decode(m) for _, m in stuck]
    assert {d.message for d in decoded[5:]} == {decoded[5].message}
    assert [d.counter for d in decoded] == [n % can_dbc.COUNTER_MODULO for n in range(20)]


def test_replay_sends_the_frame_from_age_seconds_before():
    _, got = _inject({"kind": "replay", "messages": ["LeaderState"], "start": 1.5, "age": 1.3})
    replays = [(n, can_dbc.decode(m)) for i, (n, m) in enumerate(got) if i and got[i - 1][0] == n]
    assert replays and all(d.counter == (n - 13) % can_dbc.COUNTER_MODULO for n, d in replays)


def test_corrupt_flips_exactly_the_given_number_of_bits():
    _, bad = _inject({"kind": "corrupt", "messages": ["LeaderState"], "bits": 3})
    _, good = _inject({"kind": "drop", "messages": ["LeaderState"], "p": 0.0})
    for (_, b), (_, g) in zip(bad, good):
        assert sum(bin(x ^ y).count("1") for x, y in zip(b.data, g.data)) == 3
        with pytest.raises(can_dbc.FrameError, match="bad_crc"):
            can_dbc.decode(b)


def test_burst_drops_whole_windows_and_counts_them():
    inj, got = _inject({"kind": "burst", "messages": ["LeaderState"], "p": 0.3, "length": 0.4}, steps=100)
    sent = {n for n, _ in got}
    gaps = sorted(set(range(100)) - sent)
    assert gaps and inj.counts[0]["bursts"] >= 1 and inj.counts[0]["dropped"] == len(gaps)
    runs = np.split(np.array(gaps), np.where(np.diff(gaps) != 1)[0] + 1)
    assert all(len(r) % 4 == 0 for r in runs)  # each burst is 0.4 s = 4 frames (adjacent bursts merge)


# --- the seams: a bus, a controller wrapper and a clock the nodes are built with; nothing patched ---------------

def test_the_faulty_bus_is_a_bus_that_applies_the_frame_faults_to_what_is_sent_on_it():
    channel = f"faulty-{uuid.uuid4().hex[:8]}"
    inner = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    other = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    inj = FaultInjector(schedule_from_mapping({"name": "t", "faults": [
        {"kind": "drop", "messages": ["LeaderState"], "start": 1.0, "end": 2.0}]}), dt=0.1, n_followers=2)
    bus = inj.bus(inner)
    assert isinstance(bus, FaultyBus) and isinstance(bus, can.BusABC)
    assert bus.protocol == inner.protocol and bus.state == inner.state
    enc = can_dbc.Encoder()
    inj.before_step(0, 0.0, None)
    bus.send(enc.encode(LeaderState(17.0, 0.0)))  # before the window: through
    inj.before_step(10, 1.0, None)
    bus.send(enc.encode(LeaderState(17.0, 0.0)))
    bus.send(enc.encode(LeaderRadar(30.0, 0.0)), timeout=0.1)
    assert [can_dbc.decode(m).name for m in drain(other)] == ["LeaderState", "LeaderRadar"]
    assert inj.counts[0]["dropped"] == 1 and inj.onset[0] == 1.0
    # what arrives is the wrapped bus's, through this bus's own receive filters
    radar = can_dbc.frame_id(LeaderRadar)
    bus.set_filters([{"can_id": radar, "can_mask": 0x7FF, "extended": False}])
    other.send(enc.encode(LeaderState(17.0, 0.0)))
    other.send(enc.encode(LeaderRadar(30.0, 0.0)))
    got = bus.recv(timeout=1.0)
    assert got is not None and got.arbitration_id == radar
    assert bus.recv(timeout=0.0) is None
    bus.shutdown()  # shuts the wrapped bus down with it; twice is harmless
    bus.shutdown()
    for b in (bus, inner):
        with pytest.raises(can.CanOperationError):
            b.send(enc.encode(LeaderRadar(30.0, 0.0)))
    other.shutdown()


def test_the_faulty_controller_has_the_controllers_interface_and_injects_only_in_its_window(build_dir):
    ctrl = Controller(SdhlConfig(), build_dir=build_dir)
    inj = FaultInjector(schedule_from_mapping({"name": "t", "faults": [
        {"kind": "solver_timeout", "followers": [1], "start": 1.0, "end": 1.2, "duration_ms": 60.0},
        {"kind": "solver_nonfinite", "followers": [2], "start": 1.0, "end": 1.1, "where": "plan"}]}),
        dt=0.1, n_followers=2)
    base = ManualClock()
    clocks = {k: inj.node_clock(k, base) for k in (1, 2)}
    wrapped = {k: inj.controller(k, ctrl) for k in (1, 2)}
    assert all(isinstance(c, FaultyController) and c.inner is ctrl for c in wrapped.values())
    # every public attribute and method of the Controller is the wrapper's too (a new one must be delegated)
    public = sorted({n for n in (*vars(ctrl), *dir(Controller)) if not n.startswith("_")})
    assert public and [n for n in public if not hasattr(wrapped[1], n)] == []
    for name in ("config", "build_dir", "fallback", "manifest", "horizon", "n_max", "a_min", "a_max"):
        assert getattr(wrapped[1], name) is getattr(ctrl, name), name
    assert inj.controller(1, ctrl) is not ctrl and FaultInjector(
        schedule_from_mapping({"name": "none"}), dt=0.1, n_followers=2).controller(1, ctrl) is ctrl
    s = ControllerInput(1, 17.0, 0.0, 17.0, 0.0, 15.0, 19.4, 0.0, 17.0, 0.0, 15.0).validate()
    clean = ctrl.step(s)
    seen = {}
    for n in (9, 10, 11, 12):
        inj.before_step(n, n / 10, None)
        seen[n] = ({k: c.step(s) for k, c in wrapped.items()}, {k: c() for k, c in clocks.items()})
    # the timeout: follower 1's clock 60 ms ahead after each step in [1.0, 1.2), for good; follower 2's untouched
    assert [seen[n][1] for n in (9, 10, 11, 12)] == [{1: 0, 2: 0}, {1: 60_000_000, 2: 0}, {1: 120_000_000, 2: 0},
                                                     {1: 120_000_000, 2: 0}]
    assert inj.counts[0]["slow_solves"] == 2 and inj.onset[0] == 1.0
    # the non-finite plan: follower 2's step at t = 1.0 claims success with NaN after u0, the others are the solve
    bad = seen[10][0][2]
    assert bad.status == "ok" and bad.u0 == clean.u0 and all(math.isnan(u) for u in bad.U[1:])
    for n in (9, 11, 12):
        assert all(r.ok and r.U == clean.U for r in seen[n][0].values())
    assert seen[10][0][1].U == clean.U
    assert inj.counts[1]["nonfinite_solves"] == 1 and inj.onset[1] == 1.0
    assert wrapped[2].tree() == ctrl.tree()  # the inspection calls are the inner controller's


def test_a_fault_run_builds_its_nodes_through_the_seams(build_dir):
    sched = schedule_from_mapping({"name": "t", "faults": [
        {"kind": "solver_timeout", "followers": [2], "start": 11.0, "end": 11.5},
        {"kind": "drop", "messages": ["AccelCommand_1"], "start": 11.0, "end": 11.5}]})
    scenario = Scenario(case=1, accel=1.0, range=1.0, duration=12.0)
    run = SilRun(SilOptions(profile=scenario.profile(), duration=12.0, build_dir=build_dir, faults=sched,
                            solve_timeout_ms=50.0))
    n1, n2 = run.nodes
    assert type(n1.controller) is Controller and isinstance(n2.controller, FaultyController)
    assert all(isinstance(n.cpu_clock, SkewedClock) for n in (n1, n2))
    assert all(isinstance(r.bus, FaultyBus) for r in run.runners)
    m = run.run().metrics
    timeout, drop = m["faults"]
    assert timeout["injected"] == {"slow_solves": 5} and n2.stats.solver_timeouts == 5
    assert drop["injected"] == {"dropped": 5} and m["missed_commands"] == 5
    assert n1.cpu_clock.offset_ns == 0 and n2.cpu_clock.offset_ns == 5 * 60_000_000


def test_world_plant_lag_and_sensor_hook(build_dir):
    world = World(Scenario(case=2, accel=-6.0, range=5.0, duration=20.0).profile(), 2, plant_tau_a=[0.8, 0.3])
    assert [f.tau_a for f in world.followers] == [0.8, 0.3]
    seen = []

    def bias(t, vehicle, values):
        seen.append(vehicle)
        return dataclasses.replace(values, radar_gap=values.radar_gap + 2.0) if vehicle == 2 else values

    run, m = sil(build_dir, duration=12.0, sensor_filter=bias)
    assert set(seen) == {0, 1, 2}
    assert m["rejected_frames"].get("implausible_radar_gap", 0) > 0  # 2 m off the positions: caught


# --- one named scenario per fault class, with physical pass criteria --------------------------------------

# name -> (min gap the followers keep [m], latest detection after onset [s] or None if tolerated, first-evidence
# prefixes that may reveal it, follower -> mode it must reach)
SCENARIOS = {
    "drop": (10.0, 0.3, ("frames_lost", "rejected:counter_jump"), {}),
    "burst": (10.0, 0.5, ("flag:PREDECESSOR_LOST", "frames_lost", "rejected:counter_jump"), {2: "ACC"}),
    "delay": (10.0, 0.3, ("rejected:implausible_",), {1: "ACC"}),
    "jitter": (10.0, 0.3, ("rejected:",), {1: "ACC"}),
    "duplicate": (10.0, 0.1, ("rejected:repeated_counter",), {}),
    "replay": (10.0, 0.1, ("rejected:",), {}),
    "corrupt": (10.0, 0.5, ("rejected:bad_crc",), {}),
    "spoof": (10.0, 0.0, ("rejected:implausible_speed",), {1: "ACC", 2: "ACC"}),
    "spoof_ramp": (10.0, 2.0, ("rejected:implausible_",), {1: "ACC", 2: "ACC"}),
    "spoof_brake": (10.0, 0.1, ("rejected:implausible_accel",), {}),
    "stuck": (2.0, 1.5, ("rejected:implausible_", "actuator_mismatch"), {1: "STOP", 2: "ACC"}),
    "noise": (10.0, None, (), {}),
    "noise_large": (10.0, 0.3, ("rejected:implausible_",), {}),
    "bias": (10.0, 0.1, ("rejected:implausible_radar_gap",), {2: "ACC"}),
    "actuator_lag": (10.0, 3.0, ("actuator_mismatch",), {}),
    "solver_timeout": (8.0, 0.0, ("flag:SOLVER_FAULT",), {1: "STOP"}),
    "solver_nonfinite": (8.0, 0.0, ("flag:SOLVER_FAULT",), {2: "STOP"}),
}


def test_the_scenario_table_covers_every_builtin_fault():
    assert set(SCENARIOS) == set(BUILTIN) - {"none"}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_fault_scenario(build_dir, name):
    """Case 2 (-6 m/s^2 by 5 m/s) with the fault: no collision, the gap kept, every command inside the bounds, no
    exception, the fault detected in time by the expected evidence (or, if tolerated, not at all), and the
    expected degraded mode reached."""
    min_gap, latency, evidence, modes = SCENARIOS[name]
    run, m = sil(build_dir, BUILTIN[name], solve_timeout_ms=50.0)
    assert m["collisions"] == [0, 0] and m["collisions_detail"] == []
    assert min(m["min_gap"]) > min_gap
    assert m["commands_out_of_bounds"] == 0 and m["commands_checked"] >= 2 * 400
    assert m["node_exceptions"] == 0 and m["partial"] is False
    (report,) = m["faults"]
    assert report["onset"] is not None, report
    if latency is None:  # tolerated by design: no evidence, no rejection, no mode change
        assert report["expect"] == "tolerate" and not report["detected"], report
        assert m["rejected_frames"] == {} and m["mode_changes"] == []
    else:
        assert report["detected"] and report["latency_s"] <= latency + 1e-9, report
        assert report["detected_by"].startswith(evidence), report
        assert report["evidence_before_onset"] == 0
    for k, mode in modes.items():
        assert any(c["follower"] == k and c["to"] == mode for c in m["mode_changes"]), (k, mode, m["mode_changes"])
    st = [n.stats for n in run.nodes]
    assert all(s.received == s.accepted + s.ignored + sum(s.rejected.values()) for s in st)
    assert set().union(*(s.rejected for s in st)) <= set(can_dbc.REJECT_REASONS) | set(PLAUSIBILITY_REJECT_REASONS)


@pytest.mark.parametrize("controller", ["sdhl", "baseline"])
def test_a_forged_hard_brake_does_not_make_the_layer_brake_beyond_the_comfort_bound(build_dir, controller):
    """``spoof_brake``: valid-E2E leader frames report -9 m/s^2 for 2 s of steady cruise. The plausibility check
    rejects every other frame; the accepted ones reach the controller and the layer. The layer's match rule follows a
    V2V brake only as far as the ego's radar confirms it, so no step brakes beyond the comfort bound (with V2V
    alone, 2 steps at -9 for SDHL's follower 1 and 1 for the baseline's)."""
    run, m = sil(build_dir, BUILTIN["spoof_brake"], controller=controller, solve_timeout_ms=50.0)
    assert m["rejected_frames"].get("implausible_accel", 0) >= 10
    assert m["safety_emergency_steps"] == [0, 0] and all(n.stats.safety_reasons["match"] == 0 for n in run.nodes)
    assert m["collisions"] == [0, 0] and min(m["min_gap"]) > 10.0


@pytest.mark.parametrize("name", ["solver_timeout", "solver_nonfinite", "stuck", "drop"])
def test_fallback_commands_never_exceed_the_jerk_limit(build_dir, name):
    """Issue 12, item 4: in fault runs that trigger fallbacks (ACC, STOP, the return to SDHL), the command the
    actuator received never moved faster than the node's jerk limit in those steps (``fallback_max_jerk``, from
    the trajectories' ``u``); the runs without one report 0.0."""
    run, m = sil(build_dir, BUILTIN[name], solve_timeout_ms=50.0)
    limit = JerkLimit().jerk
    assert m["fallback_jerk_limit"] == [limit, limit]
    shaped = [bool(n.stats.shaped_at_ns) for n in run.nodes]
    assert any(shaped)
    for k, (jerk, had) in enumerate(zip(m["fallback_max_jerk"], shaped), start=1):
        assert jerk <= limit + 1e-9, (k, jerk)
        assert (jerk > 0.5 * limit) if had else (jerk == 0.0), (k, jerk)  # where there was a fallback, it bound
    assert m["collisions"] == [0, 0]


def test_a_clean_run_reports_no_fallback_jerk(build_dir):
    run, m = sil(build_dir, BUILTIN["none"], duration=20.0)
    assert m["fallback_max_jerk"] == [0.0, 0.0]
    assert all(n.stats.applied == {"sdhl": n.stats.steps} for n in run.nodes)


def test_clean_runs_have_no_evidence_at_all(build_dir):
    for case, accel, rng in ((1, 2.0, 2.0), (2, -6.0, 5.0)):
        run, m = sil(build_dir, BUILTIN["none"], case=case, accel=accel, rng=rng)
        assert m["faults"] == [] and m["rejected_frames"] == {} and m["mode_changes"] == []
        assert not [e for e in run.evidence if not e[2].startswith("flag:DEADLINE_MISS")]  # wall clock aside


def test_actuator_monitor_estimates_the_plant_lag(build_dir):
    run, m = sil(build_dir, BUILTIN["actuator_lag"], case=1, accel=2.0, rng=2.0)
    assert [s["actuator_tau_estimate"] for s in m["node_stats"]] == [pytest.approx(0.8, abs=0.03)] * 2


# --- spoofing with valid E2E against the plausibility limits -----------------------------------------------

class PhysicalPlatoon:
    """A platoon cruising at 17 m/s whose positions advance with the speed (the plausibility checks see physics)."""

    def __init__(self) -> None:
        self.enc = can_dbc.Encoder()
        self.v, self.L, self.gap = 17.0, 4.5, 15.0

    def frames(self, n: int, leader_speed: float | None = None) -> list[can.Message]:
        e, x_l = self.enc, 1000.0 + self.v * 0.1 * n
        xs = [x_l - k * (self.gap + self.L) for k in (1, 2)]
        out = [e.encode(LeaderState(self.v if leader_speed is None else leader_speed, 0.0)),
               e.encode(LeaderRadar(19.42, 0.0)), e.encode(LeaderPosition(round(x_l, 2)))]
        for k in (1, 2):
            out += [e.encode(EgoSensors(k, self.v, 0.0, self.gap)), e.encode(EgoRangeRate(k, 0.0)),
                    e.encode(VehicleState(k, self.v, 0.0)), e.encode(VehiclePosition(k, round(xs[k - 1], 2))),
                    e.encode(VehiclePlan(k, (0.0, 0.0, 0.0, 0.0)))]
        return out


@pytest.mark.parametrize("delta", [0.7, 3.0, 10.0, -5.0])
def test_a_spoofed_leader_frame_with_valid_e2e_leaves_every_command_unchanged(build_dir, delta):
    """A LeaderState with the next counter and a valid CRC, but a speed the leader cannot reach in one period:
    both followers reject it (counted, named) and command exactly what they command without it."""

    def commands(spoof_at: int | None) -> tuple[list[float], list[ControllerNode]]:
        nodes = [ControllerNode(follower_index=k, build_dir=build_dir) for k in (1, 2)]
        p = PhysicalPlatoon()
        out = []
        for n in range(12):
            frames = p.frames(n, leader_speed=p.v + delta if n == spoof_at else None)
            for node in nodes:
                for f in frames:
                    node.on_frame(f, n * PERIOD)
                for f in node.tick(n * PERIOD):
                    msg = can_dbc.decode(f).message
                    if isinstance(msg, AccelCommand):
                        out.append((n, node.k, msg.accel, msg.mode))
        return out, nodes

    clean, clean_nodes = commands(None)
    spoofed, nodes = commands(6)
    assert spoofed == clean and all(mode == Mode.SDHL for *_, mode in clean)
    for node in nodes:
        assert sum(node.stats.rejected.values()) == 1
        assert set(node.stats.rejected) <= {"implausible_speed", "implausible_accel"}
    assert all(n.stats.rejected == {} for n in clean_nodes)


def test_reports_further_apart_than_a_period_are_checked_within_what_the_jerk_allows():
    """After a lost or rejected frame, a V2V sender's mean acceleration over the gap T may leave the span of its two
    reports by at most jerk_max * T / 4 (+ the margin); before, such a pair was not checked at all, so a forged
    -9 m/s^2 from a cruising car passed on every other frame. The ego's own sensors keep the one-period check."""
    from sdhl_runtime.plausibility import PlausibilityMonitor, Sample

    lim = PlausibilityLimits()
    mon = PlausibilityMonitor(1, lim, PERIOD, 4.5, -5.0, 3.0)
    old = Sample(LeaderState(17.0, -9.0), 0, 0)
    cruising = LeaderState(17.0, -9.0)  # -9 reported twice, the speed unchanged
    assert mon.check_frame(cruising, 2 * PERIOD, old) == "implausible_accel"
    assert mon.check_frame(cruising, 10 * PERIOD, old) == "implausible_accel"  # 1 s: 7.5 m/s^2 of allowance
    widen = 0.25 * lim.jerk_max * 1.2  # 1.2 s: 9 m/s^2, enough to pass it (the node's own rule takes over there)
    assert -9.0 + lim.accel_margin + widen > 0.0
    assert mon.check_frame(cruising, 12 * PERIOD, old) is None
    # a genuine brake onset across a lost frame: 0 then -8 reported, the speed down by 0.8 over the two periods
    assert mon.check_frame(LeaderState(16.2, -8.0), 2 * PERIOD, Sample(LeaderState(17.0, 0.0), 0, 0)) is None
    # the ego's sensors: no check across a gap (a noisy sensor is caught one period apart, not held stale)
    assert mon.check_frame(EgoSensors(1, 17.0, -9.0, 15.0), 2 * PERIOD, Sample(EgoSensors(1, 17.0, -9.0, 15.0), 0, 0)) \
        is None


def test_a_rejected_spoof_costs_what_a_loss_costs_and_moves_no_car(build_dir):
    """LeaderState replaced by a valid-E2E spoof (+3 m/s) from 15 to 25 s: up to the end of the attack every
    command of every follower is identical to the run in which those frames were merely lost."""
    lost = schedule_from_mapping({"name": "lost", "faults": [
        {"kind": "drop", "messages": ["LeaderState"], "start": 15.0, "end": 25.0}]})
    runs = {}
    for name, sched in (("spoof", BUILTIN["spoof"]), ("lost", lost)):
        run, m = sil(build_dir, sched, case=1, accel=2.0, rng=2.0)
        runs[name] = run.world.trajectories()
        assert m["collisions"] == [0, 0]
    during = runs["spoof"].t < 25.0 - 1e-9
    for k in (1, 2):
        i = runs["spoof"].follower(k)
        np.testing.assert_array_equal(runs["spoof"].u[during, i], runs["lost"].u[during, i])


def test_a_stealthy_spoof_moves_the_commands_no_further_than_the_plausibility_window_allows(build_dir):
    """The ramp spoof (leader speed +0.5 m/s per s, acceleration +0.5, valid E2E) is the strongest one that passes
    the per-frame checks. Until the cross-checks catch it, the leader speed and acceleration a node uses stay
    within the window the limits leave (follower 1: range-rate margin; follower 2: position-vs-speed margin / dt),
    every command is the solver's own response to that state, and so it differs from the command for the true
    state by no more than the worst command change over the window (solved on a grid over it, on the same state).

    The SMPC's command is not monotone, not even continuous, in the leader speed (the scenario tree changes shape),
    which is why the bound is a supremum over the window and not a slope times the deviation."""
    lim = PlausibilityLimits()
    true_leader: dict[float, tuple[float, float]] = {}

    def record(t, vehicle, values):
        if vehicle == 0:
            true_leader[round(t, 1)] = (round(values.speed, 2), round(values.accel, 2))
        return values

    steps: list[tuple[int, object, float, float]] = []

    def on_step(n, run):
        for node in run.nodes:
            if node.mode == Mode.SDHL and node.last_input is not None \
                    and node.last_input is not getattr(node, "_seen_input", None):
                node._seen_input = node.last_input
                steps.append((node.k, node.last_input, node.last_command, round(n * 0.1, 1)))

    run, m = sil(build_dir, BUILTIN["spoof_ramp"], case=1, accel=2.0, rng=2.0, sensor_filter=record, on_step=on_step)
    report = m["faults"][0]
    assert report["detected"] and m["collisions"] == [0, 0]
    window_v = {1: lim.range_rate_margin + 6 * lim.accel_margin * lim.jitter_s + 0.01,
                2: (lim.position_margin + lim.accel_span * 0.01 / 8 + lim.speed_margin * 0.1) / 0.1 + 0.06}
    window_a = 2 * lim.accel_margin
    worst, spoofed_steps = {1: 0.0, 2: 0.0}, 0

    def with_leader(state, v, a, k):
        return dataclasses.replace(state, v_leader=v, a_leader=a, **({"v_pred": v, "a_pred": a} if k == 1 else {}))

    for k, used, command, t in steps:
        v_true, a_true = true_leader[t]
        dv, da = used.v_leader - v_true, used.a_leader - a_true
        assert abs(dv) <= window_v[k] + 1e-9, (k, t, dv)
        assert abs(da) <= window_a + 1e-9, (k, t, da)
        if abs(dv) < 1e-9 and abs(da) < 1e-9:
            continue
        spoofed_steps += 1
        ctrl = run.nodes[k - 1].controller
        assert ctrl.step(used).u0 == pytest.approx(command, abs=1e-12)  # the command is the solver's, nothing else
        u_true = ctrl.step(with_leader(used, v_true, a_true, k)).u0
        grid = [(v_true + sv, a_true + sa) for sv in np.linspace(-window_v[k], window_v[k], 41)
                for sa in np.linspace(-window_a, window_a, 5)] + [(used.v_leader, used.a_leader)]
        allowed = max(abs(ctrl.step(with_leader(used, v, a, k)).u0 - u_true) for v, a in grid)
        assert abs(command - u_true) <= allowed + 1e-9
        worst[k] = max(worst[k], abs(command - u_true))
    assert spoofed_steps >= 5  # the spoof did get through for a while: the bound was exercised
    print(f"\nramp spoof: {spoofed_steps} SMPC steps on spoofed data; largest command change it caused: follower 1 "
          f"{worst[1]:.3f}, follower 2 {worst[2]:.3f} m/s^2; detected after {report['latency_s']:.1f} s")


# --- a node that raises, an interrupted run ----------------------------------------------------------------

def _check_outputs(out: Path, n_vehicles: int = 4) -> int:
    """trajectories.csv and can.log are whole and readable; returns the number of CSV steps."""
    with (out / "trajectories.csv").open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == TRAJECTORY_COLUMNS
    body = rows[1:]
    assert body and len(body) % n_vehicles == 0
    ts = [float(r[0]) for r in body]
    steps = len(body) // n_vehicles
    assert ts == [round(0.1 * (i // n_vehicles), 3) for i in range(len(body))]
    for r in body:
        assert len(r) == len(TRAJECTORY_COLUMNS) and all(math.isfinite(float(x)) for x in r[3:6])
    assert all(r[7] == "" for r in body[-n_vehicles:])  # the last row holds the state, no command yet
    db = cantools.database.load_file(can_dbc.DBC_PATH)
    frames = list(can.LogReader(str(out / "can.log")))
    assert frames
    for f in frames:
        db.decode_message(f.arbitration_id, f.data)
    assert frames[-1].timestamp <= ts[-1] + 1e-6
    return steps


def test_a_node_that_raises_ends_the_run_cleanly_marked_partial(build_dir, tmp_path):
    def break_node(n, run):
        if n == 49:
            def tick(now_ns):
                raise ZeroDivisionError("injected bug")
            run.nodes[1].tick = tick

    scenario = Scenario(case=2, accel=-6.0, range=5.0, duration=20.0, seed=1)
    run = SilRun(SilOptions(profile=scenario.profile(), duration=20.0, build_dir=build_dir, out=tmp_path,
                            on_step=break_node))
    with pytest.raises(NodeError, match="follower 2.*ZeroDivisionError"):
        run.run()
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["partial"] is True and saved["node_exceptions"] == 1 and "NodeError" in saved["error"]
    assert run.result is not None and run.result.partial and "follower 2" in run.result.error
    assert _check_outputs(tmp_path) == 51


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_sil_run_leaves_readable_files(build_dir, tmp_path, sig):
    proc = subprocess.Popen(
        [sys.executable, "-m", "sdhl_runtime.cli", "sil", "--case", "1", "--duration", "60", "--realtime",
         "--out", str(tmp_path), "--build-dir", str(build_dir)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    log = tmp_path / "can.log"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # wait until it is mid-run: the log grows as it goes
        if log.exists() and log.stat().st_size > 20_000:
            break
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("the run never got going")
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "partial" in err
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["partial"] is True and signal.Signals(sig).name in saved["error"]
    steps = _check_outputs(tmp_path)
    assert 5 <= steps < 600 and saved["steps"] == steps - 1


# --- the CLI -----------------------------------------------------------------------------------------------

def test_sil_cli_with_a_fault_file(build_dir, tmp_path, capsys):
    rc = main(["sil", "--case", "2", "--duration", "30", "--faults", str(DOCS / "13_bias.toml"), "--out",
               str(tmp_path), "--build-dir", str(build_dir), "--json"])
    assert rc == 0
    m = json.loads(capsys.readouterr().out)
    assert m["fault_schedule"] == "bias" and m["faults"][0]["detected"]
    assert json.loads((tmp_path / "metrics.json").read_text())["faults"] == m["faults"]


def test_sil_cli_bad_fault_file_exits_2(build_dir, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[faults]]\nkind = "drop"\nmessages = ["LeaderState"]\np = 2.0\n')
    assert main(["sil", "--duration", "12", "--faults", str(bad), "--out", str(tmp_path / "o"),
                 "--build-dir", str(build_dir)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "faults[0].p" in err[0]


def test_campaign_cli_summary_json_and_markdown(build_dir, tmp_path, capsys):
    faults = tmp_path / "faults"
    faults.mkdir()
    for name in ("00_none.toml", "08_spoof.toml", "16_solver_nonfinite.toml"):
        shutil.copy(DOCS / name, faults / name)
    rc = main(["campaign", "--faults", str(faults), "--seeds", "1", "--cases", "2", "--duration", "30",
               "--workers", "1", "--out", str(tmp_path / "out"), "--build-dir", str(build_dir), "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["partial"] is False and report["meta"]["runs"] == 6
    for controller in ("sdhl", "baseline"):
        v = report["verdict"][controller]
        assert v["pass"] and v["collisions"] == 0 and v["commands_out_of_bounds"] == 0 and v["exceptions"] == 0
    spoof = [r for r in report["rows"] if r["fault"] == "spoof" and r["controller"] == "sdhl"][0]
    assert spoof["faults"][0]["detected_runs"] == 1 and spoof["faults"][0]["latency_max_s"] == 0.0
    md = (tmp_path / "out" / "campaign.md").read_text()
    assert "| fault |" in md and "sdhl: PASS" in md
    assert json.loads((tmp_path / "out" / "campaign.json").read_text())["verdict"] == report["verdict"]
    assert report["meta"]["reused_runs"] == 0 and len(list((tmp_path / "out" / "runs").glob("*.json"))) == 6
    # run again into the same folder: every run comes from the store, the same summary; a changed job reruns
    args = ["campaign", "--faults", str(faults), "--seeds", "1", "--cases", "2", "--duration", "30", "--workers",
            "1", "--out", str(tmp_path / "out"), "--build-dir", str(build_dir), "--json"]
    assert main(args) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["meta"]["reused_runs"] == 6
    assert again["rows"] == report["rows"] and again["runs"] == report["runs"]
    assert main([*args[:8], "31", *args[9:]]) == 0
    assert json.loads(capsys.readouterr().out)["meta"]["reused_runs"] == 0


def test_campaign_in_a_process_pool(build_dir, tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "sdhl_runtime.cli", "campaign", "--only", "corrupt,solver_timeout", "--seeds", "1",
         "--duration", "20", "--workers", "2", "--out", str(tmp_path), "--build-dir", str(build_dir)],
        cwd=ROOT, capture_output=True, text=True, timeout=600, env={**os.environ, "PYTHONWARNINGS": "error"})
    assert out.returncode == 0, out.stderr
    assert "sdhl: PASS" in out.stdout and "8/8 runs" in out.stderr
    report = json.loads((tmp_path / "campaign.json").read_text())
    assert len(report["runs"]) == 8 and all(r["exception"] is None for r in report["runs"])


def test_campaign_bad_input_exits_2(tmp_path, capsys):
    assert main(["campaign", "--only", "nosuch", "--out", str(tmp_path)]) == 2
    assert "--only" in capsys.readouterr().err


def test_faultschedule_is_plain_data():
    s = FaultSchedule(name="empty")
    assert s.to_mapping() == {"name": "empty", "description": "", "seed": 0, "faults": []}
