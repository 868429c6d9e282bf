"""Closed-loop SIL scenarios over CAN, each with physical pass criteria; the same on the virtual bus and vcan0."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time

import cantools
import numpy as np
import pytest

import can_dbc
from hil_sim.faults import schedule_from_mapping
from hil_sim.profiles import Scenario
from hil_sim.sil import SilOptions, SilRun
from sdhl_runtime.config import SdhlConfig

from _seams import ManualClock
from _solvers import ROOT, ensure

LEADER_IDS = {can_dbc.frame_id(t) for t in (can_dbc.LeaderState, can_dbc.LeaderRadar, can_dbc.LeaderPosition)}


@pytest.fixture(scope="module")
def build_dir():
    ensure(SdhlConfig(controller="baseline"))
    return ensure(SdhlConfig())


@pytest.fixture(params=["virtual", pytest.param("socketcan", marks=pytest.mark.vcan)])
def bus(request):
    if request.param == "socketcan":
        request.getfixturevalue("vcan_channel")
    return request.param


def run_sil(build_dir, bus, out=None, controller="sdhl", case=2, accel=-6.0, rng=5.0, duration=40.0, **kw):
    scenario = Scenario(case=case, accel=accel, range=rng, duration=duration, seed=kw.pop("seed", 1))
    opts = SilOptions(profile=scenario.profile(), controller=controller, duration=duration, bus=bus,
                      build_dir=build_dir, out=out, seed=scenario.seed, **kw)
    run = SilRun(opts)
    return run, run.run()


# On vcan the suite runs inside a QEMU microVM under software emulation (no KVM), where the CPU is some 30x
# slower than the host: runs there are shorter, and the compute budget is checked on the host's virtual bus only.
DURATION = {"virtual": 40.0, "socketcan": 16.0}


@pytest.mark.parametrize("controller", ["sdhl", "baseline"])
def test_case2_hard_braking_no_collision(build_dir, bus, controller, tmp_path):
    """Case 2, -6 m/s^2 by 5 m/s: no collision, a safe minimum gap, every step within the budget."""
    _, res = run_sil(build_dir, bus, out=tmp_path, controller=controller, duration=DURATION[bus])
    m = res.metrics
    assert m["collisions"] == [0, 0] and m["collisions_detail"] == []
    assert min(m["min_gap"]) > 5.0
    if bus == "virtual":
        assert m["deadline_misses"] == 0
    assert m["missed_commands"] == 0
    assert m["rejected_frames"] == {}
    assert m["partial"] is False
    for name in ("trajectories.csv", "metrics.json", "can.log"):
        assert (tmp_path / name).stat().st_size > 0


def test_sdhl_damps_the_oscillation_better_than_baseline(build_dir):
    """Case 1 (+-2 m/s^2, +-2 m/s): the SMPC's follower accelerations range less than the baseline's."""
    _, sdhl = run_sil(build_dir, "virtual", case=1, accel=2.0, rng=2.0, duration=40.0)
    _, base = run_sil(build_dir, "virtual", controller="baseline", case=1, accel=2.0, rng=2.0, duration=40.0)
    assert sdhl.metrics["collisions"] == [0, 0]
    assert sum(sdhl.metrics["accel_range"]) < sum(base.metrics["accel_range"])


def test_leader_messages_lost_mid_run_switch_to_acc_and_back(build_dir, bus):
    t_off, t_on = (20.0, 25.0) if bus == "virtual" else (11.0, 13.0)

    def drop_leader(t, msg):
        if t_off <= t < t_on and msg.arbitration_id in LEADER_IDS:
            return ()
        return (msg,)

    run, res = run_sil(build_dir, bus, case=1, accel=1.0, rng=1.0, duration=t_on + 5.0 if bus == "virtual" else 14.0,
                       frame_filter=drop_leader)
    changes = res.metrics["mode_changes"]
    for k in (1, 2):
        mine = [c for c in changes if c["follower"] == k]
        to_acc = [c for c in mine if c["to"] == "ACC"]
        back = [c for c in mine if c["from"] == "ACC" and c["to"] == "SDHL"]
        assert to_acc and t_off < to_acc[0]["t"] <= t_off + 3 * 0.1 + 1e-9, mine
        assert "LEADER_LOST" in to_acc[0]["faults"]
        assert back and t_on <= back[0]["t"] <= t_on + 0.3, mine
    assert res.metrics["collisions"] == [0, 0]


def test_ego_sensor_loss_brings_the_car_to_a_controlled_stop(build_dir):
    ego2 = {can_dbc.frame_id(can_dbc.EgoSensors, 2), can_dbc.frame_id(can_dbc.EgoRangeRate, 2)}

    def drop_ego(t, msg):
        return () if t >= 15.0 and msg.arbitration_id in ego2 else (msg,)

    run, res = run_sil(build_dir, "virtual", case=1, accel=1.0, rng=1.0, duration=35.0, frame_filter=drop_ego)
    traj = run.world.trajectories()
    i = traj.follower(2)
    assert traj.v[-1, i] == pytest.approx(0.0, abs=0.05)  # stopped
    assert np.all(np.diff(traj.v[traj.t >= 15.5, i]) <= 1e-9)  # monotone deceleration, no restart
    assert traj.a[traj.t >= 15.5, i].min() >= -3.0 - 1e-6  # controlled: the stop law's deceleration, no harsher
    assert any(c["follower"] == 2 and c["to"] == "STOP" for c in res.metrics["mode_changes"])
    assert res.metrics["collisions"] == [0, 0]


def test_injected_solver_fault_is_survived(build_dir):
    window = range(150, 160)  # steps: t in [15.0, 16.0)
    faults = schedule_from_mapping({"name": "nan", "faults": [
        {"kind": "solver_nonfinite", "followers": [1], "start": window.start / 10, "end": window.stop / 10}]})
    run, res = run_sil(build_dir, "virtual", duration=40.0, faults=faults)
    m = res.metrics
    assert m["collisions"] == [0, 0] and min(m["min_gap"]) > 5.0
    assert run.nodes[0].stats.solver_failures == len(window)
    modes = [(c["from"], c["to"]) for c in m["mode_changes"] if c["follower"] == 1]
    assert ("SDHL", "ACC") in modes and ("STOP", "SDHL") in modes


class StepCosts:
    """The lock-step runners' CPU clock (``SilOptions.runner_cpu_clock``): a runner reads it at the start and at the
    end of each of its steps, so runner step ``j`` (step ``n``, follower ``k``: ``j = n * followers + k - 1``) costs
    ``costs.get(j, default)`` ns."""

    def __init__(self, costs: dict[int, int], default: int) -> None:
        self.costs = costs
        self.default = default
        self.calls = 0
        self.now = 0

    def __call__(self) -> int:
        j, end = divmod(self.calls, 2)
        self.calls += 1
        if end:
            self.now += self.costs.get(j, self.default)
        return self.now


# timing fields of metrics.json, and what only the realtime pacing adds
TIMING_FIELDS = {"compute_time_us", "compute_histogram", "wall_time_s", "realtime_factor", "deadline_misses"}


def test_the_lockstep_budget_is_checked_once_per_step_on_the_injected_cpu_clock(build_dir):
    """The SIL's lock-step budget (``budget_ms``, per node step, on the runners' CPU clock): follower 1's step 30
    takes exactly the budget (on time), follower 2's step 40 one nanosecond more (one miss, in its histogram's
    next bucket). A miss is counted, nothing more: the run is otherwise the run without it. The nodes' own clock
    is frozen, so they flag nothing (the node's deadline is tested in test_node.py)."""
    budget = 10_000_000
    slow = StepCosts({30 * 2: budget, 40 * 2 + 1: budget + 1}, default=1_000_000)
    run, res = run_sil(build_dir, "virtual", duration=12.0, budget_ms=10.0, runner_cpu_clock=slow,
                       node_clock=ManualClock())
    m = res.metrics
    assert m["steps"] == 120 and slow.calls == 2 * 2 * 120
    assert m["deadline_misses"] == 1
    hist = m["compute_histogram"]
    assert [h["steps"] for h in hist] == [120, 120] and [h["deadline_misses"] for h in hist] == [0, 1]
    assert hist[0]["histogram"]["<=10000us"] == 1 and hist[0]["histogram"]["<=1000us"] == 119
    assert hist[1]["histogram"]["<=20000us"] == 1 and hist[1]["histogram"]["<=1000us"] == 119
    assert all(n.stats.deadline_misses == 0 for n in run.nodes)
    _, clean = run_sil(build_dir, "virtual", duration=12.0, budget_ms=10.0,
                       runner_cpu_clock=StepCosts({}, default=1_000_000), node_clock=ManualClock())
    assert clean.metrics["deadline_misses"] == 0
    assert {k: v for k, v in m.items() if k not in TIMING_FIELDS} == \
        {k: v for k, v in clean.metrics.items() if k not in TIMING_FIELDS}


def test_realtime_sil_is_paced_by_the_realtime_runner_on_the_injected_clock(build_dir):
    """``realtime``: step n starts at t0 + n * dt of ``SilOptions.clock``, waiting in ``SilOptions.sleep`` (nothing
    waits for real here). Step 5 takes 250 ms: the period it overran into is lost, counted as a late start (a
    deadline miss of the run), the next step runs at once, and the grid holds after it (absolute deadlines, no
    burst of catch-up steps). Every simulated step still runs."""
    period = 100_000_000
    clock = ManualClock(now=7_000)
    starts: list[int] = []

    def on_step(n, run):  # the end of each simulated step; nothing else moves the clock inside a step
        starts.append(clock.now)
        if n == 5:
            clock.advance(250_000_000)

    run, res = run_sil(build_dir, "virtual", duration=12.0, realtime=True, clock=clock, sleep=clock.sleep,
                       node_clock=ManualClock(), runner_cpu_clock=ManualClock(), on_step=on_step)
    m = res.metrics
    assert m["steps"] == 120 and m["partial"] is False and len(starts) == 120
    t0 = 7_000
    assert starts == [t0 + n * period for n in range(6)] + [t0 + 750_000_000] + \
        [t0 + (n + 1) * period for n in range(7, 120)]
    assert m["deadline_misses"] == 1  # the lost period (the nodes and the lock-step budget: none)
    assert m["realtime_pacing"]["late_starts"] == 1 and m["realtime_pacing"]["steps"] == 120
    assert m["realtime_pacing"]["deadline_misses"] == 1  # the 250 ms step itself, against the 100 ms period
    assert clock.slept and all(0 < s <= 0.01 for s in clock.slept)


def test_can_log_decoded_with_cantools_reproduces_trajectory_speeds(build_dir, tmp_path):
    run_sil(build_dir, "virtual", out=tmp_path, duration=12.0)
    db = cantools.database.load_file(can_dbc.DBC_PATH)
    speeds: dict[tuple[int, float], float] = {}
    for line in (tmp_path / "can.log").read_text().splitlines():
        stamp, _, frame = line.split()[:3]
        fid, data = frame.split("#")
        name = db.get_message_by_frame_id(int(fid, 16)).name
        if name.startswith("EgoSensors_"):
            k = int(name.rsplit("_", 1)[1])
            speeds[(k, round(float(stamp.strip("()")), 3))] = db.decode_message(int(fid, 16), bytes.fromhex(data))[
                "Speed"]
    with (tmp_path / "trajectories.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["role"] == "follower"]
    checked = 0
    for r in rows:
        key = (int(r["vehicle"]) - 1, round(float(r["t"]), 3))
        if key in speeds:
            assert abs(speeds[key] - float(r["v"])) <= 0.005 + 1e-4  # half the 0.01 m/s resolution
            checked += 1
    assert checked >= 2 * 119


@pytest.mark.parametrize("n_followers", [1, 5])
def test_any_platoon_size(build_dir, n_followers):
    _, res = run_sil(build_dir, "virtual", n_followers=n_followers, duration=20.0)
    m = res.metrics
    assert len(m["min_gap"]) == n_followers and m["collisions"] == [0] * n_followers


def test_sil_cli_writes_files_and_json(build_dir, tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "sdhl_runtime.cli", "sil", "--case", "2", "--accel", "-6", "--range", "5",
         "--duration", "15", "--out", str(tmp_path), "--build-dir", str(build_dir), "--json"],
        capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    m = json.loads(out.stdout)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("collisions", "min_gap", "accel_range", "min_ps", "fft_mean_magnitude", "fft_mean_frequency",
                "oscillation_transfer", "deadline_misses", "compute_time_us", "rejected_frames", "mode_changes"):
        assert key in m and key in saved
    assert set(m["compute_time_us"]) >= {"median", "p99", "max"}
    with (tmp_path / "trajectories.csv").open() as fh:
        header = next(csv.reader(fh))
    assert header == ["t", "vehicle", "role", "x", "v", "a", "gap", "u", "mode"]


@pytest.mark.parametrize("args, field", [
    (["--case", "1", "--accel", "-2"], "accel"),
    (["--followers", "9"], "n_followers"),
    (["--bus", "socketcan", "--channel", "nosuchcan0"], "--bus"),
])
def test_sil_bad_input_exits_2(build_dir, tmp_path, args, field):
    out = subprocess.run([sys.executable, "-m", "sdhl_runtime.cli", "sil", *args, "--duration", "12", "--out",
                          str(tmp_path), "--build-dir", str(build_dir)], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and field in out.stderr


def test_benchmark_sixty_seconds_two_followers_lockstep(build_dir):
    """Benchmark (reported, not asserted): wall time of a 60 s, 2-follower lock-step run on the virtual bus."""
    t0 = time.perf_counter()
    _, res = run_sil(build_dir, "virtual", duration=60.0)
    wall = time.perf_counter() - t0
    print(f"\nSIL 60 s x 2 followers lock-step: {wall:.2f} s wall, {60.0 / wall:.0f}x real time")
    assert math.isfinite(wall) and res.metrics["steps"] == 600


def test_sil_rebuilds_a_stale_solver_or_refuses_with_no_generate(build_dir, tmp_path):
    """A library of another spec (here: other driver parameters) is never run: rebuilt, or refused in one line."""
    import shutil

    shutil.copytree(build_dir / "sdhl_n50", tmp_path / "b" / "sdhl_n50")
    params = tmp_path / "params.json"
    params.write_text(json.dumps({"driver": {"v0": 20.5, "beta": 1.8, "s_c": 5.5, "alpha": 2.6, "sigma0": 0.35}}))
    base = [sys.executable, "-m", "sdhl_runtime.cli", "sil", "--duration", "11", "--followers", "1",
            "--out", str(tmp_path / "o"), "--build-dir", str(tmp_path / "b"), "--driver-params", str(params)]
    refused = subprocess.run([*base, "--no-generate"], capture_output=True, text=True, cwd=ROOT)
    assert refused.returncode == 2 and "built for spec" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1
    rebuilt = subprocess.run(base, capture_output=True, text=True, cwd=ROOT)
    assert rebuilt.returncode == 0, rebuilt.stderr
    manifest = json.loads((tmp_path / "b" / "sdhl_n50" / "manifest.json").read_text())
    assert manifest["params"]["driver"]["v0"] == 20.5


# --- the safety layer in the loop (issue 13) ---------------------------------------------------------------------


def _emergency_stop(build_dir, controller, accel, safety, v=30.0, settle=10.0):
    """The leader stops from ``v`` at ``accel`` 0.8 s after the background HV does (hil_sim.hard's scripted leader):
    the followers start 15 m apart, as in the issue's replay that ended 30 m inside the leader."""
    from hil_sim.hard import ScriptedLeader, _brake_profile

    duration = settle + v / -accel + 12.0
    cfg = SdhlConfig()
    hv = _brake_profile(v, accel, settle, duration)
    leader = _brake_profile(v, accel, settle + 0.8, duration)
    n = round(duration / cfg.vehicle.dt)

    def hook(world):
        world.leader = ScriptedLeader(leader, cfg.vehicle.dt, n)

    opts = SilOptions(profile=hv, controller=controller, duration=duration, build_dir=build_dir, seed=0,
                      leader_gap=v + 6.0, world_hook=hook, safety=safety)
    run = SilRun(opts)
    return run, run.run()


@pytest.mark.parametrize("controller", ["sdhl", "baseline"])
@pytest.mark.parametrize("accel", [-8.5, -9.0])
def test_emergency_stop_from_30_collides_without_the_layer_not_with_it(build_dir, controller, accel):
    d0 = 2.0
    run_off, off = _emergency_stop(build_dir, controller, accel, safety=False)
    assert any(c.rear >= 2 for c in run_off.world.collisions)  # -5 m/s^2 of comfort braking is not enough
    assert off.metrics["safety"] == "off" and off.metrics["safety_interventions"] == [0, 0]
    run_on, on = _emergency_stop(build_dir, controller, accel, safety=True)
    m = on.metrics
    assert [c for c in run_on.world.collisions if c.rear >= 2] == []
    traj = run_on.world.trajectories()
    gaps = traj.gap[:, 2:]
    assert float(np.min(gaps)) >= d0 - 1e-6  # the guarantee: never below d0, standstill included
    assert float(np.min(traj.a[:, 2:])) < -5.0  # it took the emergency capacity to get there
    assert float(np.min(traj.u[:-1, 2:])) >= -9.0 - 1e-9
    assert m["safety"] == "on" and min(m["safety_interventions"]) > 0 and min(m["safety_emergency_steps"]) > 0
    assert all(s is not None and s >= 0.0 for s in m["safety_min_slack"])
    assert m["commands_out_of_bounds"] == 0 and m["commands_checked"] > 0
    assert all(f.clipped_commands == 0 for f in run_on.world.followers)  # the plant executed every command
    assert traj.v[-1, 2:].max() < 0.05 and float(np.min(traj.gap[-1, 2:])) >= d0 - 1e-6


def test_commands_below_a_min_count_out_of_bounds_unless_the_layer_set_them(build_dir):
    """The SIL's bounds check: [a_emergency, a_max] for a command the layer set, [a_min, a_max] for any other."""
    run, _ = _emergency_stop(build_dir, "baseline", -9.0, safety=True)
    assert run.commands_out_of_bounds == []
    enc = can_dbc.Encoder()
    layer_set = run._layer_set[1][-1]  # noqa: SLF001 - a command follower 1's layer set
    assert layer_set < -5.0
    run._take_commands([enc.encode(can_dbc.AccelCommand(1, layer_set, can_dbc.Mode.SDHL))], set())  # noqa: SLF001
    assert run.commands_out_of_bounds == []
    recent = run._layer_set[1]  # noqa: SLF001
    other = next(u for u in (-5.5, -5.63, -6.17, -7.29, -8.41) if all(abs(u - r) > 0.02 for r in recent))
    run._take_commands([enc.encode(can_dbc.AccelCommand(1, other, can_dbc.Mode.SDHL))], set())  # noqa: SLF001
    assert len(run.commands_out_of_bounds) == 1


@pytest.mark.parametrize("controller", ["sdhl", "baseline"])
def test_platoon_stops_at_least_d0_behind_and_restarts_smoothly(build_dir, controller):
    """Stop-and-go to standstill: the background HV brakes at -3 m/s^2 to a stop, stands 8 s, pulls away to
    12 m/s; the leader repeats it a human reaction later. Every follower stands >= d0 behind its predecessor, then
    follows again: it moves off within 3 s of its predecessor, without exceeding the comfort bounds or a jerk of
    10 m/s^3, and is back at speed at the end."""
    from hil_sim.hard import STANDSTILL_SPEED, hard_cells

    cell = next(c for c in hard_cells(["stop_and_go"]) if c.safety)
    settle, cfg = 10.0, SdhlConfig()
    duration = cell.natural_duration(settle)
    extra = cell.sil_extras(0, settle, duration, cfg)
    run = SilRun(SilOptions(profile=cell.profile(duration, settle), controller=controller, duration=duration,
                            build_dir=build_dir, seed=0, metrics_t_start=settle, **extra))
    res = run.run()
    traj = run.world.trajectories()
    dt = cfg.vehicle.dt
    assert [c for c in run.world.collisions if c.rear >= 2] == []
    for k in (1, 2):
        i = traj.follower(k)
        standing = (traj.v[:, i] < STANDSTILL_SPEED) & (traj.v[:, i - 1] < STANDSTILL_SPEED)
        assert standing.sum() * dt > 3.0, "the platoon came to a standstill"
        assert float(np.min(traj.gap[standing, i])) >= 2.0  # d0
        assert float(np.min(traj.gap[:, i])) >= 2.0
        # moves off after its predecessor, not long after
        stood = np.arange(traj.t.size) > np.flatnonzero(standing)[0]
        pred_go = np.flatnonzero((traj.v[:, i - 1] > 0.5) & stood)[0]
        own_go = np.flatnonzero((traj.v[:, i] > 0.5) & stood)[0]
        assert 0 <= (own_go - pred_go) * dt <= 3.0
        after = slice(pred_go, None)
        assert float(np.max(traj.a[after, i])) <= cfg.vehicle.a_max + 1e-9
        jerk = np.abs(np.diff(traj.a[after, i])) / dt
        assert float(np.max(jerk)) <= 10.0
        assert traj.v[-1, i] > 10.0
    assert res.metrics["commands_out_of_bounds"] == 0


@pytest.mark.parametrize("controller", ["sdhl", "baseline"])
def test_iso15622_limits_bound_every_command_by_speed_and_jerk(controller, tmp_path):
    """limits: iso15622 -- every command the nodes send stays inside the profile's bounds at the ego speed and moves
    by at most its jerk limit per period (a 0.01 m/s^2 bus step of rounding), unless the safety layer braked."""
    import csv
    import dataclasses

    from _solvers import ensure

    config = dataclasses.replace(SdhlConfig(controller=controller),
                                 vehicle=dataclasses.replace(SdhlConfig().vehicle, limits="iso15622"))
    where = ensure(config)
    _, res = run_sil(where, "virtual", out=tmp_path, controller=controller, duration=40.0, config=config)
    assert res.metrics["collisions"] == [0, 0]
    veh, dt = config.vehicle, config.vehicle.dt
    with open(tmp_path / "trajectories.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["u"] not in ("", None)]
    by_vehicle: dict[str, list[dict[str, str]]] = {}
    for r in rows:
        by_vehicle.setdefault(r["vehicle"], []).append(r)
    checked = moved = 0
    for series in by_vehicle.values():
        for prev, cur in zip(series, series[1:]):
            # the node samples the ego speed between the two rows' speeds: bounds and limit over that interval
            speeds = (float(prev["v"]), float(cur["v"]))
            u, u_prev = float(cur["u"]), float(prev["u"])
            lo = min(veh.command_bounds(v)[0] for v in speeds)
            hi = max(veh.command_bounds(v)[1] for v in speeds)
            assert lo - 0.011 <= u <= hi + 0.011, (cur, lo, hi)
            assert abs(u - u_prev) <= max(veh.jerk_limit(v) for v in speeds) * dt + 0.011, (prev, cur)
            checked += 1
            moved += abs(u - u_prev) > 0.2
    assert checked > 500 and moved > 5
