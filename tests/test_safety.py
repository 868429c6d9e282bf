"""The safety layer (issue 13) against an independent brute-force plant: its guarantee, its tightness, its comfort
regime, its bounds and its bad inputs.

The checker is a vectorised time-stepping simulation of the plant, sharing no code with ``sdhl_runtime.safety``:
1 ms steps while commands change (the dead time and the held period), 10 ms after; every step is the exact solution
of the first-order actuator lag for the constant command over it and of the predecessor's constant acceleration, a
stop inside a step is resolved at the step's mean deceleration, and a gap minimum between two samples is found on
the cubic Hermite interpolant of the sampled gaps and range rates. Its error is below 1e-5 m (checked against the
SIL's own vehicle model and a 1 ms run); the guarantee is asserted to 1e-4 m.

"Certified" below is the layer's own word (``decision.certified``): it says the command it returns is safe. From
every such state the follower is simulated holding the previous command for the dead time (any latency from 0 to
the layer's bound), the returned command for one period, then its emergency command, against adversarial
predecessors: b_max at once, delayed full braking, piecewise sequences, accelerating first, a soft stop.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil_sim.vehicles import advance_constant_accel, advance_lag
from sdhl_runtime.config import SdhlConfig
from sdhl_runtime.errors import ConfigError
from sdhl_runtime.safety import Reason, SafetyLayer, SafetyParams, main, report

ROOT = Path(__file__).resolve().parents[1]
P = SafetyParams.from_config()
LAYER = SafetyLayer(P)
# the certificate alone, without the match rule: it rides the certified bound (the tests of the bound use it)
BOUND = SafetyLayer(SafetyParams.from_config(match=False))
TOL = 1e-4  # m: the guarantee is checked to the brute-force simulation's accuracy (its own error is < 1e-5 m)
PROPERTY = settings(deadline=None, print_blob=True, suppress_health_check=[HealthCheck.too_slow])


# -- the independent plant ----------------------------------------------------------------------------------------


def _time_grid(t_fine: float, t_max: float, h_fine: float = 1e-3, h_coarse: float = 1e-2) -> tuple[np.ndarray, ...]:
    nf = int(math.ceil(t_fine / h_fine - 1e-9))
    nc = int(math.ceil((t_max - nf * h_fine) / h_coarse))
    steps = np.concatenate([np.full(nf, h_fine), np.full(nc, h_coarse)])
    return np.concatenate([[0.0], np.cumsum(steps)[:-1]]), steps


def simulate_min_gap(gap, v, a, v_pred, u_dead, u, t_dead, a_resp, pred_t, pred_a, *, tau=P.tau_a, hold=P.dt,
                     t_max=40.0) -> np.ndarray:
    """Smallest gap over all time of each element (arrays of shape (N,), scalars broadcast).

    Follower: command ``u_dead`` on [0, t_dead), ``u`` on [t_dead, t_dead + hold), ``a_resp`` after; first-order lag
    ``tau``; speed never below 0 (at rest it stays until its actuator pushes forward). Predecessor: acceleration
    ``pred_a[:, j]`` from ``pred_t[:, j]`` (``pred_t[:, 0] = 0``), never reversing.
    All switch times must lie on the 1 ms grid before the end of the fine phase or on the 10 ms grid after it.
    """
    n = np.broadcast(gap, v, a, v_pred).shape[0]
    if not np.all(np.asarray(a_resp) < 0):
        raise ValueError("the follower's response must brake")

    def bc(x):
        return np.broadcast_to(np.asarray(x, float), (n,)).copy()

    g, vf, af, vp = bc(gap), bc(v), bc(a), bc(v_pred)
    ud, uu, ar = bc(u_dead), bc(u), bc(a_resp)
    td = bc(t_dead) - 1e-9
    th = td + hold
    pred_t = np.asarray(pred_t, float).reshape(n, -1)
    pa = np.asarray(pred_a, float).reshape(n, -1).copy()
    k_last = pa.shape[1] - 1
    ps = np.concatenate([pred_t - 1e-9, np.full((n, 1), np.inf)], axis=1)
    seg = np.zeros(n, dtype=np.int64)
    mg = g.copy()
    out = np.full(n, np.nan)
    idx = np.arange(n)
    # the fine phase covers the command changes and ends on the 10 ms grid
    t_fine = math.ceil((float(np.max(th, initial=0.0)) + 0.005) / 0.01) * 0.01
    times, steps = _time_grid(t_fine, t_max)
    lag = {}
    for k in range(times.shape[0]):
        t, h = times[k], steps[k]
        if k % 32 == 0:
            # once the follower stands with its brakes on and only braking commands to come, it never moves again,
            # and the predecessor never reverses: the gap cannot shrink any more
            done = (vf <= 0) & (af <= 0) & (t >= th)
            if done.any():
                out[idx[done]] = mg[done]
                keep = ~done
                if not keep.any():
                    return out
                idx, g, vf, af, vp, ud, uu, ar, td, th, ps, pa, seg, mg = (
                    x[keep] for x in (idx, g, vf, af, vp, ud, uu, ar, td, th, ps, pa, seg, mg))
        if h not in lag:
            e = math.exp(-h / tau)
            lag[h] = (e, tau * (1 - e), tau * (h - tau * (1 - e)))
        e, cv, cx = lag[h]
        c = np.where(t < td, ud, np.where(t < th, uu, ar))
        if k_last:
            rows = np.arange(seg.shape[0])
            seg += t >= ps[rows, seg + 1]
            ap = pa[rows, seg]
        else:
            ap = pa[:, 0]
        r0 = vp - vf
        # follower: exact lag over the step
        d = af - c
        v1 = vf + c * h + d * cv
        dx = vf * h + 0.5 * c * h * h + d * cx
        rest = (vf <= 0) & (af <= 0)
        stop = v1 < 0
        dx = np.where(rest, 0.0, np.where(stop, vf * vf * h / np.maximum(2 * (vf - v1), 1e-300), dx))
        vf = np.where(rest | stop, 0.0, v1)
        af = c + d * e
        # predecessor: exact constant acceleration, stops at v = 0
        vp1 = vp + ap * h
        still = (vp <= 0) & (ap <= 0)
        pst = vp1 < 0
        dxp = np.where(still, 0.0, np.where(pst, vp * vp / np.maximum(-2 * ap, 1e-300), (vp + 0.5 * ap * h) * h))
        vp = np.where(still | pst, 0.0, vp1)
        g0 = g
        g = g + dxp - dx
        np.minimum(mg, g, out=mg)
        dip = (r0 < 0) & (vp - vf > 0)
        if dip.any():
            mg[dip] = np.minimum(mg[dip], _hermite_min(g0[dip], g[dip], r0[dip] * h, (vp - vf)[dip] * h))
    raise RuntimeError("simulation did not settle within t_max")


def _hermite_min(g0, g1, r0, r1):
    """Minimum on [0, 1] of the cubic with values g0, g1 and slopes r0, r1 (per unit step) at the ends."""
    c2 = 3 * (g1 - g0) - 2 * r0 - r1
    c3 = 2 * (g0 - g1) + r0 + r1
    qa, qb = 3 * c3, 2 * c2
    best = np.minimum(g0, g1)
    sq = np.sqrt(np.maximum(qb * qb - 4 * qa * r0, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        lin = -r0 / qb
        for s in (np.where(np.abs(qa) > 1e-14, (-qb + sq) / (2 * qa), lin),
                  np.where(np.abs(qa) > 1e-14, (-qb - sq) / (2 * qa), lin)):
            s = np.clip(np.nan_to_num(s, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 1.0)
            best = np.minimum(best, g0 + r0 * s + c2 * s * s + c3 * s ** 3)
    return best


def test_brute_force_plant_matches_the_sil_vehicle_model():
    """The checker's follower agrees with hil_sim.vehicles (a separate implementation) to 1e-5 m, stops included."""
    cases = [(25.0, 0.0, 1.0, -4.0), (3.0, 1.0, 2.0, -9.0), (0.5, -3.0, 3.0, -9.0), (0.0, -2.0, 2.5, -9.0),
             (12.0, 2.0, -9.0, -6.0), (0.0, 0.0, 0.0, -9.0), (40.0, 3.0, 3.0, -9.0)]
    for v0, a0, u, a_resp in cases:
        x, v, a = 0.0, v0, a0
        for k in range(20000):
            c = 0.5 if k < 20 else (u if k < 120 else a_resp)
            x, v, a = advance_lag(x, v, a, c, 1e-3, P.tau_a)
        # a predecessor 1 km ahead standing still: the smallest gap is 1000 - the follower's whole travel
        mg = simulate_min_gap(np.array([1000.0]), v0, a0, 0.0, 0.5, u, 0.02, a_resp, [[0.0]], [[-1.0]])
        assert mg[0] == pytest.approx(1000.0 - x, abs=1e-5), (v0, a0, u, a_resp)


