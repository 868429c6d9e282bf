"""Fallbacks that are not felt (issue 12, item 4): the jerk limit on ACC and STOP commands from the last applied
command, the bumpless return to SDHL, ACC's spacing policy against the platoon's gap, the SIL metric.

Pure tests of :mod:`sdhl_runtime.fallback` (no solver); the node with a solver is in tests/test_node.py, the SIL
check against the fault campaign in tests/test_faults.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil_sim.metrics import fallback_max_jerk
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.fallback import (
    AccLaw,
    Applied,
    ControlledStop,
    FallbackShaper,
    JerkLimit,
    LeadAccelEstimate,
)

DT = 0.1
A_MIN, A_MAX = -5.0, 3.0
STEP = JerkLimit().jerk * DT  # 0.5 m/s^2 per step by default
TAU_A = 0.4


def shaper(jerk: float = 5.0, resolution: float = 0.0, acc: AccLaw | None = None) -> FallbackShaper:
    return FallbackShaper(acc or AccLaw(), ControlledStop(), JerkLimit(jerk), DT, A_MIN, A_MAX, resolution)


# --- the jerk limit ----------------------------------------------------------------------------------------

def test_the_default_jerk_limit_is_five():
    assert JerkLimit().jerk == 5.0


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, "5", True, None])
def test_a_jerk_limit_that_is_not_finite_and_positive_is_refused_naming_the_field(bad):
    with pytest.raises(ConfigError) as err:
        JerkLimit(bad)
    assert err.value.field == "jerk_limit.jerk"


def test_the_limit_moves_at_most_jerk_dt_and_keeps_the_bounds():
    lim = JerkLimit()
    assert lim.apply(-5.0, 0.0, DT, A_MIN, A_MAX) == pytest.approx(-0.5)
    assert lim.apply(3.0, 0.0, DT, A_MIN, A_MAX) == pytest.approx(0.5)
    assert lim.apply(0.2, 0.0, DT, A_MIN, A_MAX) == 0.2  # within reach: the target itself
    assert lim.apply(-5.0, -4.8, DT, A_MIN, A_MAX) == A_MIN
    assert lim.apply(3.0, 4.5, DT, A_MIN, A_MAX) == A_MAX  # only the bound forces a larger step
    assert JerkLimit(2.0).apply(-5.0, 0.0, DT, A_MIN, A_MAX) == pytest.approx(-0.2)


def test_on_the_bus_grid_the_sent_command_obeys_the_limit_too():
    # 3.36 m/s^3: 0.336 per step; rounding 0.336 to the 0.01 grid would give 0.34, one step too far
    lim = JerkLimit(3.36)
    assert lim.apply(3.0, 0.0, DT, A_MIN, A_MAX, 0.01) == pytest.approx(0.33)
    assert lim.apply(-5.0, 0.0, DT, A_MIN, A_MAX, 0.01) == pytest.approx(-0.33)
    # the start is the last command as the actuator received it (on the grid)
    assert lim.apply(3.0, 0.004, DT, A_MIN, A_MAX, 0.01) == pytest.approx(0.33)
    assert JerkLimit().apply(0.123, 0.0, DT, A_MIN, A_MAX, 0.01) == pytest.approx(0.12)


# --- the ACC law -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("v", [15.0, 17.0])
def test_entering_acc_from_steady_platoon_following_asks_for_no_braking(v):
    law = AccLaw()
    assert law.command(v, 15.0, 0.0, A_MIN, A_MAX) == 0.0
    # what the time-gap spacing applied at once commands: the phantom brake this policy removes
    assert law.command(v, 15.0, 0.0, A_MIN, A_MAX, reference_gap=law.spacing(v)) < -3.5


def test_the_spacing_is_the_platoons_gap_opened_by_a_time_gap_at_speed():
    law = AccLaw()
    assert law.spacing(0.0) == 15.0 and law.spacing(5.0) == 15.0
    assert law.spacing(17.0) == pytest.approx(5.0 + 1.8 * 17.0)
    assert AccLaw(min_spacing=20.0).spacing(5.0) == 20.0


def test_the_reference_opens_at_the_bounded_rate_and_never_beyond_the_spacing():
    law = AccLaw()
    ref = law.reference(None, 15.0, 15.0, DT)
    assert ref == 15.0
    for _ in range(50):
        new = law.reference(ref, 15.0, 15.0, DT)
        assert new - ref <= law.open_rate * DT + 1e-12
        ref = new
    assert ref == pytest.approx(20.0)
    assert law.reference(ref, 15.0, 3.0, DT) == 15.0  # the car slowed: the spacing, never below the platoon's gap
    assert law.reference(None, 80.0, 15.0, DT) == law.spacing(15.0)  # a larger gap is closed, not held


def test_acc_closes_a_large_gap_gently_and_brakes_when_the_predecessor_does():
    law = AccLaw()
    assert law.command(15.0, 80.0, 0.0, A_MIN, A_MAX) == law.max_gap_accel
    assert law.command(15.0, 15.0, -3.0, A_MIN, A_MAX) == pytest.approx(-3.0 * law.k_rate)
    assert law.command(15.0, 15.0, 0.0, A_MIN, A_MAX, lead_accel=-2.0) == pytest.approx(-2.0)
    assert law.command(15.0, 15.0, 0.0, A_MIN, A_MAX, lead_accel=+2.0) == 0.0  # never speeds up for it
    assert law.command(15.0, 15.0, -20.0, A_MIN, A_MAX) == A_MIN
    assert law.command(math.nan, 15.0, 0.0, A_MIN, A_MAX) == A_MIN


def test_acc_holds_the_brake_at_standstill_until_asked_to_move_off():
    law = AccLaw()
    assert law.command(0.0, 15.0, 0.0, A_MIN, A_MAX, reference_gap=15.0) == law.hold_accel
    assert law.command(0.0, 15.5, 0.0, A_MIN, A_MAX, reference_gap=15.0) == law.hold_accel  # no creeping
    assert law.command(0.0, 15.0, 1.0, A_MIN, A_MAX, reference_gap=15.0) == pytest.approx(0.7)  # it drives off
    assert law.command(0.1, 15.0, 0.0, A_MIN, A_MAX, reference_gap=15.0) == 0.0  # rolling: no hold


def closed_loop(acc: AccLaw, a_pred, v0: float = 15.0, gap0: float = 15.0, seconds: float = 60.0):
    """The ego in ACC behind a predecessor with acceleration ``a_pred(t)``; actuator lag, jerk limit, own-sensor
    lead estimate. Returns (commands, gaps, final reference)."""
    sh = shaper(acc=acc)
    lead = LeadAccelEstimate()
    v = vp = v0
    gap, a, u = gap0, 0.0, 0.0
    us, gaps = [], []
    for n in range(int(seconds / DT)):
        t = n * DT
        rr = vp - v
        lead.update(t, rr, a)
        u = sh.acc(u, v, gap, rr, lead.value)
        us.append(u)
        gaps.append(gap)
        a += DT / TAU_A * (u - a)
        if v <= 0.0 and a < 0.0:
            a = 0.0
        ap = a_pred(t) if vp > 0.0 else 0.0
        v, vp = max(v + a * DT, 0.0), max(vp + ap * DT, 0.0)
        gap += (vp - v) * DT
    return np.array(us), np.array(gaps), sh.acc_reference


def test_acc_from_platoon_following_opens_the_gap_without_a_felt_brake():
    us, gaps, ref = closed_loop(AccLaw(), lambda t: 0.0)
    assert us.min() > -0.35  # the opening costs about 0.25 m/s^2, not 3.9
    assert np.all(np.abs(np.diff(us)) <= STEP + 1e-12)
    assert ref == pytest.approx(AccLaw().spacing(15.0))
    assert gaps[-1] == pytest.approx(AccLaw().spacing(15.0), abs=1.0)


def test_acc_keeps_its_gap_behind_a_predecessor_braking_to_a_stop():
    def brake(t):
        return -3.0 if t >= 1.0 else 0.0

    us, gaps, _ = closed_loop(AccLaw(), brake, v0=16.0, seconds=20.0)
    assert gaps.min() > 12.0 and np.all(np.abs(np.diff(us)) <= STEP + 1e-12)
    # without the feedforward the soft CTG loop loses a_lead / k_gap (13 m) of gap: why it is there
    _, gaps_soft, _ = closed_loop(AccLaw(k_lead=0.0), brake, v0=16.0, seconds=20.0)
    assert gaps_soft.min() < 6.0


def test_lead_acceleration_from_own_sensors():
    est = LeadAccelEstimate()
    for n in range(30):  # ego at -1 m/s^2, range rate falling at 2 m/s^2: the predecessor brakes at -3
        est.update(n * DT, -2.0 * n * DT, -1.0)
    assert est.value == pytest.approx(-3.0, abs=1e-6)
    est.update(30 * DT + 0.5, -6.0, -1.0)  # a sample lost: start again
    assert est.value is None
    est.update(30 * DT + 0.6, -6.2, -1.0)
    assert est.value == pytest.approx(-3.0)


# --- the shaper: STOP and ACC from the last command, the return to SDHL -----------------------------------

def test_stop_ramps_to_its_deceleration_from_the_last_command():
    sh = shaper()
    seen, last = [], 0.0
    for _ in range(8):
        last = sh.stop(last, 15.0)
        seen.append(last)
    assert seen == pytest.approx([-0.5, -1.0, -1.5, -2.0, -2.5, -3.0, -3.0, -3.0])
    assert sh.applied is Applied.STOP


def test_return_to_sdhl_is_bumpless_then_the_smpc_command_goes_out_unchanged():
    sh = shaper()
    last = -3.0
    sh.stop(last, 15.0)
    seen = []
    for _ in range(10):
        last = sh.sdhl(last, 1.2)
        seen.append((round(last, 9), sh.applied))
        if sh.applied is Applied.SDHL:
            break
    ramp = [u for u, how in seen if how is Applied.RETURN]
    assert ramp == pytest.approx([-2.5, -2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.2])
    assert seen[-1] == (1.2, Applied.SDHL)  # reached: from here on the SMPC's command, unchanged
    assert sh.sdhl(1.2, -2.0) == -2.0 and sh.applied is Applied.SDHL  # a normal SDHL step is never limited


def test_normal_sdhl_is_never_rate_limited():
    sh = shaper()
    assert sh.sdhl(0.0, 3.0) == 3.0 and sh.sdhl(3.0, -5.0) == -5.0
    assert sh.applied is Applied.SDHL and not sh.applied.shaped


def test_entering_acc_starts_a_new_reference_from_the_gap():
    sh = shaper()
    sh.acc(0.0, 15.0, 15.0, 0.0)
    assert sh.acc_reference == 15.0
    sh.acc(0.0, 15.0, 15.0, 0.0)
    assert sh.acc_reference == pytest.approx(15.1)
    sh.sdhl(0.0, 0.0)
    assert sh.acc_reference is None
    sh.acc(0.0, 15.0, 14.0, 0.0)
    assert sh.acc_reference == 14.0


def test_the_plan_broadcast_during_a_return_is_the_ramp():
    sh = shaper()
    sh.stop(0.0, 15.0)
    u = sh.sdhl(-1.0, 2.0)
    assert sh.applied is Applied.RETURN
    assert sh.plan(u, (2.0, 2.0, 2.0, 2.0)) == pytest.approx((-0.5, 0.0, 0.5, 1.0))
    sh2 = shaper()
    assert sh2.plan(1.0, (2.0, 2.0)) == (2.0, 2.0)  # normal SDHL: the SMPC's plan as it is


@settings(max_examples=300, deadline=None)
@given(
    jerk=st.floats(0.5, 30.0),
    resolution=st.sampled_from([0.0, 0.01]),
    steps=st.lists(st.tuples(
        st.sampled_from(["acc", "stop", "sdhl"]),
        st.floats(A_MIN, A_MAX),  # the SMPC's command (inside the bounds: the node only passes a usable one)
        st.floats(0.0, 40.0),  # speed
        st.floats(0.0, 120.0),  # gap
        st.floats(-15.0, 15.0),  # range rate
        st.one_of(st.none(), st.floats(-10.0, 10.0)),  # the predecessor's estimated acceleration
        st.one_of(st.none(), st.floats(-8.0, 8.0)),  # something else set the last command (e.g. a safety layer)
    ), min_size=1, max_size=60),
)
def test_no_shaped_step_moves_further_than_the_limit_unless_a_bound_forces_it(jerk, resolution, steps):
    sh = shaper(jerk, resolution)
    step = jerk * DT
    out = 0.0
    for op, u, v, gap, rr, lead, override in steps:
        last = out if override is None else override
        before = sh.applied
        if op == "acc":
            out = sh.acc(last, v, gap, rr, lead)
        elif op == "stop":
            out = sh.stop(last, v)
        else:
            out = sh.sdhl(last, u)
        assert A_MIN <= out <= A_MAX
        if sh.applied.shaped:
            start = round(last / resolution) * resolution if resolution else last
            # the bounds are the only thing that may force a larger step (a start outside them)
            assert abs(out - min(max(start, A_MIN), A_MAX)) <= step + 1e-9
            if resolution:
                assert abs(out / resolution - round(out / resolution)) < 1e-6 or out in (A_MIN, A_MAX)
        else:
            assert op == "sdhl" and out == u  # SDHL unchanged...
            assert before in (Applied.SDHL, Applied.RETURN)  # ... only in normal operation or after a return
        if op == "sdhl" and before in (Applied.ACC, Applied.STOP):
            assert sh.applied is Applied.RETURN  # the first SDHL step after a fallback is always shaped


# --- the SIL metric ----------------------------------------------------------------------------------------

def test_fallback_max_jerk_counts_only_the_flagged_steps():
    u = [0.0, 3.0, 2.5, 2.0, 2.0, -5.0]
    flags = [False, False, True, True, False, False]
    assert fallback_max_jerk(u, flags, DT) == pytest.approx(5.0)
    assert fallback_max_jerk(u, [False] * 6, DT) == 0.0
    assert fallback_max_jerk(u, [True] + [False] * 5, DT) == 0.0  # step 0 has no previous command
    assert fallback_max_jerk(u, [False] * 5 + [True], DT) == pytest.approx(70.0)
    with pytest.raises(ConfigError):
        fallback_max_jerk(u, [True] * 5, DT)
