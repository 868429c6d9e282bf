"""The SIL world: exact kinematics, standstill, equilibrium start, collisions, profiles, scenarios, determinism."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil_sim import (
    TRAJECTORY_COLUMNS,
    BrakingProfile,
    Follower,
    HumanLeader,
    OscillationProfile,
    PiecewiseAccelProfile,
    ReplayProfile,
    Scenario,
    SimulationError,
    World,
    ovm_equilibrium_gap,
    ovm_max_speed,
    paper_scenarios,
)
from hil_sim.vehicles import advance_constant_accel, advance_lag
from sdhl_runtime.config import DriverModel, SdhlConfig, Vehicle
from sdhl_runtime.driver_model import optimal_velocity
from sdhl_runtime.errors import ConfigError

NOISELESS = SdhlConfig().with_driver(sigma0=0.0)
VEH = Vehicle()
TAU = VEH.tau_a


def cruise(speed: float = 17.0, duration: float = 60.0) -> PiecewiseAccelProfile:
    return PiecewiseAccelProfile(speed, [0.0], [0.0], duration, name="cruise")


def zero_commands(world: World) -> dict[int, float]:
    return {k: 0.0 for k in range(1, world.n_followers + 1)}


# -- closed forms of the first-order lag from a(0) = a0 under a constant command u ---------------------------


def lag_accel(t: float, a0: float, u: float) -> float:
    return u + (a0 - u) * math.exp(-t / TAU)


def lag_speed(t: float, v0: float, a0: float, u: float) -> float:
    return v0 + u * t + (a0 - u) * TAU * (1.0 - math.exp(-t / TAU))


def lag_position(t: float, x0: float, v0: float, a0: float, u: float) -> float:
    return x0 + v0 * t + 0.5 * u * t * t + (a0 - u) * TAU * (t - TAU * (1.0 - math.exp(-t / TAU)))


# -- kinematics ----------------------------------------------------------------------------------------------


def test_constant_acceleration_is_exact() -> None:
    x, v = 3.0, 10.0
    for _ in range(50):
        x, v, a = advance_constant_accel(x, v, 0.7, 0.1)
    t = 5.0
    assert a == 0.7
    assert v == pytest.approx(10.0 + 0.7 * t, abs=1e-12)
    assert x == pytest.approx(3.0 + 10.0 * t + 0.5 * 0.7 * t * t, abs=1e-9)


def test_constant_braking_stops_at_the_exact_stop_distance() -> None:
    x, v = 0.0, 10.0
    speeds = []
    for _ in range(60):  # 6 s at -4 m/s^2: the stop is at 2.5 s, mid-run
        x, v, a = advance_constant_accel(x, v, -4.0, 0.1)
        speeds.append(v)
    assert min(speeds) >= 0.0
    assert v == 0.0 and a == 0.0
    assert x == pytest.approx(10.0**2 / (2 * 4.0), abs=1e-12)


def test_lag_step_response_matches_closed_form() -> None:
    f = Follower(VEH, position=-20.0, speed=12.0, accel=0.5)
    for n in range(1, 81):
        f.step(2.0)
        t = n * VEH.dt
        assert f.actuator_accel == pytest.approx(lag_accel(t, 0.5, 2.0), abs=1e-12)
        assert f.speed == pytest.approx(lag_speed(t, 12.0, 0.5, 2.0), abs=1e-10)
        assert f.position == pytest.approx(lag_position(t, -20.0, 12.0, 0.5, 2.0), abs=1e-9)
    assert f.clipped_commands == 0


def test_follower_command_is_clipped_to_the_actuator_bounds() -> None:
    f = Follower(VEH, position=0.0, speed=10.0)
    assert f.step(9.0) == VEH.a_max
    assert f.step(-50.0) == -9.0  # the car's emergency capacity, below the controllers' comfort a_min
    assert f.step(-7.0) == -7.0  # the safety layer's emergency commands are executed, not clipped to a_min
    assert f.clipped_commands == 2


def test_follower_braking_to_standstill_stays_non_negative_and_stops_where_closed_form_says() -> None:
    f = Follower(VEH, position=0.0, speed=17.0)
    speeds = []
    for _ in range(120):
        f.step(VEH.a_min)
        speeds.append(f.speed)
    assert min(speeds) >= 0.0
    assert f.speed == 0.0 and f.accel == 0.0
    # Stop time of the closed form, by bisection on v(t) = 0 (the speed is decreasing throughout).
    lo, hi = 0.0, 12.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if lag_speed(mid, 17.0, 0.0, VEH.a_min) > 0 else (lo, mid)
    assert f.position == pytest.approx(lag_position(lo, 0.0, 17.0, 0.0, VEH.a_min), abs=1e-9)


def test_follower_at_rest_launches_only_when_its_acceleration_turns_positive() -> None:
    # At rest with the brake actuator at -3 m/s^2, then a launch command: the car waits while the lagged
    # acceleration is still negative, then moves exactly like a lag started at (v, a) = (0, 0).
    x, v, a = advance_lag(5.0, 0.0, -3.0, 2.0, 1.0, TAU)
    t_launch = TAU * math.log((2.0 + 3.0) / 2.0)
    rest = 1.0 - t_launch
    assert x == pytest.approx(lag_position(rest, 5.0, 0.0, 0.0, 2.0), abs=1e-12)
    assert v == pytest.approx(lag_speed(rest, 0.0, 0.0, 2.0), abs=1e-12)
    assert a == pytest.approx(lag_accel(1.0, -3.0, 2.0), abs=1e-12)


def test_speed_dip_within_a_step_is_caught() -> None:
    # Slow, braking hard, command reversed: the closed-form speed dips below 0 mid-step and recovers by its end.
    v0, a0, u, h = 0.02, -1.0, 3.0, 1.0
    assert lag_speed(h, v0, a0, u) > 0.0
    t_min = TAU * math.log((u - a0) / u)
    assert lag_speed(t_min, v0, a0, u) < 0.0
    x, v, a = advance_lag(0.0, v0, a0, u, h, TAU)
    # It waits at rest until the acceleration crosses 0 at t_min instead of reversing, then accelerates as the
    # free solution does: it ends faster than that by exactly the free solution's (negative) speed at t_min.
    assert v == pytest.approx(lag_speed(h, v0, a0, u) - lag_speed(t_min, v0, a0, u), abs=1e-9)
    assert a == pytest.approx(lag_accel(h, a0, u), abs=1e-12)
    assert x > 0.0


@settings(max_examples=300, deadline=None)
@given(
    v=st.floats(0.0, 30.0),
    a=st.floats(-5.0, 3.0),
    u=st.floats(-5.0, 3.0),
    h=st.floats(0.01, 2.0),
    split=st.floats(0.05, 0.95),
)
def test_lag_step_is_exact_under_splitting_and_never_reverses(
    v: float, a: float, u: float, h: float, split: float
) -> None:
    # An exact solution composes: one step of h equals a step of s then one of h - s.
    x1, v1, a1 = advance_lag(0.0, v, a, u, h, TAU)
    xm, vm, am = advance_lag(0.0, v, a, u, split * h, TAU)
    x2, v2, a2 = advance_lag(xm, vm, am, u, h - split * h, TAU)
    assert v1 >= 0.0 and vm >= 0.0 and xm >= 0.0
    assert x2 == pytest.approx(x1, abs=1e-7)
    assert v2 == pytest.approx(v1, abs=1e-7)
    assert a2 == pytest.approx(a1, abs=1e-9)


def test_leader_braking_to_standstill_never_reverses() -> None:
    leader = HumanLeader(DriverModel(), 0.1, np.random.default_rng(0), position=0.0, speed=5.0)
    x_prev, speeds = 0.0, []
    for _ in range(100):
        leader.step(radar_gap=0.5)  # a car 0.5 m ahead and stopped: the driver model brakes hard
        speeds.append(leader.speed)
        assert leader.position >= x_prev
        x_prev = leader.position
    assert min(speeds) >= 0.0
    assert speeds[-1] < 0.5


def test_leader_acceleration_is_clipped_to_physical_limits() -> None:
    leader = HumanLeader(DriverModel(), 0.1, np.random.default_rng(0), position=0.0, speed=17.0)
    leader.step(radar_gap=1.0)  # v_op(1 m) ~ 0: the model asks for about -32 m/s^2
    assert leader.drawn_accel == -8.0 and leader.accel == -8.0
    leader.step(radar_gap=1e6)
    assert leader.accel <= 4.0


# -- equilibrium ---------------------------------------------------------------------------------------------


def test_ovm_equilibrium_gap_inverts_the_optimal_velocity() -> None:
    model = DriverModel()
    for v in (0.5, 5.0, 17.0, 19.5):
        s = ovm_equilibrium_gap(model, v)
        assert float(optimal_velocity(model, s)) == pytest.approx(v, abs=1e-9)
    assert ovm_equilibrium_gap(model, 0.0) == 0.0
    assert ovm_equilibrium_gap(model, 17.0) == pytest.approx(19.42, abs=0.01)


def test_ovm_equilibrium_gap_rejects_speeds_above_the_model_maximum() -> None:
    model = DriverModel()
    v_max = ovm_max_speed(model)
    assert v_max == pytest.approx(19.555, abs=1e-3)
    with pytest.raises(ConfigError) as err:
        ovm_equilibrium_gap(model, 20.0)
    assert err.value.field == "initial_speed" and "19.5" in str(err.value)
    with pytest.raises(ConfigError):
        World(cruise(25.0), 2)


def test_world_starts_in_equilibrium_with_the_config_distance_convention() -> None:
    cfg = SdhlConfig()
    w = World(cruise(), 3, config=cfg)
    s_star = ovm_equilibrium_gap(cfg.driver, 17.0)
    assert w.leader_sensors().radar_gap == pytest.approx(s_star, abs=1e-12)
    assert w.leader_sensors().radar_range_rate == 0.0
    for k in (1, 2, 3):
        sens = w.follower_sensors(k)
        assert sens.radar_gap == pytest.approx(cfg.vehicle.desired_gap, abs=1e-12)
        assert sens.speed == 17.0 and sens.accel == 0.0 and sens.radar_range_rate == 0.0
        assert w.gap_to_leader(k) == pytest.approx(cfg.vehicle.desired_leader_gap(k), abs=1e-12)
    assert w.collisions == []


def test_noiseless_equilibrium_stays_in_equilibrium() -> None:
    w = World(cruise(duration=60.0), 3, config=NOISELESS)
    w.run(zero_commands)
    tr = w.trajectories()
    assert w.done and tr.t.size == 601
    assert np.max(np.abs(tr.v - 17.0)) < 1e-9
    assert np.max(np.abs(tr.a)) < 1e-9
    assert np.max(np.abs(tr.gap[:, 1] - w.initial_leader_gap)) < 1e-8
    assert np.max(np.abs(tr.gap[:, 2:] - 15.0)) < 1e-9


def test_scenario_settle_period_is_equilibrium() -> None:
    w = World.from_scenario(Scenario(2, -6.0, 5.0, duration=30.0, n_followers=2), config=NOISELESS)
    w.run(zero_commands, n_steps=100)  # the first 10 s are the settle cruise
    tr = w.trajectories()
    assert np.max(np.abs(tr.v - 17.0)) < 1e-9
    assert np.max(np.abs(tr.gap[:, 2:] - 15.0)) < 1e-9


def test_replay_from_standstill_needs_an_explicit_leader_gap() -> None:
    prof = ReplayProfile(np.linspace(0.0, 5.0, 51), 0.1)
    with pytest.raises(ConfigError) as err:
        World(prof, 1)
    assert err.value.field == "leader_gap"
    w = World(prof, 1, leader_gap=2.0)
    assert w.leader_sensors().radar_gap == pytest.approx(2.0)


# -- collisions ----------------------------------------------------------------------------------------------


def test_collision_is_detected_at_the_first_sample_with_non_positive_gap() -> None:
    # A noiseless leader cruises at 17 m/s; follower 1 is commanded +3 m/s^2 and closes its 15 m gap along the
    # lag's closed-form trajectory: it touches at the first t_n with x_lag(t_n) - v t_n >= 15 m.
    w = World(cruise(duration=20.0), 2, config=NOISELESS)
    w.run(lambda world: {1: 3.0, 2: 0.0})
    expected = next(n for n in range(1, 201) if lag_position(n * 0.1, 0.0, 0.0, 0.0, 3.0) >= 15.0)
    contacts = [c for c in w.collisions if c.rear == 2]
    assert len(contacts) == 1  # one contact, recorded once although the cars keep overlapping
    assert contacts[0].front == 1 and contacts[0].step == expected
    assert contacts[0].t == pytest.approx(expected * 0.1) and contacts[0].gap <= 0.0
    assert w.done  # the run continued to the end
    assert w.trajectories().gap[-1, 2] < 0.0


def test_unresponsive_follower_hits_a_braking_leader() -> None:
    w = World.from_scenario(Scenario(2, -6.0, 5.0, duration=40.0, n_followers=2, seed=3))
    w.run(zero_commands)
    rears = {c.rear for c in w.collisions}
    assert 2 in rears  # follower 1 keeps 17 m/s and runs into the leader, who slowed to 12 m/s
    assert 1 not in rears  # the human leader follows its background HV


# -- stepping interface --------------------------------------------------------------------------------------


def test_step_rejects_bad_commands_and_stepping_past_the_end() -> None:
    w = World(cruise(duration=0.2), 2)
    with pytest.raises(SimulationError, match="missing"):
        w.step({1: 0.0})
    with pytest.raises(SimulationError, match="unknown"):
        w.step({1: 0.0, 2: 0.0, 3: 0.0})
    with pytest.raises(SimulationError, match=r"commands\[2\]"):
        w.step({1: 0.0, 3: 0.0})
    with pytest.raises(SimulationError, match="finite"):
        w.step({1: 0.0, 2: math.nan})
    assert w.step_index == 0 and np.all(np.isnan(w.trajectories().u))
    w.step({1: 0.0, 2: 0.0})
    w.step({1: 0.0, 2: 0.0})
    with pytest.raises(SimulationError, match="end"):
        w.step({1: 0.0, 2: 0.0})


def test_sensor_views_agree_with_the_state() -> None:
    w = World.from_scenario(Scenario(1, 3.0, 2.0, duration=30.0, n_followers=2, seed=1))
    w.run(lambda world: {1: 0.5, 2: -0.5}, n_steps=150)
    L = w.vehicle_length
    assert w.gap(1) == pytest.approx(w.position(0) - w.position(1) - L)
    assert w.range_rate(3) == w.speed(2) - w.speed(3)
    s = w.follower_sensors(2)
    assert (s.position, s.speed, s.accel, s.radar_gap) == (w.position(3), w.speed(3), w.accel(3), w.gap(3))
    assert w.gap_to_leader(2) == pytest.approx(w.gap(2) + L + w.gap(3))
    lead = w.leader_sensors()
    assert lead.radar_range_rate == w.speed(0) - w.speed(1)
    with pytest.raises(ConfigError):
        w.gap(0)


def test_trajectories_table_layout() -> None:
    w = World(cruise(duration=0.3), 2)
    w.step({1: 1.0, 2: -1.0}, modes={1: "sdhl", 2: "acc"})
    w.step({1: 0.0, 2: 0.0})
    tr = w.trajectories()
    rows = list(tr.rows())
    assert len(TRAJECTORY_COLUMNS) == 9 and len(rows) == 3 * 4
    t, vehicle, role, _x, _v, _a, gap, u, mode = rows[0]
    assert (t, vehicle, role, gap, u, mode) == (0.0, 0, "background_hv", None, None, None)
    assert rows[1][2] == "leader" and rows[1][7] is None and rows[1][6] is not None
    assert rows[2][2] == "follower" and rows[2][7] == 1.0 and rows[2][8] == "sdhl"
    assert rows[3][7] == -1.0 and rows[3][8] == "acc"
    assert rows[6][7] == 0.0 and rows[6][8] is None
    assert all(r[7] is None for r in rows[8:])  # last row: no command yet


# -- determinism ---------------------------------------------------------------------------------------------


def _run(seed: int) -> np.ndarray:
    w = World.from_scenario(Scenario(1, 2.0, 2.0, duration=30.0, n_followers=2, seed=seed))
    w.run(lambda world: {1: 0.3 * world.range_rate(2), 2: 0.3 * world.range_rate(3)})
    tr = w.trajectories()
    return np.stack([tr.x, tr.v, tr.a])


def test_same_seed_same_history_different_seed_different_history() -> None:
    a, b, c = _run(7), _run(7), _run(8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


# -- profiles ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("accel, rng", [(1.0, 1.0), (2.0, 3.0), (3.0, 1.0), (3.0, 2.0)])
def test_case1_profile_is_a_triangle_wave(accel: float, rng: float) -> None:
    p = OscillationProfile(accel, rng, 100.0)
    period = 4.0 * rng / accel
    assert p.period == pytest.approx(period)
    assert p.speed(0.0) == p.speed(9.99) == 17.0 and p.accel(5.0) == 0.0
    corners = p.breaks[(p.breaks >= 10.0) & (p.breaks <= 100.0 - period)]
    t = np.concatenate((np.linspace(10.0, 100.0 - period, 20001), corners))
    v = p.speed(t)
    assert v.max() == pytest.approx(17.0 + rng, abs=1e-9)
    assert v.min() == pytest.approx(17.0 - rng, abs=1e-9)
    assert np.max(np.abs(p.speed(t + period) - v)) < 1e-9
    assert set(np.round(np.unique(p.accel(t)), 12)) <= {accel, -accel}
    assert p.speed(10.0 + rng / accel) == pytest.approx(17.0 + rng)  # first peak after a half ramp
    # Mean speed over whole periods is the cruise speed.
    t0 = 10.0
    dist = p.distance(t0 + 3 * period) - p.distance(t0)
    assert dist / (3 * period) == pytest.approx(17.0, abs=1e-9)


def test_case1_profile_with_hold_is_a_trapezoid() -> None:
    p = OscillationProfile(2.0, 2.0, 60.0, hold=1.5)
    assert p.period == pytest.approx(4 * 2.0 / 2.0 + 3.0)
    assert p.speed(11.0) == pytest.approx(19.0) and p.speed(12.4) == pytest.approx(19.0)
    assert p.speed(12.6) < 19.0


@pytest.mark.parametrize("accel, rng", [(-4.0, 3.0), (-5.0, 4.0), (-6.0, 5.0)])
def test_case2_profile_brakes_by_range_and_holds(accel: float, rng: float) -> None:
    p = BrakingProfile(accel, rng, 60.0)
    t = np.linspace(0.0, 60.0, 60001)
    a = p.accel(t)
    assert a.min() == accel and a.max() == 0.0
    braking = t[a < 0]
    assert braking[0] == pytest.approx(10.0) and braking[-1] == pytest.approx(10.0 + rng / -accel, abs=2e-3)
    assert p.final_speed == pytest.approx(17.0 - rng)
    assert p.speed(59.0) == pytest.approx(17.0 - rng)
    assert p.speed(9.9) == 17.0


def test_case2_profile_optional_recovery() -> None:
    p = BrakingProfile(-5.0, 4.0, 60.0, recover_after=5.0, recover_accel=2.0)
    assert p.speed(10.8 + 4.9) == pytest.approx(13.0)
    assert p.speed(10.8 + 5.0 + 1.0) == pytest.approx(15.0)
    assert p.final_speed == pytest.approx(17.0)


def test_sampled_profile_is_exact_off_grid_corners() -> None:
    # A = 3, R = 1: ramps of 1/3 s and 2/3 s, corners between the 0.1 s grid points.
    p = OscillationProfile(3.0, 1.0, 20.0)
    s = p.sample(0.1)
    assert s.t.size == 201 and s.t[-1] == pytest.approx(20.0)
    fine = np.linspace(0.0, 20.0, 2_000_001)
    trapz = np.concatenate(([0.0], np.cumsum(0.5 * (p.speed(fine)[1:] + p.speed(fine)[:-1]) * np.diff(fine))))
    assert np.max(np.abs(s.distance - np.interp(s.t, fine, trapz))) < 1e-6
    assert np.array_equal(s.speed, p.speed(s.t))


def test_replay_profile_passes_through_samples() -> None:
    rng = np.random.default_rng(0)
    v = 15.0 + np.cumsum(rng.normal(0, 0.05, 300))
    p = ReplayProfile(v, 0.1)
    t = np.arange(300) * 0.1
    assert p.initial_speed == v[0]
    assert np.max(np.abs(p.speed(t) - v)) < 1e-9
    expected = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.1)))
    assert np.max(np.abs(p.distance(t) - expected)) < 1e-8
    assert p.speed(1000.0) == pytest.approx(v[-1])  # holds the last speed
    assert p.accel(0.05) == pytest.approx((v[1] - v[0]) / 0.1)
    with pytest.raises(ConfigError, match="negative"):
        ReplayProfile([1.0, -0.1, 2.0], 0.1)
    with pytest.raises(ConfigError):
        ReplayProfile([1.0, math.nan], 0.1)


def test_world_background_vehicle_follows_its_profile() -> None:
    p = OscillationProfile(3.0, 2.0, 30.0)
    w = World(p, 1, duration=30.0)
    w.run(zero_commands)
    tr = w.trajectories()
    assert np.max(np.abs(tr.v[:, 0] - p.speed(tr.t))) < 1e-12
    assert np.max(np.abs(tr.x[:, 0] - tr.x[0, 0] - p.distance(tr.t))) < 1e-9


# -- scenarios -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"case": 3, "accel": 1.0, "range": 1.0}, "case"),
        ({"case": True, "accel": 1.0, "range": 1.0}, "case"),
        ({"case": 1, "accel": -1.0, "range": 1.0}, "accel"),
        ({"case": 2, "accel": 4.0, "range": 3.0}, "accel"),
        ({"case": 2, "accel": -40.0, "range": 3.0}, "accel"),
        ({"case": 1, "accel": 1.0, "range": 0.0}, "range"),
        ({"case": 1, "accel": 1.0, "range": 17.0}, "range"),
        ({"case": 1, "accel": 1.0, "range": 1.0, "n_followers": 0}, "n_followers"),
        ({"case": 1, "accel": 1.0, "range": 1.0, "n_followers": 9}, "n_followers"),
        ({"case": 1, "accel": 1.0, "range": 1.0, "seed": -1}, "seed"),
        ({"case": 1, "accel": 1.0, "range": 1.0, "duration": 5.0}, "duration"),
        ({"case": 1, "accel": math.nan, "range": 1.0}, "accel"),
    ],
)
def test_scenario_validation_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        Scenario(**kwargs)
    assert err.value.field == field


def test_paper_grid_scenarios_build() -> None:
    scenarios = paper_scenarios(duration=40.0, seeds=(0, 1))
    assert len(scenarios) == 36
    assert {(s.case, s.accel, s.range) for s in scenarios} == {
        (1, a, r) for a in (1.0, 2.0, 3.0) for r in (1.0, 2.0, 3.0)
    } | {(2, a, r) for a in (-4.0, -5.0, -6.0) for r in (3.0, 4.0, 5.0)}
    s = scenarios[0]
    assert s.name == "case1_a1_r1_seed0"
    assert dataclasses.replace(s, seed=5).seed == 5
    for sc in scenarios[::2]:
        assert World.from_scenario(sc).n_steps == 400


def test_import_stays_light() -> None:
    code = "import sys, hil_sim; bad = {'matplotlib', 'scipy'} & set(sys.modules); assert not bad, bad"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_simulated_human_is_an_ovm_whatever_the_controller_predicts_with():
    """A controller with another leader model (the shipped calibrated ou_fvdm) meets the same simulated human as
    the paper's: the stochastic OVM of eq. 11, Table 2's when the controller's model is not that OVM."""
    from hil_sim.world import simulated_human
    from sdhl_runtime.config import DriverModel, load_driver_params

    calibrated = load_driver_params("calibrated")
    assert calibrated.driver.model != "paper"
    assert simulated_human(calibrated) == DriverModel()
    ovm = SdhlConfig().with_driver(v0=21.0)
    assert simulated_human(ovm) == ovm.driver  # the paper's set-up: the controller's own OVM
    from hil_sim.profiles import Scenario
    from hil_sim.world import World

    world = World.from_scenario(Scenario(1, 2.0, 3.0, duration=15.0), config=calibrated)
    assert world.leader_model == DriverModel() and world.initial_leader_gap > 0