def test_brute_force_plant_sees_a_gap_minimum_between_samples():
    """A follower braking behind a cruising predecessor: the gap's interior minimum (closed form) is found."""
    # follower 20 m/s at -3 m/s^2 held (actuator already there), predecessor 15 m/s then braking late and softly
    v, vp, g, b = 20.0, 15.0, 10.0, 3.0
    t_star = (v - vp) / b
    expected = g - (v - vp) * t_star + 0.5 * b * t_star ** 2
    mg = simulate_min_gap(np.array([g]), v, -b, vp, -b, -b, 0.0, -b, [[0.0, 3.0]], [[0.0, -0.5]])
    assert mg[0] == pytest.approx(expected, abs=1e-6)


# -- decisions over a set of states -------------------------------------------------------------------------------


def decide(layer, states, u_desired=None, plant=P):
    """Call ``layer.filter`` on each state: dict of arrays (u, certified, reason value, u_dead, b), where u_dead and
    b are what the plant ``plant`` (true parameters) then does: the previous command, the worst-case braking."""
    n = len(states["gap"])
    u = np.empty(n)
    cert = np.zeros(n, bool)
    reason = np.empty(n, dtype="<U16")
    u_des = np.full(n, plant.a_max) if u_desired is None else np.broadcast_to(u_desired, (n,))
    cols = [states[k].tolist() for k in ("gap", "v", "a", "v_pred", "a_pred", "u_prev")]
    for i, (g, v, a, vp, ap, up) in enumerate(zip(*cols)):
        d = layer.filter(float(u_des[i]), g, v, a, vp, ap, None if math.isnan(up) else up)
        u[i], cert[i], reason[i] = d.u, d.certified, d.reason.value
    u_dead = np.where(np.isnan(states["u_prev"]), plant.a_max, states["u_prev"])
    b = np.maximum(plant.b_max, -np.nan_to_num(states["a_pred"], nan=0.0))
    return {"u": u, "certified": cert, "reason": reason, "u_dead": u_dead, "b": b}


def grid(gaps, speeds, pred_speeds, accels, pred_accels, u_prev="a"):
    G, V, VP, A, AP = np.meshgrid(gaps, speeds, pred_speeds, accels, pred_accels, indexing="ij")
    s = {"gap": G.ravel(), "v": V.ravel(), "v_pred": VP.ravel(), "a": A.ravel(), "a_pred": AP.ravel()}
    s["u_prev"] = s["a"].copy() if u_prev == "a" else np.full(s["gap"].shape, u_prev, dtype=float)
    return s


def schedules(b, a_pred):
    """Adversarial predecessor sequences within the worst-case deceleration b (per element): name -> (t, a)."""
    n = b.shape[0]
    a_now = np.clip(np.nan_to_num(a_pred, nan=0.0), -b, 3.0)

    def seq(times, accels):
        return (np.tile(np.asarray(times, float), (n, 1)),
                np.column_stack([np.broadcast_to(np.asarray(x, float), (n,)) for x in accels]))

    return {
        "b_max at once": seq([0.0], [-b]),
        "current accel, full braking after 0.05 s": seq([0.0, 0.05], [a_now, -b]),
        "cruise, full braking after 0.12 s": seq([0.0, 0.12], [0.0, -b]),
        "cruise, full braking after 1 s": seq([0.0, 1.0], [0.0, -b]),
        "half braking 0.3 s, then full": seq([0.0, 0.3], [-b / 2, -b]),
        "full 0.2 s, release 0.3 s, full": seq([0.0, 0.2, 0.5], [-b, 0.0, -b]),
        "accelerate 0.5 s, then full": seq([0.0, 0.5], [2.0, -b]),
        "soft full stop": seq([0.0], [-b / 3]),
    }


def worst_gaps(states, dec, latency, names=None, plant=P):
    """Smallest simulated gap of each certified state under each schedule; dict name -> array (nan: not certified)."""
    ok = dec["certified"]
    sub = {k: v[ok] for k, v in states.items()}
    b = dec["b"][ok]
    result = {}
    for name, (t, acc) in schedules(b, sub["a_pred"]).items():
        if names is not None and name not in names:
            continue
        mg = np.full(ok.shape, np.nan)
        if ok.any():
            mg[ok] = simulate_min_gap(sub["gap"], sub["v"], sub["a"], sub["v_pred"], dec["u_dead"][ok], dec["u"][ok],
                                      latency, plant.a_emergency, t, acc, tau=plant.tau_a, hold=plant.dt)
        result[name] = mg
    return result


DENSE = dict(
    gaps=[0.5, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 14.0, 15.0, 16.0, 18.0, 20.0, 23.0, 26.0, 30.0,
          35.0, 40.0, 50.0, 65.0],
    speeds=[0.0, 1.0, 2.5, 5.0, 7.5, 10.0, 12.5, 15.0, 17.5, 20.0, 22.5, 25.0, 27.5, 30.0, 32.5, 35.0, 37.5, 40.0],
    pred_speeds=[0.0, 1.0, 2.5, 5.0, 7.5, 10.0, 12.5, 15.0, 17.5, 20.0, 22.5, 25.0, 27.5, 30.0, 32.5, 35.0, 37.5,
                 40.0],
    accels=[-9.0, -5.0, -2.0, 0.0, 1.5, 3.0],
    pred_accels=[-10.0, -3.0, 0.0, 2.0],
)


@pytest.fixture(scope="module")
def dense():
    states = grid(**DENSE)
    return states, decide(LAYER, states)


def test_dense_grid_worst_case_braking_never_undercuts_d0(dense):
    """Exhaustive: every certified state of the dense grid (178 848 states, the largest command requested), with the
    predecessor braking at b_max at once, at the layer's latency bound and at zero latency: gap >= d0."""
    states, dec = dense
    n = dec["u"].shape[0]
    assert n == 178_848
    cert = dec["certified"]
    assert 0.3 * n < cert.sum() < 0.95 * n  # the grid spans safe and unsafe states
    for latency in (P.latency, 0.0):
        mg = worst_gaps(states, dec, latency, names={"b_max at once"})["b_max at once"]
        worst = np.nanargmin(mg)
        assert np.nanmin(mg) >= P.d0 - TOL, {k: v[worst] for k, v in states.items()} | {"u": dec["u"][worst]}


def test_dense_grid_is_tight(dense):
    """Where the layer lowers the command below the comfort one (EMERGENCY), the worst case reaches d0 within 5 mm:
    the layer brakes no more than the guarantee needs (its criterion is exact for equal braking capacities)."""
    states, dec = dense
    emergency = (dec["reason"] == Reason.EMERGENCY.value) & (dec["u"] <= dec["u_dead"]) & (dec["u"] > P.a_emergency)
    assert emergency.sum() > 1000
    sub = {k: v[emergency] for k, v in states.items()}
    mg = simulate_min_gap(sub["gap"], sub["v"], sub["a"], sub["v_pred"], dec["u_dead"][emergency],
                          dec["u"][emergency], P.latency, P.a_emergency, np.zeros((emergency.sum(), 1)),
                          -dec["b"][emergency][:, None])
    assert mg.min() >= P.d0 - TOL
    assert mg.max() <= P.d0 + 5e-3


def test_adversarial_sequences_never_undercut_d0_and_b_max_at_once_is_the_worst():
    """Every second point of the dense grid against all adversarial sequences: gap >= d0, and no sequence brings
    the gap lower than braking at b_max at once (the argument of docs/safety.md, checked by brute force)."""
    half = {k: v[::2] for k, v in DENSE.items()}
    states = grid(**half)
    dec = decide(LAYER, states)
    for latency in (P.latency, 0.0):
        gaps = worst_gaps(states, dec, latency)
        worst_case = gaps["b_max at once"]
        for name, mg in gaps.items():
            assert np.nanmin(mg) >= P.d0 - TOL, (name, latency)
            assert np.nanmin(mg - worst_case) >= -TOL, (name, latency)


@pytest.mark.parametrize("broken, what", [
    (dict(tau_a=1e-3), "actuator lag ignored"),
    (dict(latency=0.0), "latency ignored"),
    (dict(dt=1e-3), "one-period hold ignored"),
    (dict(b_max=7.0), "b_max under-estimated"),
])
def test_a_broken_layer_fails_the_checks(broken, what):
    """The checks can fail: a layer whose model omits one effect certifies commands the plant shows unsafe."""
    kw = {k: v for k, v in broken.items() if k in ("tau_a", "latency", "dt", "b_max")}
    if "dt" in kw:
        kw["rate"] = 1.0  # with a 1 ms "period" the comfort regime is meaningless; only the emergency layer counts
    layer = SafetyLayer(SafetyParams.from_config(**kw))
    states = grid(gaps=[3.0, 5.0, 8.0, 12.0, 15.0, 20.0, 30.0], speeds=[2.5, 10.0, 20.0, 30.0, 40.0],
                  pred_speeds=[0.0, 10.0, 20.0, 30.0], accels=[-2.0, 0.0, 2.0], pred_accels=[0.0])
    dec = decide(layer, states)  # u_dead and b from the true plant P
    mg = worst_gaps(states, dec, P.latency, names={"b_max at once"})["b_max at once"]
    assert np.nanmin(mg) < P.d0 - 0.01, what


@pytest.mark.parametrize("overrides", [
    dict(b_max=6.0),  # the follower brakes harder than the worst-case predecessor (its surplus is not credited)
    dict(a_emergency=-7.0, a_min=-4.0),  # the predecessor brakes harder than the follower can
    dict(latency=0.05, tau_a=0.2),
    dict(tau_a=0.8, d0=4.0, margin=0.0),
    dict(sensor_step=0.01),  # the node's quantisation cushion: it only lowers commands, the guarantee is unchanged
], ids=["b6", "ae7", "lat50-tau02", "tau08-d04", "q001"])
def test_other_parameters_keep_the_guarantee(overrides):
    """The argument does not rest on the defaults: a coarser grid, every adversarial sequence, both latency ends."""
    p = SafetyParams.from_config(**overrides)
    layer = SafetyLayer(p)
    states = grid(gaps=[2.5, 4.0, 6.0, 9.0, 13.0, 18.0, 25.0, 35.0, 50.0],
                  speeds=[0.0, 1.0, 5.0, 12.0, 20.0, 28.0, 36.0],
                  pred_speeds=[0.0, 3.0, 10.0, 20.0, 30.0, 38.0],
                  accels=[-9.0, -3.0, 0.0, 2.0], pred_accels=[-10.0, 0.0])
    dec = decide(layer, states, plant=p)
    assert 0.2 < dec["certified"].mean() < 0.95
    for latency in (p.latency, 0.0):
        for name, mg in worst_gaps(states, dec, latency, plant=p).items():
            assert np.nanmin(mg) >= p.d0 - TOL, (overrides, name, latency)


# -- hypothesis: random states, random sequences, random latencies ------------------------------------------------


@st.composite
def case(draw):
    gap = draw(st.floats(0.0, 80.0))
    v = draw(st.floats(0.0, 45.0))
    v_pred = draw(st.floats(0.0, 45.0))
    a = draw(st.floats(P.a_emergency, P.a_max))
    a_pred = draw(st.one_of(st.just(math.nan), st.floats(-12.0, 4.0)))
    u_des = draw(st.floats(-12.0, 6.0))
    u_prev = draw(st.one_of(st.none(), st.floats(P.a_emergency, P.a_max)))
    age = draw(st.sampled_from([0.0, 0.005, 0.02, 0.05]))
    v_pred_age = draw(st.sampled_from([0.0, 0.1, 0.3]))
    slowed = draw(st.floats(0.0, 1.0))  # share of b * v_pred_age the predecessor lost since its speed was sent
    latency = draw(st.sampled_from([0.0, 0.005, 0.01, P.latency]))
    n_seg = draw(st.integers(0, 3))
    segs = [(draw(st.integers(1, 150)) * 0.01, draw(st.floats(-1.0, 0.3))) for _ in range(n_seg)]
    final = draw(st.floats(0.1, 1.0))
    return dict(gap=gap, v=v, v_pred=v_pred, a=a, a_pred=a_pred, u_des=u_des, u_prev=u_prev, age=age,
                v_pred_age=v_pred_age, slowed=slowed, latency=latency, segs=segs, final=final)


@PROPERTY
@given(st.lists(case(), min_size=1, max_size=24))
def test_property_certified_commands_are_safe_against_any_braking_within_b_max(cases):
    """Random states, candidates, previous commands, input ages, latencies up to the bound, and random predecessor
    sequences (piecewise, with accelerations up to 0.3 b and decelerations up to b, ending in a stop); plus b at
    once for each. From every certified state: gap >= d0."""
    rows = []
    for c in cases:
        d = LAYER.filter(c["u_des"], c["gap"], c["v"], c["a"], c["v_pred"], c["a_pred"], c["u_prev"], c["age"],
                         c["v_pred_age"])
        assert P.a_emergency <= d.u <= P.a_max
        if not d.certified:
            continue
        b = max(P.b_max, -c["a_pred"]) if math.isfinite(c["a_pred"]) else P.b_max
        vp = max(0.0, c["v_pred"] - c["slowed"] * b * c["v_pred_age"])
        u_dead = P.a_max if c["u_prev"] is None else c["u_prev"]
        t, accs = [0.0], []
        for dur, share in c["segs"]:
            accs.append(share * b)
            t.append(round(t[-1] + dur, 2))
        accs.append(-c["final"] * b)
        for tt, aa in ((t, accs), ([0.0], [-b])):
            rows.append((c["gap"], c["v"], c["a"], vp, u_dead, d.u, c["latency"] + c["age"], tt, aa))
    if not rows:
        return
    k = max(len(r[7]) for r in rows)
    pt = np.array([r[7] + [r[7][-1] + 1.0 + i for i in range(k - len(r[7]))] for r in rows])
    pa = np.array([r[8] + [r[8][-1]] * (k - len(r[8])) for r in rows])
    cols = [np.array([r[i] for r in rows]) for i in range(7)]
    mg = simulate_min_gap(*cols[:6], cols[6], P.a_emergency, pt, pa)
    assert mg.min() >= P.d0 - TOL, rows[int(np.argmin(mg))]


@PROPERTY
@given(st.lists(case(), min_size=1, max_size=40))
def test_property_the_layer_only_lowers_commands_and_returns_the_largest_certified(cases):
    """A candidate in the comfort bounds is never raised; an EMERGENCY command is the largest certified one (to
    the layer's resolution); a certified command fed back in is accepted unchanged (idempotence)."""
    for c in cases:
        args = (c["gap"], c["v"], c["a"], c["v_pred"], c["a_pred"], c["u_prev"])
        d = LAYER.filter(c["u_des"], *args)
        if P.a_min <= c["u_des"] <= P.a_max:
            assert d.u <= c["u_des"]
            assert d.intervened == (d.u != c["u_des"])
        if d.reason is Reason.EMERGENCY and d.u > P.a_emergency:
            b = max(P.b_max, -c["a_pred"]) if math.isfinite(c["a_pred"]) else P.b_max
            s_next = LAYER.slack(d.u + 2 * P.u_tol, *args[:4], u_prev=c["u_prev"], b=b)
            assert s_next < 0.0 or d.slack <= 1e-3
        if d.certified and d.u >= P.a_min:
            again = LAYER.filter(d.u, *args)
            assert again.u == d.u and not again.intervened, (c, d, again)


_ANY = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.none(), st.text(max_size=3), st.booleans(),
                 st.integers(-10**30, 10**30))


@PROPERTY
@given(st.lists(st.tuples(*[_ANY] * 9), min_size=1, max_size=50))
def test_property_any_input_gives_a_bounded_command_and_never_raises(rows):
    for row in rows:
        d = LAYER.filter(*row)
        assert isinstance(d.u, float) and P.a_emergency <= d.u <= P.a_max, (row, d)
        assert isinstance(d.reason, Reason)
        if d.reason is Reason.INVALID_INPUT:
            assert d.u == P.a_emergency and not d.certified and d.bad_input


# -- named cases ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, field", [
    (dict(gap=math.nan), "gap"), (dict(gap=-0.1), "gap"), (dict(gap=math.inf), "gap"), (dict(v=math.nan), "v"),
    (dict(v=math.inf), "v"), (dict(v_pred=math.nan), "v_pred"), (dict(age=-1.0), "age"),
    (dict(v_pred_age=math.nan), "v_pred_age"), (dict(gap="15"), ""), (dict(gap=None), "gap"),
])
def test_bad_inputs_brake_at_the_emergency_capacity(kwargs, field):
    base = dict(u_desired=1.0, gap=30.0, v=20.0, a=0.0, v_pred=20.0, a_pred=0.0, u_prev=0.0)
    d = LAYER.filter(**(base | kwargs))
    if not field:  # a numeric string is a number
        assert d.reason is Reason.NONE
        return
    assert (d.u, d.reason, d.certified, d.bad_input) == (P.a_emergency, Reason.INVALID_INPUT, False, field)
    assert math.isnan(d.slack)


def test_substituted_inputs_are_conservative_and_named():
    for gap in (15.5, 16.0, 17.0, 20.0):
        base = dict(u_desired=1.0, gap=gap, v=25.0, a=0.0, v_pred=25.0, a_pred=0.0, u_prev=0.0)
        ref = LAYER.filter(**base)
        for kw, field in ((dict(a=math.nan), "a"), (dict(u_prev=math.nan), "u_prev"), (dict(u_prev=None), "")):
            d = LAYER.filter(**(base | kw))
            assert d.bad_input == field
            assert d.u <= ref.u  # a_max in place of the unknown: never a larger command
    d = LAYER.filter(**(base | dict(u_desired=math.nan)))
    assert (d.u, d.reason, d.bad_input) == (P.a_min, Reason.BOUNDS, "u_desired")
    d = LAYER.filter(**(base | dict(u_desired=7.0, gap=60.0)))
    assert (d.u, d.reason) == (P.a_max, Reason.BOUNDS)
    # a negative speed reading is a car at rest; a negative predecessor speed too (nobody reverses)
    assert LAYER.filter(0.0, 10.0, -0.3, 0.0, 0.0).u == LAYER.filter(0.0, 10.0, 0.0, 0.0, 0.0).u
    assert LAYER.filter(0.0, 10.0, 5.0, 0.0, -1.0).u == LAYER.filter(0.0, 10.0, 5.0, 0.0, 0.0).u


def test_unsafe_state_gets_the_emergency_capacity_and_says_so():
    d = LAYER.filter(0.0, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0)  # at rest, already closer than d0
    assert (d.u, d.reason, d.certified) == (P.a_emergency, Reason.UNSAFE, False)
    d = LAYER.filter(0.0, 10.0, 30.0, 0.0, 10.0, 0.0, 0.0)  # far too fast behind a slow car
    assert (d.u, d.reason, d.certified) == (P.a_emergency, Reason.UNSAFE, False) and d.slack < 0


def test_reported_predecessor_braking_beyond_b_max_is_taken_as_the_worst_case():
    """V2V says the predecessor brakes at 12 m/s^2 (beyond b_max): the layer takes 12 as the worst case."""
    args = (22.0, 25.0, 0.0, 25.0)
    within = BOUND.filter(0.0, *args, a_pred=-9.0, u_prev=0.0)
    beyond = BOUND.filter(0.0, *args, a_pred=-12.0, u_prev=0.0)
    assert within.u == 0.0 and beyond.certified and beyond.u < within.u
    mg = simulate_min_gap(np.array([22.0, 22.0]), 25.0, 0.0, 25.0, 0.0, np.array([within.u, beyond.u]), P.latency,
                          P.a_emergency, [[0.0], [0.0]], [[-12.0], [-12.0]])
    assert mg[0] < P.d0 <= mg[1] + TOL


# -- steady following, the critical speed, the comfort opening -------------------------------------------------


def test_no_intervention_in_steady_following_wherever_the_layer_deems_the_gap_safe():
    """Steady following (v_pred = v, a = a_pred = u_prev = 0, candidate 0 or any braking in the comfort bounds) at
    the desired gap and others, 0-45 m/s in 0.05 m/s steps: untouched wherever the gap is at least the layer's own
    steady requirement (required_gap), opened within the comfort bounds just below it, emergency only below the
    certified minimum (safe_gap), where the opening command may still suffice."""
    speeds = np.round(np.arange(0.0, 45.0 + 1e-9, 0.05), 2)
    seen = set()
    for gap in (P.d0 + 1.5, 10.0, SdhlConfig().vehicle.desired_gap, 20.0, 30.0):
        for v in speeds:
            d = LAYER.filter(0.0, gap, v, 0.0, v, 0.0, 0.0)
            if gap >= LAYER.required_gap(v):
                assert not d.intervened and d.reason is Reason.NONE, (gap, v, d)
                for u in (-0.3, -2.0, P.a_min):
                    assert LAYER.filter(u, gap, v, 0.0, v, 0.0, 0.0).u == u
            elif gap >= LAYER.safe_gap(v):
                assert d.reason is Reason.OPENING and P.a_min <= d.u < 0.0, (gap, v, d)
            else:
                assert d.intervened and d.u < 0.0, (gap, v, d)
            seen.add(d.reason)
    assert {Reason.NONE, Reason.OPENING, Reason.EMERGENCY} <= seen


def test_critical_speed_of_the_desired_gap():
    """A steady 15 m is certified up to about 26.4 m/s (95 km/h) with the defaults; the comfort regime starts
    opening it about 2 m/s earlier (the 1 m margin over a slope of about 0.52 m per m/s)."""
    gap = SdhlConfig().vehicle.desired_gap
    v_crit, v_open = LAYER.critical_speed(gap), LAYER.opening_speed(gap)
    assert 26.0 < v_crit < 27.0 and 24.0 < v_open < v_crit - 1.5
    assert LAYER.safe_gap(v_crit) == pytest.approx(gap, abs=1e-6)
    # the closed form it must reproduce at speed: d0 + v (tau + dt + latency) - b tau^2 / 2 (the lag acts as a delay
    # of tau once its transient has passed; the end term is the transient's credit)
    for v in (20.0, 30.0, 40.0):
        approx = P.d0 + v * (P.tau_a + P.dt + P.latency) - P.b_max * P.tau_a ** 2 / 2
        assert LAYER.safe_gap(v) == pytest.approx(approx, abs=5e-3)
    # without latency the figure is 27.4 m/s, the "roughly 28"
    assert SafetyLayer(SafetyParams.from_config(latency=0.0)).critical_speed(gap) == pytest.approx(27.44, abs=0.01)


def test_docs_quote_the_computed_critical_speed():
    text = (ROOT / "docs" / "safety.md").read_text()
    r = report()
    assert f"{r['critical_speed']:.2f} m/s" in text
    assert f"{r['opening_speed']:.2f} m/s" in text


def _closed_loop(layer, pred_accel, t_end, v0, gap0, latency=P.latency):
    """A follower with a plain gap controller (wants 15 m), through the layer, on the SIL's exact vehicle model,
    the command acting after ``latency``; returns rows (t, gap, v, v_pred, u_nominal, u, reason)."""
    dt = P.dt
    xp, vp = gap0, v0
    x, v, a = 0.0, v0, 0.0
    u_prev, rows = 0.0, []
    for n in range(int(round(t_end / dt))):
        t = n * dt
        ap = pred_accel(t, vp)
        g = xp - x
        u_nom = min(max(0.45 * (g - 15.0) + 1.0 * (vp - v) + 0.5 * ap, P.a_min), P.a_max)
        d = layer.filter(u_nom, g, v, a, vp, ap, u_prev)
        rows.append((t, g, v, vp, u_nom, d.u, d.reason))
        for c, h in ((u_prev, latency), (d.u, dt - latency)):
            for _ in range(10):  # 10 sub-steps, so that the gap is sampled finely
                x, v, a = advance_lag(x, v, a, c, h / 10, P.tau_a)
                xp, vp, _ = advance_constant_accel(xp, vp, ap, h / 10)
                assert xp - x >= P.d0 - TOL, (t, xp - x)
        u_prev = d.u
    return rows


def test_the_gap_opens_smoothly_within_the_comfort_bounds_long_before_an_emergency():
    """Predecessor speeding up from 20 to 32 m/s at 0.5 m/s^2, a follower that wants 15 m: the layer starts opening
    at the opening speed (about 24.5 m/s, 2 m/s before 15 m stops being certified), never brakes beyond the comfort
    bounds, never needs the emergency layer, keeps the command rate below 3 m/s^3, and settles at the required gap.
    Then the predecessor brakes at b_max to a stop: the gap stays >= d0 (sampled every 1-10 ms), no step is
    ever uncertified."""
    def pred(t, vp):
        if t < 60.0:
            return 0.5 if vp < 32.0 else 0.0
        return -P.b_max

    rows = _closed_loop(LAYER, pred, 70.0, 20.0, 15.0)
    cruise = [r for r in rows if r[0] < 60.0]
    assert all(P.a_min <= r[5] <= P.a_max for r in cruise)
    assert not any(r[6] in (Reason.EMERGENCY, Reason.UNSAFE) for r in cruise)
    assert not any(r[6] is Reason.UNSAFE for r in rows)
    first_open = next(r for r in cruise if r[6] is Reason.OPENING)
    assert LAYER.opening_speed(15.0) - 0.5 < first_open[2] < LAYER.critical_speed(15.0) - 1.0
    assert max(abs(b[5] - a[5]) for a, b in zip(cruise, cruise[1:])) <= 0.3  # m/s^2 per 0.1 s step
    assert cruise[-1][1] == pytest.approx(LAYER.required_gap(32.0), abs=0.05)
    assert rows[-1][1] >= P.d0 - TOL and rows[-1][2] == 0.0


def test_with_the_margin_a_comfort_stop_at_speed_stays_comfortable_without_it_the_follower_brakes_hard():
    """After the ramp to 32 m/s, the predecessor brakes at the comfort bound (-5 m/s^2) to a stop. With the opening
    regime the follower answers within the comfort bounds and never needs the emergency layer; with the regime
    made inert (zero margin, rates 1: it only keeps the one-step prediction certified) it sits on the certified
    bound and has to brake far beyond the comfort bound when the predecessor brakes."""
    def pred(t, vp):
        if t < 40.0:
            return 0.5 if vp < 32.0 else 0.0
        return P.a_min

    rows = _closed_loop(LAYER, pred, 55.0, 20.0, 15.0)
    assert min(r[5] for r in rows) >= P.a_min
    assert not any(r[6] in (Reason.EMERGENCY, Reason.UNSAFE) for r in rows)
    inert = SafetyLayer(SafetyParams.from_config(margin=0.0, rate=1.0, recovery_rate=1.0))
    rows = _closed_loop(inert, pred, 55.0, 20.0, 15.0)
    assert min(r[5] for r in rows) < P.a_min - 2.0
    assert any(r[6] is Reason.EMERGENCY for r in rows)


# -- parameters, runtime constraints, the entry point ---------------------------------------------------------------


def test_params_come_from_the_config_and_are_validated():
    cfg = SdhlConfig()
    p = SafetyParams.from_config(cfg)
    v = cfg.vehicle
    assert (p.dt, p.tau_a, p.a_min, p.a_max) == (v.dt, v.tau_a, v.a_min, v.a_max)
    assert (p.b_max, p.d0, p.a_emergency) == (9.0, 2.0, -9.0)
    for bad, field in ((dict(b_max=0.0), "safety.b_max"), (dict(d0=-1.0), "safety.d0"),
                       (dict(a_emergency=-4.0), "safety.a_emergency"), (dict(latency=math.nan), "safety.latency"),
                       (dict(rate=0.0), "safety.rate"), (dict(recovery_rate=1.5), "safety.recovery_rate"),
                       (dict(a_min=1.0), "safety.a_min"), (dict(tau_a=-0.1), "safety.tau_a")):
        with pytest.raises(ConfigError) as exc:
            SafetyParams(**bad)
        assert exc.value.field == field


def test_runtime_module_imports_only_the_standard_library_and_the_config():
    code = ("import sys; import sdhl_runtime.safety as s; s.SafetyLayer().filter(0.0, 15.0, 20.0, 0.0, 20.0); "
            "bad = sorted(m for m in ('casadi', 'numpy', 'hil_sim', 'can') if m in sys.modules); "
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == ""


def test_entry_point_prints_the_figures(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    v = float(re.search(r"not certified above ([0-9.]+) m/s", out).group(1))
    assert v == pytest.approx(LAYER.critical_speed(15.0), abs=0.01)
    assert main(["--json", "--gap", "20"]) == 0


# -- the identified lag (a plant slower than the model) ---------------------------------------------------------


def test_lag_tracker_raises_with_hysteresis_never_lowers_and_caps():
    from sdhl_runtime.safety import LagTracker

    params = SafetyParams(lag_persistence=2)
    tr = LagTracker(params)
    assert tr.update(None) == 0.4
    assert tr.update(0.44) == 0.4  # inside the hysteresis band: noise
    assert tr.update(0.6) == 0.4  # one estimate above is not enough
    assert tr.update(0.44) == 0.4  # and the run of estimates above is broken
    tr.update(0.82)
    assert tr.update(0.80) == pytest.approx(0.85)  # the smaller of the two, plus the hysteresis
    assert tr.update(0.41) == pytest.approx(0.85)  # never lowered
    assert not tr.capped
    tr.update(5.0)
    assert tr.update(math.inf) == params.tau_max and tr.capped


def test_assumed_lag_is_clamped_and_makes_the_certificate_stricter():
    layer = SafetyLayer(SafetyParams())
    slack_model = layer.slack(0.0, 20.0, 17.0, 0.0, 17.0, u_prev=0.0)
    assert layer.assume_lag(0.1) == 0.4  # never below the model's
    assert layer.assume_lag(float("nan")) == 0.4 and layer.assume_lag("x") == 0.4
    assert layer.assume_lag(9.0) == layer.params.tau_max
    assert layer.assume_lag(0.85) == 0.85
    slack_slow = layer.slack(0.0, 20.0, 17.0, 0.0, 17.0, u_prev=0.0)
    assert slack_slow < slack_model - 1.0  # about 17 m/s * 0.45 s less the transient's credit
    assert layer.safe_gap(17.0) > SafetyLayer(SafetyParams()).safe_gap(17.0) + 4.0


def test_assumed_lag_certificate_holds_on_the_slow_plant_and_the_model_lag_does_not():
    """A layer built for 0.4 s that assumes an identified 0.8 s keeps >= d0 on a 0.8 s plant (every adversarial
    sequence); the same layer without the raised lag undercuts d0 there (so the check can fail)."""
    plant = SafetyParams(tau_a=0.8)
    states = grid(gaps=[2.5, 6.0, 9.0, 13.0, 18.0, 25.0, 35.0], speeds=[0.0, 5.0, 12.0, 20.0, 28.0],
                  pred_speeds=[0.0, 10.0, 20.0, 30.0], accels=[-3.0, 0.0, 2.0], pred_accels=[0.0])
    raised = SafetyLayer(SafetyParams())
    assert raised.assume_lag(0.8) == 0.8
    dec = decide(raised, states, plant=plant)
    assert 0.2 < dec["certified"].mean() < 0.95
    for name, mg in worst_gaps(states, dec, plant.latency, plant=plant).items():
        assert np.nanmin(mg) >= plant.d0 - TOL, name
    # the node's unverified-lag rule asks for the slower lag per call: the same decisions, so the same guarantee
    per_call = decide(_PerCallLag(SafetyLayer(SafetyParams()), 0.8), states, plant=plant)
    assert np.array_equal(per_call["u"], dec["u"]) and np.array_equal(per_call["certified"], dec["certified"])
    dec = decide(SafetyLayer(SafetyParams()), states, plant=plant)
    mg = worst_gaps(states, dec, plant.latency, names={"b_max at once"}, plant=plant)["b_max at once"]
    assert np.nanmin(mg) < plant.d0 - 0.1
    # a per-call lag below the assumed one (or not a number) is the assumed one: the model's lag stays the floor
    for tau in (0.1, float("nan")):
        assert np.array_equal(decide(_PerCallLag(SafetyLayer(SafetyParams()), tau), states, plant=plant)["u"],
                              dec["u"])


class _PerCallLag:
    """A layer whose every ``filter`` call passes ``tau`` (what the node does under its unverified-lag rule)."""

    def __init__(self, layer: SafetyLayer, tau: float) -> None:
        self.layer, self.tau = layer, tau

    def filter(self, *args, **kwargs):
        return self.layer.filter(*args, tau=self.tau, **kwargs)


def test_the_unverified_lag_is_twice_the_model_s_within_tau_max_and_is_validated():
    assert SafetyParams().unverified_lag == pytest.approx(0.8)
    assert SafetyParams(tau_a=0.5).unverified_lag == pytest.approx(1.0)
    assert SafetyParams(tau_a=1.0).unverified_lag == SafetyParams().tau_max  # capped
    assert SafetyParams(unverified_lag=0.4).unverified_lag == 0.4  # = tau_a: the rule is off
    for bad in (0.3, 2.0, float("nan"), -1.0):
        with pytest.raises(ConfigError, match="safety.unverified_lag"):
            SafetyParams(unverified_lag=bad)


def test_lag_tracker_is_verified_by_the_first_estimate_of_any_value():
    from sdhl_runtime.safety import LagTracker

    tr = LagTracker(SafetyParams())
    assert not tr.verified
    tr.update(None)
    tr.update(float("nan"))
    assert not tr.verified  # no excitation: nothing is known of the actuator
    assert tr.update(0.41) == 0.4 and tr.verified  # the model's lag confirmed: it stays the assumed one
    assert tr.raises == 0


@pytest.mark.parametrize("field,value", [("tau_max", 0.3), ("lag_hysteresis", -0.1), ("lag_persistence", 0),
                                         ("lag_persistence", 1.5)])
def test_lag_params_are_validated(field, value):
    with pytest.raises(ConfigError, match=f"safety.{field}"):
        SafetyParams(**{field: value})


# -- quantised readings (the node's): recursive feasibility and the standstill -------------------------------------


def _quantised_loop(layer, v0, gap0, b, t_brake=1.0, t_end=12.0, q=0.01, latency=P.latency):
    """A follower that wants to hold its speed, through the layer, on the SIL's exact vehicle model, fed readings as
    the node feeds them: rounded to ``q`` (the DBC's step) and taken at their unfavourable end (gap q/2 shorter, ego
    speed and acceleration q/2 higher, predecessor speed = ego speed + range rate - q). The predecessor cruises,
    then brakes at ``b`` to a stop at ``t_brake``. Returns rows (t, true gap, v, v_pred, u, reason, certified)."""
    h, dt = q / 2, P.dt
    xp, vp, x, v, a = gap0, v0, 0.0, v0, 0.0
    u_prev, rows = 0.0, []
    for n in range(int(round(t_end / dt))):
        t = n * dt
        ap = -b if t >= t_brake - 1e-9 and vp > 0.0 else 0.0
        g = xp - x
        rg, rv, ra, rr = round(g / q) * q, round(v / q) * q, round(a / q) * q, round((vp - v) / q) * q
        d = layer.filter(0.0, max(rg - h, 0.0), rv + h, ra + h, max(rv + rr - 2 * h, 0.0), ap, u_prev)
        u = math.floor(d.u / q + 1e-6) * q if d.intervened else d.u  # the node rounds a replaced command down
        rows.append((t, g, v, vp, u, d.reason, d.certified))
        for c, hh in ((u_prev, latency), (u, dt - latency)):
            for _ in range(10):
                x, v, a = advance_lag(x, v, a, c, hh / 10, P.tau_a)
                xp, vp, _ = advance_constant_accel(xp, vp, ap, hh / 10)
        u_prev = u
    return rows


@pytest.mark.parametrize("v0, gap0, b", [(30.0, 17.9, 9.0), (17.0, 15.0, 9.0), (17.0, 11.2, 9.0), (25.0, 15.0, 8.0),
                                         (10.0, 8.0, 9.0)])
def test_quantised_readings_keep_every_step_certified_and_the_standstill_above_d0(v0, gap0, b):
    """With readings quantised to 0.01 and taken at their unfavourable end (the node's), a layer that aims the
    quantisation cushion above d0 (``sensor_step``) never loses its certificate on the way to a standstill nor at
    it: no `unsafe` step, no emergency step once both cars stand, and the true standstill gap reads >= d0. A layer
    that aims only 1e-6 m above d0 ends 1-4 mm above it, where the reading, 5 mm shorter, is below d0: every
    standstill step was `unsafe` (the count issue 13's standstill showed), and some steps on the way too."""
    layer = SafetyLayer(SafetyParams.from_config(sensor_step=0.01, match=False))
    rows = _quantised_loop(layer, v0, gap0, b)
    assert not any(r[5] is Reason.UNSAFE for r in rows)
    assert min(r[1] for r in rows) >= P.d0 - TOL
    stand = [r for r in rows if r[2] == 0.0 and r[3] == 0.0]
    # certified, and never the emergency layer (the comfort regime may still ask for brakes held at rest)
    assert len(stand) >= 10 and all(r[6] and r[5] not in (Reason.EMERGENCY, Reason.UNSAFE) for r in stand)
    assert round(stand[-1][1], 2) - 0.005 >= P.d0  # the node's reading of the true standstill gap
    assert stand[-1][1] <= P.d0 + 0.05  # and the cushion is centimetres, not a comfort margin
    old = _quantised_loop(BOUND, v0, gap0, b)
    assert min(r[1] for r in old) >= P.d0 - TOL  # the guarantee held, but the count said otherwise
    assert sum(r[5] is Reason.UNSAFE and r[2] == 0.0 for r in old) >= 10


def test_the_match_rule_brakes_with_a_predecessor_beyond_the_comfort_bound_while_the_follower_closes():
    """A predecessor braking harder than a_min, a follower not slower than it: the command is at most the
    predecessor's deceleration (at most the capacity), certified, with more slack than the certificate's own choice.
    Anything else is the certificate's decision unchanged."""
    args = (20.0, 25.0, 0.0, 25.0)  # gap, v, a, v_pred: the certificate alone accepts the controller's -5
    alone = BOUND.filter(P.a_min, *args, a_pred=-8.0, u_prev=0.0)
    d = LAYER.filter(P.a_min, *args, a_pred=-8.0, u_prev=0.0)
    assert alone.u == P.a_min and not alone.intervened
    assert (d.u, d.reason, d.certified, d.intervened) == (-8.0, Reason.MATCH, True, True) and d.slack > alone.slack
    assert LAYER.filter(P.a_min, *args, a_pred=-12.0, u_prev=0.0).u == P.a_emergency  # at most the capacity
    # the radar's estimate stands in for a missing V2V acceleration; an explicit unknown is unknown
    assert LAYER.filter(P.a_min, *args, a_pred=math.nan, u_prev=0.0, braking=-8.0).u == -8.0
    assert LAYER.filter(P.a_min, *args, a_pred=-8.0, u_prev=0.0, braking=math.nan) == alone
    for junk in (-math.inf, math.inf, "x", None):  # a reading that is no number is no reading, as for the certificate
        assert LAYER.filter(0.0, *args, a_pred=junk, u_prev=0.0) == BOUND.filter(0.0, *args, a_pred=junk, u_prev=0.0)
    same = [((20.0, 25.0, 0.0, 26.0), -8.0),  # the follower is slower: the gap opens already
            ((20.0, 25.0, 0.0, 25.0), P.a_min),  # a brake normal control can follow
            ((20.0, 0.0, 0.0, 0.0), -8.0)]  # at rest
    for state, ap in same:
        assert LAYER.filter(0.0, *state, a_pred=ap, u_prev=0.0) == BOUND.filter(0.0, *state, a_pred=ap, u_prev=0.0)
    # where the certificate brakes harder than the predecessor, it keeps its command
    tight = (9.0, 25.0, 0.0, 25.0)
    assert LAYER.filter(P.a_min, *tight, a_pred=-6.0, u_prev=0.0) == BOUND.filter(P.a_min, *tight, a_pred=-6.0,
                                                                                   u_prev=0.0)
    assert BOUND.filter(P.a_min, *tight, a_pred=-6.0, u_prev=0.0).u < -6.0
    with pytest.raises(ConfigError, match="safety.match"):
        SafetyParams(match=1)
    for bad in (-0.5, math.nan, "1"):
        with pytest.raises(ConfigError, match="safety.match_tolerance"):
            SafetyParams(match_tolerance=bad)


@pytest.mark.parametrize("v0, gap0, b", [(30.0, 17.9, 9.0), (17.0, 15.0, 9.0), (25.0, 15.0, 8.0), (10.0, 8.0, 9.0)])
def test_matching_the_predecessor_s_brake_keeps_the_gap_the_certificate_spends(v0, gap0, b):
    """The quantised loop with the match rule on: every step certified, never `unsafe`, and the standstill gap is
    the certificate's (d0 and centimetres) plus what matching kept: at least 1 m more in every case."""
    rows = _quantised_loop(SafetyLayer(SafetyParams.from_config(sensor_step=0.01)), v0, gap0, b)
    bound = _quantised_loop(SafetyLayer(SafetyParams.from_config(sensor_step=0.01, match=False)), v0, gap0, b)
    assert all(r[6] for r in rows) and not any(r[5] is Reason.UNSAFE for r in rows)
    assert any(r[5] is Reason.MATCH for r in rows)
    assert min(r[1] for r in rows) >= P.d0 - TOL
    assert rows[-1][1] >= bound[-1][1] + 1.0 and rows[-1][2] == 0.0


@PROPERTY
@given(gap=st.floats(0.0, 80.0), v=st.floats(0.0, 40.0), a=st.floats(-9.0, 3.0), v_pred=st.floats(0.0, 40.0),
       a_pred=st.floats(-12.0, 3.0), u_des=st.floats(-5.0, 3.0), u_prev=st.floats(-9.0, 3.0))
def test_property_the_match_rule_only_ever_brakes_harder_and_loses_no_certificate(gap, v, a, v_pred, a_pred, u_des,
                                                                                  u_prev):
    """Whatever the state, the match rule's command is at most the certificate's, and certified where that is: the
    guarantee tests of the certificate cover it (a smaller command travels less)."""
    d = LAYER.filter(u_des, gap, v, a, v_pred, a_pred, u_prev)
    alone = BOUND.filter(u_des, gap, v, a, v_pred, a_pred, u_prev)
    assert P.a_emergency <= d.u <= alone.u
    assert d.certified >= alone.certified and (not d.certified or d.slack >= alone.slack - 1e-9)
    if d.reason is not Reason.MATCH:
        assert d == alone


@st.composite
def near_bound(draw):
    v = draw(st.floats(0.5, 40.0))
    v_pred = draw(st.floats(0.0, 40.0))
    a = draw(st.floats(-8.0, P.a_max))
    u_prev = draw(st.floats(-8.0, P.a_max))
    offset = draw(st.floats(0.0, 0.5))
    u_des = draw(st.floats(P.a_min, P.a_max))
    pred_a = draw(st.floats(-P.b_max, 2.0))  # what the predecessor does over the period (its reading: none)
    errs = draw(st.tuples(*[st.floats(0.0, 1.0)] * 4))  # where this step's readings lie in their intervals
    return dict(v=v, v_pred=v_pred, a=a, u_prev=u_prev, offset=offset, u_des=u_des, pred_a=pred_a, errs=errs)


@PROPERTY
@given(st.lists(near_bound(), min_size=1, max_size=30))
def test_property_after_a_certified_step_the_next_quantised_reading_still_certifies_the_emergency(cases):
    """Recursive feasibility under quantisation: readings within one step q of the truth on their unfavourable side
    (gap short, ego fast, predecessor slow by up to 2q), a command the layer certifies for a moving follower above
    a_emergency (so it kept its cushion), one
    period of the true plant (latency at the previous command, then the command; any predecessor acceleration in
    [-b_max, 2]), and the next readings at the far end of their intervals: a_emergency is still certified. (When
    even a_emergency is inside the cushion, the state is already within one quantum of the bound, and the layer
    returns a_emergency with no such claim.)"""
    q = 0.01
    layer = SafetyLayer(SafetyParams.from_config(sensor_step=q))
    for c in cases:
        gap_r = layer.safe_gap(c["v"], c["v_pred"], c["a"], P.a_min, c["u_prev"]) + c["offset"]
        eg, ev, ea, ep = c["errs"]
        # the truth behind this step's readings (readings on their unfavourable side of it)
        g, v, a, vp = gap_r + eg * q, max(c["v"] - ev * q, 0.0), c["a"] - ea * q, c["v_pred"] + ep * 2 * q
        d = layer.filter(c["u_des"], gap_r, c["v"], c["a"], c["v_pred"], math.nan, c["u_prev"])
        # the claim is for a command that keeps the cushion: not a moving follower's a_emergency, which the layer
        # also returns (certified) when even it is inside the cushion, i.e. within one quantum of the bound already
        if not d.certified or (c["v"] <= q and d.u <= 0.0) or d.u <= P.a_emergency:
            continue
        xp, x = g, 0.0
        for cmd, hh in ((c["u_prev"], P.latency), (d.u, P.dt - P.latency)):
            for _ in range(10):
                x, v, a = advance_lag(x, v, a, cmd, hh / 10, P.tau_a)
                xp, vp, _ = advance_constant_accel(xp, vp, c["pred_a"], hh / 10)
        nxt = layer.filter(P.a_emergency, xp - x - q, v + q, a + q, max(vp - 2 * q, 0.0), math.nan, d.u)
        assert nxt.certified, (c, d, nxt)
